"""Batched evaluation: all rollouts as one jitted program (vmap over seeds, scan over time).

Rollout i's initial state and noise come from `fold_in(PRNGKey(seed), i)` alone: never from how
other rollouts went, never shared between indices, and the same whether the batch runs whole, in
chunks, or sharded across devices.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mjxbench.eval.stats import rate_with_ci
from mjxbench.policies import Policy

STAGES = ("pickup", "place", "align")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    n_rollouts: int = 50  # the paper's protocol (LIBERO: 50 trials per task)
    seed: int = 0
    max_steps: int | None = None  # defaults to the env's episode length
    chunk_size: int | None = None  # rollouts per program run (memory); None runs all at once
    devices: int | None = None  # shard each chunk over this many devices; None: all local devices

    def __post_init__(self):
        if self.n_rollouts < 1:
            raise ValueError(f"n_rollouts={self.n_rollouts} must be >= 1.")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"chunk_size={self.chunk_size} must be >= 1 or None.")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps={self.max_steps} must be >= 1.")


def rollout_keys(seed: int, indices: np.ndarray) -> jax.Array:
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices, jnp.uint32))


def make_rollout(env, policy: Policy, max_steps: int, record: bool = False, observe=None, label=None):
    """-> fn(params, key) -> per-rollout outcome dict, and with `record` the trajectory.

    The trajectory holds, per step, the observation the policy saw, its action, the metrics after
    the step, `valid` (the episode had not ended before this step) and `observe(state)` if given
    (e.g. camera images rendered from the MJX data) and `label(carry, action)` if given (the
    action label a demonstration records, e.g. the expert's noiseless intention).
    """

    def rollout(params, key):
        k_reset, k_init, k_run = jax.random.split(key, 3)
        state = env.reset(k_reset)
        carry = policy.init(params, state.obs, k_init)

        def body(c, k):
            state, carry, length, finished = c
            action, carry = policy.apply(params, state.obs, carry, k)
            next_state = env.step(state, action)
            # After the episode ends the state is held, so latched metrics stay as they were.
            next_state = jax.tree_util.tree_map(
                lambda new, old: jnp.where(finished, old, new), next_state, state
            )
            done_now = (next_state.done > 0) | (next_state.metrics["align"] > 0)
            length = jnp.where(finished, length, length + 1)
            out = None
            if record:
                out = {"obs": state.obs, "action": action, "metrics": next_state.metrics, "valid": ~finished}
                if observe is not None:
                    out["observed"] = observe(state)
                if label is not None:
                    out["label"] = label(carry, action)
            return (next_state, carry, length, finished | done_now), out

        init = (state, carry, jnp.zeros((), jnp.int32), jnp.zeros((), bool))
        (state, _, length, _), traj = jax.lax.scan(body, init, jax.random.split(k_run, max_steps))
        m = state.metrics
        outcome = {
            "pickup": m["pickup"] > 0,
            "place": m["place"] > 0,
            "align": m["align"] > 0,
            "episode_length": length,
            "peak_force": m["peak_force"],
            "unstable": m["unstable"] > 0,
            "final_distance": m["distance"],
        }
        return (outcome, traj) if record else outcome

    return rollout


class Evaluator:
    """Compiles the batched rollout once per (env, policy, batch shape) and reuses it."""

    def __init__(self, env, policy: Policy, config: EvalConfig = EvalConfig()):
        self.env, self.policy, self.config = env, policy, config
        self.max_steps = int(config.max_steps or env.episode_steps)
        n_dev = config.devices or jax.local_device_count()
        if n_dev > jax.local_device_count():
            raise ValueError(
                f"devices={n_dev} but only {jax.local_device_count()} are visible; on CPU force more "
                "with XLA_FLAGS=--xla_force_host_platform_device_count=N before JAX starts."
            )
        chunk = config.chunk_size or config.n_rollouts
        # Each device gets an equal share of a chunk; pad the chunk up to a multiple of devices.
        self.chunk = int(np.ceil(chunk / n_dev) * n_dev)
        self.mesh = Mesh(np.array(jax.local_devices()[:n_dev]), ("rollouts",))
        batched = jax.vmap(make_rollout(env, policy, self.max_steps), in_axes=(None, 0))
        sharding = NamedSharding(self.mesh, PartitionSpec("rollouts"))
        self._run = jax.jit(batched, in_shardings=(None, sharding), out_shardings=sharding)
        self.compile_seconds: float | None = None

    def outcomes(self, params) -> dict[str, np.ndarray]:
        n = self.config.n_rollouts
        parts = []
        for start in range(0, n, self.chunk):
            idx = np.arange(start, start + self.chunk)
            keys = rollout_keys(self.config.seed, idx)
            t0 = time.perf_counter()
            out = jax.device_get(self._run(params, keys))
            if self.compile_seconds is None:
                self.compile_seconds = time.perf_counter() - t0
            parts.append(out)
        return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}

    def evaluate(self, params) -> dict[str, Any]:
        out = self.outcomes(params)
        tol = self.env.task.tolerances
        return {
            "scene": self.env.task.name,
            "action_space": self.env.action_space,
            "n_rollouts": self.config.n_rollouts,
            "seed": self.config.seed,
            "max_steps": self.max_steps,
            **{stage: rate_with_ci(out[stage]) for stage in STAGES},
            "episode_length": float(np.mean(out["episode_length"])),
            "peak_force": float(np.mean(out["peak_force"])),
            "peak_force_max": float(np.max(out["peak_force"])),
            "unstable": int(np.sum(out["unstable"])),
            "tolerances": dataclasses.asdict(tol),
            "perturbation": dataclasses.asdict(self.env.perturbation),
            "per_rollout": {k: np.asarray(v).tolist() for k, v in out.items()},
        }


def evaluate(env, policy: Policy, params=None, **config) -> dict[str, Any]:
    """One-call evaluation; `config` are EvalConfig fields (n_rollouts, seed, max_steps, ...)."""
    return Evaluator(env, policy, EvalConfig(**config)).evaluate(params)
