"""Modality matching (issue 12 item 4): an RL agent (the Stage I MLP or the DQN) with the frozen
backbone's agent-view image features as an extra input, against the same agent with its default
inputs [f_t, q_t, s_t].

    python experiments/collect_demos.py --scene desk --action-space joint_delta --n-demos 100 \
        --out runs/modality/desk100_joint_delta_images --collect.image-size 64 --collect.max-steps 300
    python experiments/modality_rl.py --learner mlp --demos runs/modality/desk100_joint_delta_images \
        --n-demos 100 --result results/modality/desk_mlp_image.json
    python experiments/modality_rl.py --learner dqn --demos runs/modality/desk100_joint_delta_images \
        --n-demos 100 --result results/modality/desk_dqn_image.json

Both arms are runs of the learner's own command (``train_mlp.py`` / ``train_dqn.py``; Table 1's
protocol: joint_delta demonstrations and actions, 150-step episodes) on the same demonstration
store with images, same budget and seeds, on the same test placements; only the learner's
``agent_image`` option differs (``BCConfig`` / ``DQNConfig``: the input gains the 1280 pooled
EfficientNet-Lite0 features of the agent view, the VLA heads' encoder, cached beside the store,
`mjxbench.learn.image_input`). Each arm's artifact records it, so ``experiments/evaluate.py``
renders the agent view for it. Writes ``--result`` (JSON) and its markdown table (same name, ``.md``).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Literal

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.agents.dqn import DQNConfig
from mjxbench.agents.mlp_bc import BCConfig
from mjxbench.bench.modality import ComparisonArgs, arm_row, write_comparison
from mjxbench.bench.stages import run
from mjxbench.commands import train_dqn, train_mlp
from mjxbench.demos.filters import SmoothingConfig
from mjxbench.learn.loop import run_cli
from mjxbench.policies import artifact

ARMS = {"default": False, "agent_image": True}


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args(ComparisonArgs):
    demos: pathlib.Path  # a joint_delta store collected with images
    learner: Literal["mlp", "dqn"] = "mlp"
    n_demos: int = 100
    seeds: int = 1
    result: pathlib.Path | None = None  # None: results/modality/<scene>_<learner>_image.json
    episode_steps: int = 150
    # Table 1's desk MLP (checkpoints/desk_mlp): 5-sample smoothing, one pass.
    bc: BCConfig = BCConfig(smoothing=SmoothingConfig(window=5, passes=1))
    dqn: DQNConfig = train_dqn.Args.dqn  # train_dqn.py's budget (offline, then online)


def arm_run(args: Args, image: bool, out: pathlib.Path) -> tuple[dict, int]:
    """(the arm's trainer result, the size of its policy's input vector)."""
    shared = dict(scene=args.scene, demos=args.demos, n_demos=args.n_demos, demo_seed=args.demo_seed, seeds=args.seeds,
                  out=out, episode_steps=args.episode_steps, eval_rollouts=args.eval_rollouts, eval_seed=args.eval_seed,
                  tensorboard=False)
    if args.learner == "mlp":
        result = run(args, out.name, train_mlp.main,
                     train_mlp.Args(**shared, demo_action_space="joint_delta", action_space="joint_delta",
                                    bc=dataclasses.replace(args.bc, agent_image=image)))
        size_key = "inputs"
    else:
        result = run(args, out.name, train_dqn.main,
                     train_dqn.Args(**shared, dqn=dataclasses.replace(args.dqn, agent_image=image)))
        size_key = "features"
    return result, int(artifact.read_spec(result["artifact"]).config[size_key])


def main(args: Args) -> dict:
    t0 = time.perf_counter()
    rows = []
    for arm, image in ARMS.items():
        result, inputs = arm_run(args, image, args.out / f"{args.scene}_{args.learner}_{arm}")
        detail = result["overfit_detail"]
        rows.append(arm_row(arm, inputs, {**result, "final_train_loss": detail["final_train_loss"],
                                          "final_val_loss": detail["final_val_loss"]}))
    path = args.result or pathlib.Path(f"results/modality/{args.scene}_{args.learner}_image.json")
    meta = args.meta(args.learner.upper(), args.n_demos, args.demos)
    return write_comparison(rows, meta, path, args, time.perf_counter() - t0)


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
