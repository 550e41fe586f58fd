"""Rollout outcomes over a grid of settings x test placements, as one compiled program.

A setting is whatever a rollout takes as data: a learner's parameters (one per demonstration
count and training seed), a perturbation magnitude, both. `grid_outcomes(rollout, settings, n)`
runs `rollout(setting, keys)` (a make_rollout batch: the rollouts' keys in, [n] outcomes out) on
the first `n` placements of the test stream, vmapped over the settings,
splits the settings axis across the local devices, and runs the grid in equal chunks of settings
(XLA:CPU hangs on MJX batches above MAX_CPU_BATCH_PER_DEVICE per device), so a whole grid costs
one compile whatever its size. Every setting sees the same placements: differences between
settings are not placement luck.

`scaled_rollout` is the one setting shape the benchmark uses, (policy params, perturbation
magnitude): the sample-efficiency sweep varies the params at magnitude 1, robustness the
magnitude at one policy's params, so for the same policy structure, env and sizes both run one
compiled program (the persistent cache finds the other's).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mjxbench.envs.placements import placement_keys
from mjxbench.eval.evaluator import make_rollout
from mjxbench.sharding import MAX_CPU_BATCH_PER_DEVICE, batch_sharding

GPU_BATCH = 4096  # rollouts per program run off CPU (memory, not a hang)
CHUNK_STEPS = 25  # steps between the grid's checks that every rollout has finished


class Scaled:
    """`env` whose resets draw perturbations at `magnitude` x its ranges (a traced value is fine)."""

    def __init__(self, env, magnitude):
        self._env, self._magnitude = env, magnitude

    def reset(self, rng):
        return self._env.reset(rng, self._magnitude)

    def __getattr__(self, name):
        return getattr(self._env, name)


def scaled_rollout(env, policy, max_steps: int, observe_as: Callable = lambda env: env) -> Callable:
    """rollout((params, magnitude), keys) for grid_outcomes: `policy` on `env` (seen through
    `observe_as`, e.g. an artifact's camera wrapper) with the perturbation scaled by magnitude."""

    def rollout(setting, keys):
        params, magnitude = setting
        return make_rollout(observe_as(Scaled(env, magnitude)), policy, max_steps, chunk_steps=CHUNK_STEPS)(params, keys)

    return rollout


def leading(tree) -> int:
    sizes = {np.shape(x)[0] for x in jax.tree_util.tree_leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"settings must share one leading axis (one entry per setting); got leading sizes {sorted(sizes)}")
    return sizes.pop()


def grid_outcomes(rollout: Callable, settings, n_rollouts: int, seed: int = 0, purpose: str = "test",
                  timing: dict | None = None) -> dict[str, np.ndarray]:
    """{outcome: (settings, n_rollouts) array} of rollout(setting, keys) on placements 0..n_rollouts-1.

    `timing`, if given, receives "first_run_seconds" (compile + first chunk), "seconds", "chunks".
    """
    n = leading(settings)
    n_dev = jax.local_device_count()
    cap = MAX_CPU_BATCH_PER_DEVICE if jax.default_backend() == "cpu" else GPU_BATCH
    if n_rollouts < 1 or n_rollouts > cap:
        raise ValueError(f"n_rollouts={n_rollouts} must be in [1, {cap}] (rollouts of one setting share a device)")
    per_device = max(1, min(cap // n_rollouts, -(-n // n_dev)))
    per_run = per_device * n_dev
    chunks = -(-n // per_run)
    # Pad with copies of the last setting so every chunk has the compiled shape; dropped below.
    pad = np.minimum(np.arange(chunks * per_run), n - 1)
    padded = jax.tree_util.tree_map(lambda x: np.asarray(x)[pad], settings)
    keys = placement_keys(purpose, seed, np.arange(n_rollouts))
    sharding = batch_sharding(n_dev)
    grid = jax.vmap(rollout, in_axes=(0, None))
    run = jax.jit(grid, in_shardings=(sharding, NamedSharding(sharding.mesh, PartitionSpec())), out_shardings=sharding)
    parts, t0 = [], time.perf_counter()
    for c in range(chunks):
        chunk = jax.tree_util.tree_map(lambda x, c=c: x[c * per_run:(c + 1) * per_run], padded)
        parts.append(jax.device_get(run(chunk, keys)))
        if c == 0 and timing is not None:
            timing["first_run_seconds"] = time.perf_counter() - t0
    if timing is not None:
        timing.update(seconds=time.perf_counter() - t0, chunks=chunks, settings_per_run=per_run)
    return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}
