"""Modality matching (issue 12 item 4): a VLA head with extra state inputs (by default the wrist
force/torque) against the same head with its default inputs.

    python experiments/modality_flow_head.py --scene desk --variant pi0 --n-demos 30 --eval-rollouts 50 \
        --out runs/modality --result results/modality/desk_pi0_force.json

Both heads train on the same demonstrations (one image store, ``<out>/<scene><n>`` unless
``--demos``, with one backbone-feature cache), with the same optimiser steps, seed and split, and
are evaluated on the same test placements; only ``DataConfig.extra_state`` differs: ``--extra``
(the 6 force/torque readings by default; ``object`` / ``target`` for the panel's and the fixture's
poses, ``mjxbench.vla.data.EXTRA_STATE``). Each arm is a full ``finetune_flow_head.py`` run under
``<out>/<scene>_<variant>_<arm>`` (resumable, its own artifact, which records ``extra_state`` so
``experiments/evaluate.py`` rebuilds the same inputs).
Writes ``--result`` (JSON: both arms' Table 2 rows, config, seed, git revision, versions) and
the markdown table beside it (same name, ``.md``).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Literal

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.bench.modality import ComparisonArgs, arm_row, write_comparison
from mjxbench.bench.stages import run
from mjxbench.commands import finetune_flow_head as ft
from mjxbench.learn.loop import run_cli
from mjxbench.vla import data as vdata
from mjxbench.vla.train import TrainConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args(ComparisonArgs):
    variant: Literal["pi0", "pi05", "openvla"] = "pi0"
    demos: pathlib.Path | None = None  # an image store; None: collect --n-demos into <out>/<scene><n>
    n_demos: int = 30
    extra: tuple[str, ...] = ("force",)  # the extra arm's state inputs (mjxbench.vla.data.EXTRA_STATE keys)
    result: pathlib.Path = pathlib.Path("results/modality/desk_pi0_force.json")
    eval_max_steps: int | None = None  # None: twice the longest demonstration (finetune_flow_head's rule)
    head: ft.Head = ft.Head()
    train: TrainConfig = TrainConfig()
    data: vdata.DataConfig = vdata.DataConfig()


def arms(args: Args) -> dict[str, tuple[str, ...]]:
    """arm name -> its DataConfig.extra_state (the force arm keeps the name its results were filed under)."""
    extra = vdata.check_extra_state(args.extra)
    return {"default": (), "wrist_force" if extra == ("force",) else "+".join(extra): extra}


def arm_args(args: Args, demos: pathlib.Path, extra_state: tuple[str, ...], arm: str) -> ft.Args:
    return ft.Args(scene=args.scene, variant=args.variant, demos=demos, n_demos=args.n_demos,
                   demo_seed=args.demo_seed, out=args.out / f"{args.scene}_{args.variant}_{arm}",
                   eval_rollouts=args.eval_rollouts, eval_seed=args.eval_seed, eval_max_steps=args.eval_max_steps,
                   latency_calls=3, tensorboard=False, head=args.head, train=args.train,
                   data=dataclasses.replace(args.data, extra_state=extra_state))


def demo_store(args: Args) -> pathlib.Path:
    if args.demos is not None:
        return args.demos
    # finetune_flow_head collects into <its out>/demos: one store both arms read.
    collecting = dataclasses.replace(arm_args(args, None, (), "default"), out=args.out / f"{args.scene}{args.n_demos}")
    return ft.get_demos(collecting)[0].path


def main(args: Args) -> dict:
    t0 = time.perf_counter()
    demos = demo_store(args)
    rows = [arm_row(arm, vdata.state_dim(extra), run(args, arm, ft.main, arm_args(args, demos, extra, arm)))
            for arm, extra in arms(args).items()]
    meta = args.meta(f"{args.variant} flow head", args.n_demos, demos, variant=args.variant)
    return write_comparison(rows, meta, args.result, args, time.perf_counter() - t0)


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
