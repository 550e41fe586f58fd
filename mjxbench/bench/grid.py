"""Rollout outcomes over a grid of settings x test placements, as one compiled program.

A setting is (policy params, perturbation magnitude): the sample-efficiency sweep varies the
params (one per demonstration count and training seed) at magnitude 1, robustness the magnitude
(1: the range the policy was trained on) at one policy's params. `grid_outcomes(env, policy,
max_steps, settings, n)` runs every setting on the first `n` placements of the test stream in one
program (make_rollout with settings=True: the settings axis vmapped inside its loops), splits the
settings axis across the local devices, and runs the grid in equal chunks of settings (XLA:CPU
hangs on MJX batches above MAX_CPU_BATCH_PER_DEVICE per device), so a whole grid costs one compile
whatever its size. Every setting sees the same placements: differences between settings are not
placement luck.

The program is a stored one (`mjxbench.programs`) named by the env, the policy's identity and the
sizes, and one instance serves every grid of the process: the sweep's MLP curve and the
robustness curve of a shipped MLP artifact (the same policy structure, env and sizes) trace it once.
"""

from __future__ import annotations

import time

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mjxbench import programs
from mjxbench.envs.placements import placement_keys
from mjxbench.eval.evaluator import make_rollout
from mjxbench.policies.core import env_identity
from mjxbench.sharding import MAX_CPU_BATCH_PER_DEVICE, batch_sharding

GPU_BATCH = 4096  # rollouts per program run off CPU (memory, not a hang)
CHUNK_STEPS = 25  # steps between the grid's checks that every rollout has finished

_PROGRAMS: dict = {}  # (identity, devices) -> the grid program of this process


def grid_program(env, policy, max_steps: int, n_dev: int):
    """The jitted grid fn((params[S], magnitude[S]), keys[R]) -> {outcome: [S, R]} of `policy` on `env`."""
    env_id = env_identity(env)
    identity = None if env_id is None or policy.identity is None else ("grid", env_id, policy.identity, max_steps, CHUNK_STEPS)
    key = (identity, n_dev)
    if identity is not None and key in _PROGRAMS:
        return _PROGRAMS[key]
    rollout = make_rollout(env, policy, max_steps, chunk_steps=CHUNK_STEPS, settings=True)
    sharding = batch_sharding(n_dev)
    run = programs.jit(lambda setting, keys: rollout(setting[0], keys, setting[1]), name="grid", identity=identity,
                       in_shardings=(sharding, NamedSharding(sharding.mesh, PartitionSpec())), out_shardings=sharding)
    if identity is not None:
        _PROGRAMS[key] = run
    return run


def leading(tree) -> int:
    sizes = {np.shape(x)[0] for x in jax.tree_util.tree_leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"settings must share one leading axis (one entry per setting); got leading sizes {sorted(sizes)}")
    return sizes.pop()


def chunk_plan(n_settings: int, n_rollouts: int, n_dev: int, cap: int) -> tuple[int, int]:
    """(settings per program run, runs): the fewest runs of at most `cap` rollouts per device, then
    the fewest padded settings. Filling every run to the cap instead pads the last one: the sweep's
    60 settings x 20 placements ran as 3 x 24 on 2 devices, 12 of 72 settings (17% of its rollouts) copies."""
    most = max(1, min(cap // n_rollouts, -(-n_settings // n_dev)))  # settings per device and run
    chunks = -(-n_settings // (most * n_dev))
    per_device = -(-n_settings // (chunks * n_dev))
    return per_device * n_dev, chunks


def grid_outcomes(env, policy, max_steps: int, settings, n_rollouts: int, seed: int = 0, purpose: str = "test",
                  timing: dict | None = None) -> dict[str, np.ndarray]:
    """{outcome: (settings, n_rollouts) array} of `policy` on `env` (as the policy observes it, e.g.
    an artifact's camera wrapper) for max_steps steps on placements 0..n_rollouts-1, per setting
    (params, magnitude) of `settings` (both with a leading settings axis).

    `timing`, if given, receives "first_run_seconds" (compile + first chunk), "seconds", "chunks".
    """
    n = leading(settings)
    n_dev = jax.local_device_count()
    cap = MAX_CPU_BATCH_PER_DEVICE if jax.default_backend() == "cpu" else GPU_BATCH
    if n_rollouts < 1 or n_rollouts > cap:
        raise ValueError(f"n_rollouts={n_rollouts} must be in [1, {cap}] (rollouts of one setting share a device)")
    per_run, chunks = chunk_plan(n, n_rollouts, n_dev, cap)
    # Pad with copies of the last setting so every chunk has the compiled shape; dropped below.
    pad = np.minimum(np.arange(chunks * per_run), n - 1)
    padded = jax.tree_util.tree_map(lambda x: np.asarray(x)[pad], settings)
    keys = placement_keys(purpose, seed, np.arange(n_rollouts))
    run = grid_program(env, policy, max_steps, n_dev)
    parts, t0 = [], time.perf_counter()
    for c in range(chunks):
        chunk = jax.tree_util.tree_map(lambda x, c=c: x[c * per_run:(c + 1) * per_run], padded)
        parts.append(jax.device_get(run(chunk, keys)))
        if c == 0 and timing is not None:
            timing["first_run_seconds"] = time.perf_counter() - t0
    if timing is not None:
        timing.update(seconds=time.perf_counter() - t0, chunks=chunks, settings_per_run=per_run)
    return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}
