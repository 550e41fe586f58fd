"""Training steps/s of the VLA heads (the jitted chunk ``finetune_flow_head.py`` runs; not in CI).

    python benchmarks/vla_train_throughput.py                              # pi0, batch 64, 10-step chunk
    python benchmarks/vla_train_throughput.py --variants pi0 pi05 openvla --horizons 10 50

Times ``mjxbench.vla.train.make_chunk`` (``steps_per_chunk`` optimiser steps in one ``lax.scan``,
minibatches drawn on device, the validation loss at its end) on synthetic frames of the real
shapes (``--frames`` frames in episodes of 100, backbone-sized features): the cost depends on
shapes, not content. Reports steps/s after a compiling call, the compile time, and the load.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import time

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax
import numpy as np

from mjxbench.provenance import provenance, write_result_json
from mjxbench.vla import data as vdata
from mjxbench.vla.train import TrainConfig, init_train_state, make_chunk, validation_subset
from mjxbench.vla.variants import make_variant, variant_horizons


@dataclasses.dataclass(frozen=True)
class Args:
    variants: tuple[str, ...] = ("pi0",)
    horizons: tuple[int, ...] = (10,)
    batch_size: int = 64
    steps_per_chunk: int = 25
    frames: int = 1000
    repeats: int = 3  # timed chunks after the compiling one
    out: pathlib.Path = pathlib.Path("benchmarks/vla_train_throughput.json")


def synthetic_frames(n: int, rng: np.random.Generator) -> vdata.Frames:
    lengths = tuple(np.diff(np.r_[np.arange(0, n, 100), n]).tolist())
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return vdata.Frames(agent_image=f32(n, 1280), wrist_image=f32(n, 1280), instruction=f32(n, 384),
                        state=f32(n, vdata.STATE_DIM), action=f32(n, 7), prev_action=f32(n, 7),
                        phase=(np.arange(n) % 5).astype(np.int32), lengths=lengths)


def measure(name: str, horizon: int, args: Args, frames: vdata.Frames) -> dict:
    variant = make_variant(name, state_dim=vdata.STATE_DIM, **({} if name == "openvla" else {"horizon": horizon}))
    cfg = TrainConfig(steps=args.steps_per_chunk, steps_per_chunk=args.steps_per_chunk, batch_size=args.batch_size,
                      warmup_steps=0)
    state_norm, action_norm = vdata.fit_normalizers(frames)
    train = vdata.training_batch(frames, variant, state_norm, action_norm)
    val = validation_subset(train, cfg.val_examples)
    chunk = jax.jit(make_chunk(variant, cfg))
    state = init_train_state(variant, cfg)
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(chunk(state, train, val, None))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(args.repeats):
        state, _ = chunk(state, train, val, None)
    jax.block_until_ready(state)
    per_chunk = (time.perf_counter() - t0) / args.repeats
    return {"variant": name, "horizon": variant.config.horizon, "batch_size": args.batch_size,
            "steps_per_s": args.steps_per_chunk / per_chunk, "compile_s": first - per_chunk,
            "load": os.getloadavg()}


def main(args: Args) -> list[dict]:
    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.device_kind} x{jax.local_device_count()}, load {os.getloadavg()}")
    frames = synthetic_frames(args.frames, np.random.default_rng(0))
    rows = []
    for name, horizon in variant_horizons(args.variants, args.horizons):
        row = measure(name, horizon, args, frames)
        rows.append(row)
        print(f"{name} horizon {row['horizon']} batch {row['batch_size']}: {row['steps_per_s']:.2f} steps/s "
              f"(compile {row['compile_s']:.0f} s; load {row['load'][0]:.1f})")
        write_result_json(args.out, {"rows": rows, **provenance(args)})
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
