"""Lets Brax 0.14.2's trainers run on JAX >= 0.10, which removed two functions they call.

Brax 0.14.2 (the newest release) replicates its training state onto the local devices with
`jax.device_put_replicated` (`brax.training.agents.{ppo,sac,...}.train`, `brax.training.pmap`),
and JAX 0.10 removed it together with `jax.device_put_sharded`. Nothing else Brax calls is
missing (checked by running `ppo.train` and `sac.train` on both scenes, `tests/test_brax.py`).
`install()` puts back exactly those two, written with the public `jax.device_put` and a
`NamedSharding` as JAX's pmap migration guide gives them, and only where JAX lacks them, so a JAX
that still has them (or a future Brax that stops calling them) is left alone. It is applied on
import of this module, which `mjxbench.learn.brax` and `experiments/train_brax.py` do; import it
yourself before calling Brax's trainers directly:

    import mjxbench.compat.brax  # noqa: F401
    from brax.training.agents.ppo import train as ppo

Two more fits to what Brax expects: `FlatObservation(env)` gives SAC, which refuses dict
observations, the flat `obs["state"]` that PPO's networks read by themselves (`obs_key="state"`),
and `check_env` refuses, with the fix, a `joint_delta` env (Brax's PPO and SAC are continuous).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs import base as brax_base
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mjxbench.envs import EE_DELTA, STATE_KEY

_AXIS = "devices"


def _leading_axis_sharding(devices: Sequence) -> NamedSharding:
    if not isinstance(devices, Sequence) or not devices:
        raise ValueError(f"devices={devices!r} must be a non-empty sequence of jax devices.")
    return NamedSharding(Mesh(np.asarray(devices), (_AXIS,)), PartitionSpec(_AXIS))


def device_put_replicated(x, devices: Sequence):
    """`x` stacked len(devices) times along a new leading axis, slice i on devices[i]."""
    sharding = _leading_axis_sharding(devices)
    return jax.tree_util.tree_map(
        lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x
    )


def device_put_sharded(shards: Sequence, devices: Sequence):
    """The pytrees `shards` stacked along a new leading axis, shard i on devices[i]."""
    if len(shards) != len(devices):
        raise ValueError(f"got {len(shards)} shards for {len(devices)} devices; pass one shard per device.")
    sharding = _leading_axis_sharding(devices)
    return jax.tree_util.tree_map(
        lambda *a: jax.device_put(jnp.stack([jnp.asarray(s) for s in a]), sharding), *shards
    )


def _missing(name: str) -> bool:
    try:
        getattr(jax, name)
    except AttributeError:
        return True
    return False


def install() -> None:
    """Give `jax` the two functions where it lacks them (idempotent)."""
    for name, fn in (("device_put_replicated", device_put_replicated), ("device_put_sharded", device_put_sharded)):
        if _missing(name):
            setattr(jax, name, fn)


install()


class FlatObservation(brax_base.Wrapper):
    """The env with `obs = obs["state"]` (a flat vector) and an int `observation_size`.

    Brax 0.14.2's SAC (`sac.train`) refuses dict observations ("Dictionary observations not
    implemented in SAC"); PPO reads `obs["state"]` from the dict itself (`obs_key="state"`).
    """

    def __init__(self, env):
        check_env(env)
        super().__init__(env)

    def reset(self, rng):
        state = self.env.reset(rng)
        return state.replace(obs=state.obs[STATE_KEY])

    def step(self, state, action):
        # The inner env reads only pipeline_state/info/metrics, never the previous observation.
        out = self.env.step(state, action)
        return out.replace(obs=out.obs[STATE_KEY])

    @property
    def observation_size(self) -> int:
        return int(self.env.observation_size[STATE_KEY][0])


def check_env(env) -> None:
    """Refuse an env Brax's continuous-action trainers cannot drive, saying what to use instead."""
    action_space = getattr(env, "action_space", None)
    if action_space is not None and action_space != EE_DELTA:
        raise ValueError(
            f"Brax's PPO and SAC emit continuous action vectors in [-1, 1], but this env's action_space is "
            f"{action_space!r} ({env.num_actions} discrete moves; Brax 0.14.2 has no discrete-action PPO). "
            f"Make the env with action_space={EE_DELTA!r} (7-D end-effector deltas + suction in [-1, 1])."
        )
