"""Evaluate a policy on a scene under the paper's protocol (50 perturbed rollouts by default).

    python experiments/evaluate.py --scene desk --policy expert [--rollouts 50] [--seed 0] \
        [--checkpoint PATH] [--out results/desk_expert.json] [--video results/desk_expert.mp4]
"""

import dataclasses
import time
from pathlib import Path

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.eval.loading import POLICIES, load_policy, policy_action_space
from mjxbench.eval.report import format_result_row
from mjxbench.provenance import provenance, write_result_json


@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    policy: str = "expert"
    checkpoint: Path | None = None
    rollouts: int = 50
    seed: int = 0
    perturbation: str = "paper"
    max_steps: int | None = None
    chunk_size: int | None = None
    out: Path | None = None
    video: Path | None = None
    video_rollouts: int = 2


def main(args: Args) -> dict:
    if args.policy not in POLICIES:
        raise SystemExit(f"unknown policy {args.policy!r}; choose one of {sorted(POLICIES)}")
    action_space = policy_action_space(args.policy, args.checkpoint)
    env = make(args.scene, action_space=action_space, perturbation=args.perturbation)
    if args.policy == "flow" and args.checkpoint is not None and args.checkpoint.exists():
        from mjxbench.vla.policy import wrap_env

        # Vision policies see the camera images the checkpoint was trained on.
        env = wrap_env(env, args.checkpoint)
    policy, params = load_policy(args.policy, env, args.checkpoint)
    cfg = EvalConfig(n_rollouts=args.rollouts, seed=args.seed, max_steps=args.max_steps, chunk_size=args.chunk_size)
    t0 = time.perf_counter()
    evaluator = Evaluator(env, policy, cfg)
    result = evaluator.evaluate(params)
    result.update(
        policy=args.policy,
        checkpoint=str(args.checkpoint) if args.checkpoint else None,
        wall_seconds=time.perf_counter() - t0,
        compile_seconds=evaluator.compile_seconds,
        **provenance(args),
    )
    print(format_result_row(result))
    if args.video is not None:
        from mjxbench.eval.video import write_rollout_video

        write_rollout_video(env, policy, params, args.video, n=args.video_rollouts, seed=args.seed,
                            max_steps=evaluator.max_steps)
        print(f"wrote {args.video}")
    if args.out is not None:
        write_result_json(args.out, result)
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
