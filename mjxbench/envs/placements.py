"""Initial-state (placement) keys by purpose: demonstrations, validation and test never share one.

A rollout's initial state (panel, fixture and arm perturbations, and the noise of its episode)
is a pure function of its PRNG key, and the key of rollout `index` of stream (purpose, seed) is
built directly from those three numbers, without hashing:

    key = [PURPOSE_ID[purpose] << 30 | seed,  index]        (a raw threefry key, 2 x uint32)

This map is injective: the top two bits of the first word name the purpose, the low 30 bits the
seed, the second word the index. So two different (purpose, seed, index) triples always give two
different keys, and in particular no seed of one purpose can reproduce a placement key of
another purpose. Purpose ids start at 1: purpose 0 (top bits 00) is training, where placements
are drawn at random (`training_keys`, e.g. DQN's online episodes) and `jax.random.PRNGKey(s)`
(first word 0) seeds training RNG, so training never starts an episode at a stream's placement.

Use "demonstration" when collecting, "validation" for model selection, "test" for every reported
number (`experiments/evaluate.py`, trainers' final evaluations). A result records its stream as
`stream(purpose, seed)`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

PURPOSE_ID = {"demonstration": 1, "validation": 2, "test": 3}
PURPOSES = tuple(PURPOSE_ID)
SEED_BITS = 30
MAX_SEED = (1 << SEED_BITS) - 1
MAX_INDEX = (1 << 32) - 1


def check_purpose(purpose: str) -> str:
    if purpose not in PURPOSE_ID:
        raise ValueError(f"unknown placement purpose {purpose!r}; use one of {list(PURPOSES)}")
    return purpose


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"placement seed {seed!r} must be an int in [0, {MAX_SEED}] (2^{SEED_BITS} - 1)")
    return int(seed)


def placement_keys(purpose: str, seed: int, indices) -> jax.Array:
    """(len(indices), 2) uint32 keys of rollouts `indices` of stream (purpose, seed)."""
    word = (PURPOSE_ID[check_purpose(purpose)] << SEED_BITS) | _check_seed(seed)
    idx = np.asarray(indices)
    if idx.ndim != 1 or (idx.size and (not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() > MAX_INDEX)):
        raise ValueError(f"placement indices must be a 1-D array of ints in [0, {MAX_INDEX}], got {indices!r}")
    if jax.random.PRNGKey(0).shape != (2,):
        raise RuntimeError("placement keys are raw threefry keys; set jax_default_prng_impl back to threefry2x32")
    idx = idx.astype(np.uint32)
    return jnp.stack([jnp.full(idx.shape, word, jnp.uint32), jnp.asarray(idx)], axis=1)


def training_keys(keys: jax.Array) -> jax.Array:
    """Random keys (..., 2) moved into purpose 0 (their first word's top two bits cleared)."""
    return keys.at[..., 0].set(keys[..., 0] & jnp.uint32(MAX_SEED))


def stream(purpose: str, seed: int) -> dict:
    """What a result file records about where its placements came from."""
    return {"purpose": check_purpose(purpose), "seed": _check_seed(seed)}
