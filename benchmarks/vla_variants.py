"""Parameter counts and inference latency per chunk of the three VLA heads (not in CI).

    python benchmarks/vla_variants.py                          # paper sizes and the CPU default run's
    python benchmarks/vla_variants.py --horizons 50 --calls 50 --out /tmp/vla.json

Per variant and chunk length (openvla always predicts one step): the head's parameters by part
(pi0.5's trunk and action expert apart), the frozen backbone's, and the median wall time of
(a) the head alone predicting one chunk from features (pi0 / pi0.5: ``num_steps`` Euler steps,
pi0.5 first decodes its subtask text; openvla: 7 autoregressive tokens), and (b) one replanning
policy step as the rollout runs it: the backbone on the cameras the head reads, then the head
(what a robot waits for every ``replan_every`` control steps), and (c) a step that executes the
carried chunk. One observation (batch 1), jitted, compile excluded. The observation is synthetic
(random 64 px images, a state): the cost depends on shapes, not content.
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

from mjxbench.commands.finetune_flow_head import HORIZON, chunk_latency
from mjxbench.learn.normalize import Normalizer
from mjxbench.provenance import provenance, write_result_json
from mjxbench.vla import data as vdata
from mjxbench.vla.backbone import get_backbone
from mjxbench.vla.policy import make_vla_policy
from mjxbench.vla.variants import VARIANT_NAMES, make_policy_params, make_variant, variant_horizons


@dataclasses.dataclass(frozen=True)
class Args:
    variants: tuple[str, ...] = VARIANT_NAMES
    horizons: tuple[int, ...] = (50, HORIZON)  # pi0 / pi0.5 chunk lengths: the paper's, the CPU default run's
    image_size: int = 64
    backbone: str = "efficientnet_lite0"
    calls: int = 20  # timed calls per measurement (after one compiling call)
    out: pathlib.Path = pathlib.Path("benchmarks/vla_variants.json")


def count(tree) -> int:
    return int(sum(np.size(x) for x in jax.tree.leaves(tree)))


def median_ms(fn, args, calls: int) -> float:
    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def measure(name: str, horizon: int, args: Args, rng: np.random.Generator) -> dict:
    variant = make_variant(name, state_dim=vdata.STATE_DIM, **({} if name == "openvla" else {"horizon": horizon}))
    c = variant.config
    model = variant.init(jax.random.PRNGKey(0))
    cond = {k: rng.normal(size=(d,)).astype(np.float32) for k, d in c.feature_dims.items()}
    head_ms = median_ms(jax.jit(variant.predict_chunk), (model, cond, jax.random.PRNGKey(1)), args.calls)
    replan = 1 if name == "openvla" else min(5, c.horizon)
    sizes = {"agent": args.image_size, "wrist": args.image_size}
    policy = make_vla_policy(variant, replan, args.backbone, sizes)
    head = make_policy_params(variant, model, Normalizer.identity(c.state_dim), Normalizer.identity(c.action_dim))
    params = {"head": head, "backbone": get_backbone(args.backbone).variables(),
              "instruction": rng.normal(size=(c.text_dim,)).astype(np.float32)}
    obs = {f"images/{cam}": rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for cam, s in sizes.items()}
    obs.update(ee=np.array([0.5, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0], np.float32), suction=np.zeros(2, np.float32))
    step = chunk_latency(policy, params, obs, args.calls)
    by_part = {part: count(sub) for part, sub in model.items()}
    return {
        "variant": name,
        "horizon": c.horizon,
        "euler_steps": None if name == "openvla" else c.num_steps,
        "cameras": [cam for cam, key in vdata.CAMERA_KEYS.items() if key in c.feature_dims],
        "subtask_text": bool(c.subtasks),
        "knowledge_insulation": c.knowledge_insulation,
        "head_params": count(model),
        "head_params_by_part": by_part,
        "backbone_params": count(params["backbone"]),
        "head_chunk_ms": head_ms,
        "replan_step_ms": step["replan_ms"],
        "execute_step_ms": step["execute_ms"],
        "replan_every": replan,
    }


def main(args: Args) -> list[dict]:
    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.device_kind} x{jax.local_device_count()}, load {os.getloadavg()}")
    print("| variant | chunk | head params | backbone params | head chunk (ms) | replan step (ms) | execute step (ms) |")
    print("|---|---|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    rows = []
    for name, horizon in variant_horizons(args.variants, args.horizons):
        row = measure(name, horizon, args, rng)
        rows.append(row)
        print(f"| {name} | {row['horizon']} | {row['head_params'] / 1e6:.2f}M | {row['backbone_params'] / 1e6:.2f}M "
              f"| {row['head_chunk_ms']:.1f} | {row['replan_step_ms']:.1f} | {row['execute_step_ms']:.2f} |")
        write_result_json(args.out, {"rows": rows, "load": os.getloadavg(), **provenance(args)})
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
