"""The one policy interface the evaluator and the trainers see.

A policy is a pair of pure functions: `init(params, obs, key) -> carry` and
`apply(params, obs, carry, key) -> (action, carry)`. Stateless policies carry nothing; chunked
(receding-horizon) and phase-tracking policies keep their state in the carry, so everything runs
inside `lax.scan` and `vmap`.
"""

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Policy(NamedTuple):
    init: Callable[[Any, dict, jax.Array], Any]
    apply: Callable[[Any, dict, Any, jax.Array], tuple[jax.Array, Any]]


def stateless(fn: Callable[[Any, dict, jax.Array], jax.Array]) -> Policy:
    """Wrap `fn(params, obs, key) -> action` as a Policy."""
    return Policy(
        init=lambda params, obs, key: jnp.zeros(()),
        apply=lambda params, obs, carry, key: (fn(params, obs, key), carry),
    )


def random_policy(env) -> Policy:
    if env.action_space == "joint_delta":
        return stateless(lambda p, obs, key: jax.random.randint(key, (), 0, env.num_actions))
    return stateless(lambda p, obs, key: jax.random.uniform(key, (7,), minval=-1.0, maxval=1.0))


def noop_policy(env) -> Policy:
    if env.action_space == "joint_delta":
        return stateless(lambda p, obs, key: jnp.zeros((), jnp.int32))
    return stateless(lambda p, obs, key: jnp.zeros(7).at[6].set(-1.0))
