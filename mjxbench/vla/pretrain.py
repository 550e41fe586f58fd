"""Pretraining a VLA head on the generated task corpus, and evaluating many heads in one program.

The corpus (`mjxbench.demos.corpus`) is one episode store per generated task; their frames are
loaded store by store (each keeps its own backbone-feature cache and instruction) and put back to
back. Heads that share a variant (a pretrained one, its fine-tunings, heads trained from scratch)
have the same parameter structure, so `evaluate_heads` runs all of them on the same test
placements as one jitted program: the heads are data (one per rollout), the frozen backbone and
the instruction are shared.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mjxbench.demos.dataset import META_FILE, Dataset
from mjxbench.eval.evaluator import STAGES, make_rollout, per_rollout, rollout_keys
from mjxbench.eval.stats import rate_with_ci
from mjxbench.sharding import batch_sharding, check_cpu_batch, devices_for
from mjxbench.vla.data import DataConfig, Frames, load_frames


def corpus_stores(root) -> list[Path]:
    """The episode stores (one per generated task) under ``root``, by name."""
    root = Path(root)
    stores = sorted(p for p in root.iterdir() if (p / META_FILE).is_file() and len(Dataset(p)))
    if not stores:
        raise ValueError(
            f"{root} holds no non-empty episode store; collect the corpus first: "
            f"python experiments/pretrain_flow_head.py --stages corpus --out {root.parent}"
        )
    return stores


def concat_frames(parts: Sequence[Frames]) -> Frames:
    """Frames of several stores back to back (episode order kept)."""
    if not parts:
        raise ValueError("concat_frames needs at least one Frames")
    arrays = {
        f.name: np.concatenate([getattr(p, f.name) for p in parts])
        for f in dataclasses.fields(Frames)
        if f.name != "lengths"
    }
    return Frames(**arrays, lengths=tuple(n for p in parts for n in p.lengths))


def corpus_frames(root, cfg: DataConfig = DataConfig()) -> tuple[Frames, list[Path]]:
    """Every frame of every corpus store under ``root`` (features cached per store), and the stores."""
    stores = corpus_stores(root)
    return concat_frames([load_frames(Dataset(p), None, cfg) for p in stores]), stores


def evaluate_heads(
    env,
    policy,
    heads: Sequence[Any],
    shared: Mapping[str, Any],
    n_rollouts: int,
    *,
    seed: int = 0,
    max_steps: int,
    check_every: int | None = 25,
) -> tuple[list[dict], float]:
    """Each head in ``heads`` on test placements 0..n_rollouts-1 of ``seed``, as one program.

    ``shared`` is the rest of the policy params (backbone, instruction); head ``h`` runs as
    ``{**shared, "head": heads[h]}``. Returns one {stage: rate_with_ci, episode_length} per head
    and the wall seconds of the run (compile included).
    """
    n_heads = len(heads)
    if n_heads < 1 or n_rollouts < 1:
        raise ValueError(f"evaluate_heads needs heads and rollouts; got {n_heads} heads, n_rollouts={n_rollouts}")
    head_of = np.repeat(np.arange(n_heads), n_rollouts)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *heads)
    per_rollout = jax.tree.map(lambda x: x[head_of], stacked)
    keys = rollout_keys(seed, np.tile(np.arange(n_rollouts), n_heads), "test")
    run, sharding, replicated = heads_program(env, policy, n_heads * n_rollouts, max_steps, check_every)
    t0 = time.perf_counter()
    per_rollout, keys = jax.device_put((per_rollout, keys), sharding)
    out = jax.device_get(run(per_rollout, keys, jax.device_put(dict(shared), replicated)))
    seconds = time.perf_counter() - t0
    results = []
    for h in range(n_heads):
        rows = head_of == h
        res = {stage: rate_with_ci(np.asarray(out[stage])[rows]) for stage in STAGES}
        res["episode_length"] = float(np.mean(np.asarray(out["episode_length"])[rows]))
        res["per_rollout"] = {stage: np.asarray(out[stage])[rows].astype(bool).tolist() for stage in STAGES}
        results.append(res)
    return results, seconds


def heads_program(env, policy, batch: int, max_steps: int, check_every: int | None = 25):
    """-> (jitted run(heads per rollout, keys, shared), batch sharding, replicated sharding).

    The heads are an argument, so the program depends only on the shapes: compiling it ahead
    (``run.lower(...).compile()`` into the persistent cache) while the heads still train saves
    that time at evaluation.
    """
    rollout = per_rollout(make_rollout(env, policy, max_steps, chunk_steps=check_every))

    def one(head, key, rest):
        return rollout({**rest, "head": head}, key)

    n_dev = devices_for(batch)
    check_cpu_batch(batch, n_dev, "heads x eval rollouts")
    sharding = batch_sharding(n_dev)
    replicated = NamedSharding(sharding.mesh, PartitionSpec())
    run = jax.jit(jax.vmap(one, in_axes=(0, 0, None)), in_shardings=(sharding, sharding, replicated),
                  out_shardings=sharding)
    return run, sharding, replicated
