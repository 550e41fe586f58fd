"""Trainer of the VLA heads on cached demonstration features: from scratch, or LoRA adaptation.

Every chunk of ``steps_per_chunk`` optimiser steps is one jitted ``lax.scan`` (uniform minibatches
drawn on device from the normalised training examples of ``mjxbench.vla.data.training_batch``);
``mjxbench.learn.loop.run_resumable`` runs the chunks with a progress bar, orbax
checkpoints and resume, and keeps one history row per chunk (mean training metrics over the chunk,
the validation loss at its end with a fixed key, so the validation curve is comparable).

A jitted chunk's program depends on the shapes of the training and validation sets. ``fit(...,
pad_to=N)`` pads both to fixed sizes (the real size becomes an argument), so training sets of every
size up to N, e.g. the demo counts of ``experiments/pretrain_flow_head.py``'s compare stage, run one
compiled program; the jitted chunk is also kept per (variant, config), so a later ``fit`` in the
same process reuses it without tracing.

With ``lora_rank > 0`` only adapters on the transformer trunk's kernels (``lora.trunk_targets``,
openpi's attention + MLP choice) are optimised; the base head is an argument of the jitted chunk,
merged inside the loss with its gradient stopped, so it stays frozen.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from mjxbench.learn.loop import run_resumable
from mjxbench.vla.lora import lora_init, lora_merge, trunk_targets


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    # The defaults learn the desk task from 10 clean-label demos with a 10-step chunk on CPU
    # (issue 13: pickup 100% [72, 100] on 10 test placements); 400 steps at 3e-4 (with noisy
    # labels and a 50-step chunk) left the flow loss at 0.31 and 0% pickup.
    steps: int = 1000
    batch_size: int = 32
    learning_rate: float = 1e-3  # peak, after linear warmup; cosine decay to final_lr_fraction
    warmup_steps: int = 50
    final_lr_fraction: float = 0.1
    weight_decay: float = 1e-4
    grad_clip: float = 1.0  # global norm
    steps_per_chunk: int = 25  # optimiser steps per jitted chunk = per history row / bar tick
    checkpoint_every: int = 4  # chunks
    seed: int = 0
    lora_rank: int = 0  # > 0: train only rank-r adapters on a frozen base (needs a base head)
    lora_alpha: float | None = None  # adapter scale alpha / rank; None: alpha = rank
    val_examples: int = 256  # validation examples scored after every chunk

    def __post_init__(self):
        for name in ("steps", "batch_size", "steps_per_chunk", "checkpoint_every", "val_examples"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)} must be >= 1.")
        if self.steps % self.steps_per_chunk:
            raise ValueError(
                f"TrainConfig.steps={self.steps} must be a multiple of steps_per_chunk={self.steps_per_chunk} "
                f"(e.g. {math.ceil(self.steps / self.steps_per_chunk) * self.steps_per_chunk})."
            )
        if not self.learning_rate > 0:
            raise ValueError(f"TrainConfig.learning_rate={self.learning_rate} must be > 0.")
        if not 0 <= self.warmup_steps < self.steps:  # the cosine decay after the warmup needs a step
            raise ValueError(
                f"TrainConfig.warmup_steps={self.warmup_steps} must be in [0, steps={self.steps}): "
                "lower the warmup or train for more steps."
            )
        if not 0 <= self.final_lr_fraction <= 1:
            raise ValueError(f"TrainConfig.final_lr_fraction={self.final_lr_fraction} must be in [0, 1].")
        if self.lora_rank < 0:
            raise ValueError(f"TrainConfig.lora_rank={self.lora_rank} must be >= 0 (0: train the whole head).")

    @property
    def chunks(self) -> int:
        return self.steps // self.steps_per_chunk


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.learning_rate,
        warmup_steps=cfg.warmup_steps,
        decay_steps=cfg.steps,
        end_value=cfg.learning_rate * cfg.final_lr_fraction,
    )
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adamw(schedule, weight_decay=cfg.weight_decay))


def max_lora_rank(base_params) -> tuple[int, str]:
    """(largest rank every adapted trunk kernel can hold, the narrowest kernel's path)."""
    flat = traverse_util.flatten_dict(base_params)
    # LoRA reads a kernel as a (fan_in, fan_out) matrix; its rank is bounded by the smaller side.
    sizes = {
        "/".join(p): min(math.prod(leaf.shape[:-1]), leaf.shape[-1])
        for p, leaf in flat.items()
        if trunk_targets(p, leaf)
    }
    if not sizes:
        raise ValueError("the head has no transformer trunk kernels to adapt with LoRA")
    narrowest = min(sizes, key=sizes.get)
    return sizes[narrowest], narrowest


def check_lora_rank(base_params, rank: int) -> None:
    """Raise a ValueError naming the limit when ``rank`` cannot fit the head's trunk kernels."""
    limit, where = max_lora_rank(base_params)
    if not 1 <= rank <= limit:
        raise ValueError(
            f"--lora-rank {rank} does not fit this head: its trunk kernels allow ranks 1..{limit} "
            f"(the narrowest, {where}, is {limit} wide); pass --lora-rank between 1 and {limit}"
        )


def init_train_state(variant, cfg: TrainConfig, base=None) -> dict:
    """{"params": trainable tree, "opt": optimiser state, "key"}: the pytree checkpoints hold.

    ``base``: a trained head's params. With ``lora_rank`` the trainable tree is the adapters
    (zero-initialised B, so training starts exactly at ``base``); without, a copy of ``base``
    (full fine-tuning) or, when None, a fresh initialisation.
    """
    key = jax.random.PRNGKey(cfg.seed)
    init_key, key = jax.random.split(key)
    if cfg.lora_rank:
        if base is None:
            raise ValueError(
                f"lora_rank={cfg.lora_rank} trains adapters on a frozen, already trained head: "
                "pass --from CHECKPOINT (a head trained on another scene), or --lora-rank 0"
            )
        check_lora_rank(base, cfg.lora_rank)
        params = lora_init(base, cfg.lora_rank, init_key, trunk_targets, cfg.lora_alpha)
    else:
        params = variant.init(init_key) if base is None else base
    return {"params": params, "opt": make_optimizer(cfg).init(params), "key": key}


def head_params(state: Mapping[str, Any], cfg: TrainConfig, base=None):
    """The head's weights after training: the trained tree, or ``base`` with the adapters merged."""
    return lora_merge(base, state["params"]) if cfg.lora_rank else state["params"]


def validation_subset(batch: Mapping[str, Any] | None, n: int):
    """At most ``n`` examples spread evenly over ``batch`` (all of it when smaller)."""
    if batch is None:
        return None
    total = batch["actions"].shape[0]
    idx = np.unique(np.linspace(0, total - 1, min(n, total)).astype(np.int64))
    return jax.tree.map(lambda x: x[idx], batch)


def pad_rows(batch: Mapping[str, Any], rows: int):
    """``batch`` with its last example repeated up to ``rows`` examples (real data: no NaN to mask)."""
    n = batch["actions"].shape[0]
    if rows < n:
        raise ValueError(f"cannot pad {n} training examples to pad_to={rows}: pass pad_to >= {n} "
                         "(the size of the largest training set that is to share the program)")
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], rows - n, axis=0)]), batch)


def make_chunk(variant, cfg: TrainConfig):
    """-> chunk(state, train, val, base, n_train=None, val_weights=None) -> (state, metrics):
    ``steps_per_chunk`` optimiser steps.

    ``n_train`` (an int32 scalar): minibatches come from the first ``n_train`` examples of ``train``
    only (None: all of them). ``val_weights`` (one 0/1 weight per example of ``val``): the validation
    metrics are the weighted means of each example scored on its own (None: of the whole ``val``
    scored as one batch, whose noise draws depend on its size).
    """
    optimizer = make_optimizer(cfg)

    def loss(params, base, batch, key):
        head = lora_merge(base, params) if cfg.lora_rank else params
        return variant.loss(head, batch, key)

    def validate(params, base, val, weights):
        # One fixed key: the validation curve moves only when the weights do.
        key = jax.random.PRNGKey(cfg.seed + 1)
        if weights is None:
            return loss(params, base, val, key)[1]
        # The losses average over their batch; scoring examples one by one lets padding weigh nothing.
        def one(example, k):
            return loss(params, base, jax.tree.map(lambda x: x[None], example), k)[1]

        per_example = jax.vmap(one)(val, jax.random.split(key, weights.shape[0]))
        return {k: jnp.sum(v * weights) / jnp.sum(weights) for k, v in per_example.items()}

    def chunk(state, train, val, base, n_train=None, val_weights=None):
        # A traced n_train draws the same indices as the static size (jax.random.randint).
        n = train["actions"].shape[0] if n_train is None else n_train

        def step(carry, _):
            params, opt, key = carry
            key, k_idx, k_loss = jax.random.split(key, 3)
            idx = jax.random.randint(k_idx, (cfg.batch_size,), 0, n)
            batch = jax.tree.map(lambda x: x[idx], train)
            (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(params, base, batch, k_loss)
            updates, opt = optimizer.update(grads, opt, params)
            metrics = {**metrics, "grad_norm": optax.tree.norm(grads)}
            return (optax.apply_updates(params, updates), opt, key), metrics

        carry = (state["params"], state["opt"], state["key"])
        (params, opt, key), metrics = jax.lax.scan(step, carry, None, length=cfg.steps_per_chunk)
        out = {f"train_{k}": jnp.mean(v) for k, v in metrics.items()}
        if val is not None:
            out.update({f"val_{k}": v for k, v in validate(params, base, val, val_weights).items()})
        return {"params": params, "opt": opt, "key": key}, out

    return chunk


@functools.lru_cache(maxsize=8)  # the compare stage holds 2 (full and scratch share one; LoRA)
def jitted_chunk(variant, cfg: TrainConfig):
    """``jax.jit(make_chunk(variant, cfg))``, one per (variant, config): a later fit of the same head and
    settings (the compare stage's next method or demo count) finds its compiled program in memory."""
    return jax.jit(make_chunk(variant, cfg))


@dataclasses.dataclass(frozen=True)
class TrainResult:
    head: Any  # trained head params (adapters merged)
    history: list[dict]
    steps_per_second: float | None  # after the first (compiling) chunk; None if it was the only one
    seconds: float
    compile_seconds: float | None  # first chunk of this fit (compile + run; run only when jitted_chunk had it)


def fit(
    variant,
    train_batch: Mapping[str, Any],
    val_batch: Mapping[str, Any] | None,
    cfg: TrainConfig,
    *,
    directory,
    meta: Mapping[str, Any],
    resume: bool = False,
    base=None,
    on_row=None,
    pad_to: int | None = None,
) -> TrainResult:
    """Train ``variant`` on normalised examples; checkpoints under ``directory`` (resumable).

    ``meta`` identifies the run: resuming from a checkpoint with other meta raises CheckpointError.
    ``on_row`` is ``run_resumable``'s per-chunk hook (e.g. ``mjxbench.logs.TrainLog.row``).
    ``pad_to``: pad the training set to this many examples and the validation subset to
    ``cfg.val_examples``, so every training set of up to ``pad_to`` examples (with or without a base)
    runs one compiled program. Minibatches are the same as unpadded (drawn from the real examples
    with the same key); the validation metrics are means over the real examples, each scored with
    its own noise draw (unpadded: one draw for the whole subset), so the val flow loss differs by
    that Monte-Carlo noise while the deterministic terms (subtask / phase cross-entropy) agree.
    """
    state = init_train_state(variant, cfg, base)
    val = validation_subset(val_batch, cfg.val_examples)
    padding = ()
    if pad_to is not None:
        # Real sizes become data: scalar and weights, not shapes.
        n_train = jnp.asarray(train_batch["actions"].shape[0], jnp.int32)
        train_batch = pad_rows(train_batch, pad_to)
        weights = None
        if val is not None:
            weights = (jnp.arange(cfg.val_examples) < val["actions"].shape[0]).astype(jnp.float32)
            val = pad_rows(val, cfg.val_examples)
        padding = (n_train, weights)
    jitted = jitted_chunk(variant, cfg)
    durations: list[float] = []
    # Only the LoRA loss reads the frozen base; full fine-tuning trains a copy of it (the state), so
    # it compiles to the same program as training from scratch on the same data (one cache entry:
    # a restored head's leaves have init's avals, no weak types).
    frozen = base if cfg.lora_rank else None

    def timed_chunk(state):
        t0 = time.perf_counter()
        out = jax.block_until_ready(jitted(state, train_batch, val, frozen, *padding))
        durations.append(time.perf_counter() - t0)
        return out

    def postfix(_, row):
        shown = {"loss": f"{row['train_loss']:.3g}"}
        if "val_loss" in row:
            shown["val"] = f"{row['val_loss']:.3g}"
        return shown

    t0 = time.perf_counter()
    state, history = run_resumable(
        [("fit", timed_chunk, cfg.chunks)],
        state,
        directory=directory,
        meta=meta,
        resume=resume,
        every=cfg.checkpoint_every,
        postfix=postfix,
        desc=f"{variant.name} ({f'LoRA r={cfg.lora_rank}' if cfg.lora_rank else 'full'})",
        on_row=on_row,
    )
    seconds = time.perf_counter() - t0
    rate = cfg.steps_per_chunk * (len(durations) - 1) / sum(durations[1:]) if len(durations) > 1 else None
    return TrainResult(
        head=head_params(state, cfg, base),
        history=history,
        steps_per_second=rate,
        seconds=seconds,
        compile_seconds=durations[0] if durations else None,
    )
