"""LoRA adapters for any Flax params tree: ``W' = W + (alpha / rank) * A @ B``.

``lora_init`` builds a tree mirroring the selected kernels of ``params`` (only those), each a
``LoRAWeights`` with A ~ N(0, 1/fan_in) and B = 0, so a fresh adapter is the base model exactly.
Kernels are read as matrices ``(fan_in, fan_out)``: Dense kernels as they are, Conv kernels
``(*spatial, in, out)`` reshaped to ``(prod(spatial) * in, out)``. Multi-output DenseGeneral
kernels (e.g. ``(in, heads, head_dim)``) do not follow that layout: leave them out of
``targets`` (the heads in ``flow_head.py`` use plain 2-D Dense kernels throughout).

Fine-tune by differentiating only the adapter::

    loss_fn = lambda lora: variant.loss(lora_merge(base, lora), batch, key)[0]
    grads = jax.grad(loss_fn)(lora)

``lora_merge`` also stops gradients into ``base``, so it stays frozen even inside a ``jax.grad``
over both trees.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct, traverse_util

Path = tuple[str, ...]
Targets = Callable[[Path, jax.Array], bool]


@struct.dataclass
class LoRAWeights:
    a: jax.Array  # (fan_in, rank)
    b: jax.Array  # (rank, fan_out)
    scale: float = struct.field(pytree_node=False)  # alpha / rank; static, so never trained


def default_targets(path: Path, leaf: jax.Array) -> bool:
    """Every Dense or Conv kernel (biases, norms and embeddings stay frozen and unadapted)."""
    return path[-1] == "kernel" and jnp.ndim(leaf) >= 2


def trunk_targets(path: Path, leaf: jax.Array) -> bool:
    """The attention and MLP kernels of the heads' transformers (openpi adapts attn + FFN): the
    trunk, and pi0.5's action expert where the head has one.

    Input/output projections as narrow as action_dim or state_dim cannot hold openpi's ranks
    (16-32), so the heads are adapted where the width is.
    """
    return bool({"trunk", "expert"} & set(path)) and default_targets(path, leaf)


def _matrix_shape(kernel: jax.Array) -> tuple[int, int]:
    return math.prod(kernel.shape[:-1]), kernel.shape[-1]


def lora_init(
    params: Any,
    rank: int,
    key: jax.Array,
    targets: Targets = default_targets,
    alpha: float | None = None,
) -> dict:
    """Adapter tree for the leaves where ``targets(path, leaf)``; ``alpha`` defaults to rank."""
    if not isinstance(rank, int) or rank < 0:
        raise ValueError(f"lora_init: rank={rank!r}; must be an int >= 0.")
    scale = 0.0 if rank == 0 else (rank if alpha is None else alpha) / rank
    flat = traverse_util.flatten_dict(params)
    selected = [p for p, leaf in flat.items() if targets(p, leaf)]
    if not selected:
        raise ValueError(
            f"lora_init: targets matched no parameter; paths look like {['/'.join(p) for p in list(flat)[:4]]}."
        )
    keys = jax.random.split(key, len(selected))
    adapters = {}
    for k, path in zip(keys, selected, strict=True):
        kernel = flat[path]
        if jnp.ndim(kernel) < 2:
            raise ValueError(f"lora_init: {'/'.join(path)} has shape {kernel.shape}; LoRA needs a kernel.")
        fan_in, fan_out = _matrix_shape(kernel)
        if rank > min(fan_in, fan_out):
            raise ValueError(
                f"lora_init: rank={rank} exceeds layer {'/'.join(path)} "
                f"(kernel {tuple(kernel.shape)} as {fan_in}x{fan_out}); maximum rank there is "
                f"{min(fan_in, fan_out)}. Lower the rank or exclude the layer via targets."
            )
        a = jax.random.normal(k, (fan_in, rank), kernel.dtype) / math.sqrt(fan_in)
        adapters[path] = LoRAWeights(a=a, b=jnp.zeros((rank, fan_out), kernel.dtype), scale=scale)
    return traverse_util.unflatten_dict(adapters)


def lora_merge(base_params: Any, lora_params: dict) -> dict:
    """Base params with every adapted kernel replaced by ``W + scale * A @ B`` (base frozen)."""
    flat = traverse_util.flatten_dict(jax.lax.stop_gradient(base_params))
    for path, w in traverse_util.flatten_dict(lora_params).items():
        if path not in flat:
            raise ValueError(f"lora_merge: adapter {'/'.join(path)} has no matching base parameter.")
        kernel = flat[path]
        delta = (w.a @ w.b).reshape(kernel.shape)
        flat[path] = kernel + (w.scale * delta).astype(kernel.dtype)
    return traverse_util.unflatten_dict(flat)
