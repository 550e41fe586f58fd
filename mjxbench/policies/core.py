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

from mjxbench import programs


class Policy(NamedTuple):
    init: Callable[[Any, dict, jax.Array], Any]
    apply: Callable[[Any, dict, Any, jax.Array], tuple[jax.Array, Any]]
    # What init/apply close over (kind, config, env), so programs running them can be stored and
    # reused without tracing (`mjxbench.programs`); None when unknown, e.g. a user's own policy.
    identity: str | None = None


def stateless(fn: Callable[[Any, dict, jax.Array], jax.Array], identity: str | None = None) -> Policy:
    """Wrap `fn(params, obs, key) -> action` as a Policy."""
    return Policy(
        init=lambda params, obs, key: jnp.zeros(()),
        apply=lambda params, obs, carry, key: (fn(params, obs, key), carry),
        identity=identity,
    )


def env_identity(env) -> str | None:
    """`env.identity` where the env's class defines one (a wrapper's delegated one would be wrong)."""
    return env.identity if hasattr(type(env), "identity") else None


def identity_of(kind: str, env, *config) -> str | None:
    """A policy's identity from its kind, the env it was built for and its config."""
    env_id = env_identity(env)
    return None if env_id is None else programs.fingerprint(kind, env_id, *config)


def random_policy(env) -> Policy:
    identity = identity_of("random", env)
    if env.action_space == "joint_delta":
        return stateless(lambda p, obs, key: jax.random.randint(key, (), 0, env.num_actions), identity)
    return stateless(lambda p, obs, key: jax.random.uniform(key, (7,), minval=-1.0, maxval=1.0), identity)


def noop_policy(env) -> Policy:
    identity = identity_of("noop", env)
    if env.action_space == "joint_delta":
        return stateless(lambda p, obs, key: jnp.zeros((), jnp.int32), identity)
    return stateless(lambda p, obs, key: jnp.zeros(7).at[6].set(-1.0), identity)


def switch_policy(*policies: Policy) -> Policy:
    """One Policy over several: params = (index, (params of each)), index a traced int.

    A rollout program built with it serves every policy it holds: evaluating the next one
    changes only data, so nothing is traced or compiled again. Only the indexed policy's
    `apply` runs (`lax.switch`, the index is the same for the whole batch); each keeps its own
    carry.
    """
    if not policies:
        raise ValueError("switch_policy needs at least one policy.")

    def init(params, obs, key):
        return tuple(p.init(sub, obs, key) for p, sub in zip(policies, params[1], strict=True))

    def apply(params, obs, carry, key):
        index, subs = params

        def branch(i):
            def run(carry):
                action, new = policies[i].apply(subs[i], obs, carry[i], key)
                return action, carry[:i] + (new,) + carry[i + 1:]

            return run

        return jax.lax.switch(index, [branch(i) for i in range(len(policies))], carry)

    ids = [p.identity for p in policies]
    return Policy(init, apply, None if None in ids else programs.fingerprint("switch", ids))
