"""Modality matching (issue 12 item 4): the Stage I MLP with the frozen backbone's agent-view image
features as an extra input, against the same MLP with its default inputs [f_t, q_t, s_t].

    python experiments/collect_demos.py --scene desk --action-space joint_delta --n-demos 100 \
        --out runs/modality/desk100_joint_delta_images --collect.image-size 64 --collect.max-steps 300
    python experiments/modality_mlp.py --demos runs/modality/desk100_joint_delta_images --n-demos 100 \
        --result results/modality/desk_mlp_image.json

Both arms are ``train_mlp.py`` runs (Table 1's protocol: joint_delta demonstrations and actions,
150-step episodes) on the same demonstration store with images, same fit budget and seeds, on the
same test placements; only ``BCConfig.agent_image`` differs (the observation gains the 1280 pooled
EfficientNet-Lite0 features of the agent view, the VLA heads' encoder, cached beside the store).
Each arm's artifact records it, so ``experiments/evaluate.py`` renders the agent view for it.
Writes ``--result`` (JSON) and its markdown table (same name, ``.md``).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.agents.mlp_bc import BCConfig
from mjxbench.bench.modality import arm_row, write_comparison
from mjxbench.commands import train_mlp
from mjxbench.demos.filters import SmoothingConfig
from mjxbench.learn.loop import run_cli
from mjxbench.policies import artifact

ARMS = {"default": False, "agent_image": True}


@dataclasses.dataclass(frozen=True)
class Args:
    demos: pathlib.Path  # a joint_delta store collected with images
    scene: str = "desk"
    n_demos: int = 100
    demo_seed: int = 0
    seeds: int = 1
    out: pathlib.Path = pathlib.Path("runs/modality")
    result: pathlib.Path = pathlib.Path("results/modality/desk_mlp_image.json")
    eval_rollouts: int = 50
    eval_seed: int = 0
    episode_steps: int = 150
    # Table 1's desk MLP (checkpoints/desk_mlp): 5-sample smoothing, one pass.
    bc: BCConfig = BCConfig(smoothing=SmoothingConfig(window=5, passes=1))


def main(args: Args) -> dict:
    t0 = time.perf_counter()
    rows = []
    for arm, image in ARMS.items():
        result = train_mlp.main(train_mlp.Args(
            scene=args.scene, demos=args.demos, n_demos=args.n_demos, demo_seed=args.demo_seed,
            demo_action_space="joint_delta", action_space="joint_delta", seeds=args.seeds,
            out=args.out / f"{args.scene}_mlp_{arm}", episode_steps=args.episode_steps,
            eval_rollouts=args.eval_rollouts, eval_seed=args.eval_seed, tensorboard=False,
            bc=dataclasses.replace(args.bc, agent_image=image)))
        detail = result["overfit_detail"]
        inputs = artifact.read_spec(result["artifact"]).config["inputs"]
        rows.append(arm_row(arm, inputs, {**result, "final_train_loss": detail["final_train_loss"],
                                          "final_val_loss": detail["final_val_loss"]}))
    meta = {"learner": "MLP", "scene": args.scene, "n_demos": args.n_demos,
            "eval": {"n_rollouts": args.eval_rollouts, "seed": args.eval_seed}, "demos": str(args.demos)}
    return write_comparison(rows, meta, args.result, args, time.perf_counter() - t0)


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
