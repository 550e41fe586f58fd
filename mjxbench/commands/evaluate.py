"""Args and main of experiments/evaluate.py, importable (experiments/benchmark.py runs them in-process).

Usage and what the command writes: experiments/evaluate.py.
"""

import dataclasses
import time
from pathlib import Path

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.eval.loading import BUILTIN, artifact_path
from mjxbench.eval.report import format_result_row
from mjxbench.policies import artifact
from mjxbench.provenance import provenance, write_result_json

@dataclasses.dataclass(frozen=True)
class Args:
    scene: str | None = None  # default: the artifact's scene, or desk for a built-in policy
    policy: str = "expert"  # expert | random | noop | mlp | dqn | hrl | flow (with --checkpoint) | artifact path
    checkpoint: Path | None = None
    eval_rollouts: int = 50
    eval_seed: int = 0  # of the test placement stream
    perturbation: str = "paper"
    eval_max_steps: int | None = None  # None: the env's episode length
    eval_chunk_size: int | None = None  # rollouts per compiled program run (memory); None: all at once
    out: Path | None = None
    video: Path | None = None
    video_rollouts: int = 2

def main(args: Args) -> dict:
    with artifact_path(args.policy, args.checkpoint) as path:
        if path is None:
            env = make(args.scene or "desk", action_space="ee_delta", perturbation=args.perturbation)
            policy, params, spec = BUILTIN[args.policy](env), None, None
        else:
            spec = artifact.read_spec(path)
            env = make(args.scene or spec.scene, action_space=spec.action_space, perturbation=args.perturbation)
            env = artifact.env_for(path, env)  # e.g. the cameras a vision policy was trained on
            policy, params = artifact.load(path, env)
    cfg = EvalConfig(n_rollouts=args.eval_rollouts, seed=args.eval_seed, max_steps=args.eval_max_steps, chunk_size=args.eval_chunk_size)
    t0 = time.perf_counter()
    evaluator = Evaluator(env, policy, cfg)
    result = evaluator.evaluate(params)
    result.update(
        policy=args.policy if spec is None else spec.family,
        checkpoint=str(args.checkpoint) if args.checkpoint else None,
        artifact=None if spec is None else {"path": str(spec.path), "family": spec.family, "command": spec.command,
                                            "git_rev": spec.provenance.get("git_rev"), "sha256": spec.params["sha256"]},
        wall_seconds=time.perf_counter() - t0,
        compile_seconds=evaluator.compile_seconds,
        **provenance(args),
    )
    print(format_result_row(result))
    if args.video is not None:
        from mjxbench.eval.video import write_rollout_video

        write_rollout_video(env, policy, params, args.video, n=args.video_rollouts, seed=args.eval_seed,
                            max_steps=evaluator.max_steps)
        print(f"wrote {args.video}")
    if args.out is not None:
        write_result_json(args.out, result)
        print(f"wrote {args.out}")
    return result
