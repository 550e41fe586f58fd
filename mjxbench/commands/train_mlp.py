"""Args and main of experiments/train_mlp.py, importable (experiments/benchmark.py runs them in-process).

Usage and what the command writes: experiments/train_mlp.py.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Literal

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax
import numpy as np

from mjxbench.agents.mlp_bc import BCConfig, artifact_config, make_bc, overfit_signal, seed_keys
from mjxbench.learn import image_input
from mjxbench.learn.curves import plot_history
from mjxbench.learn.demos import demo_steps, load_demos
from mjxbench.learn.loop import NOT_TRAINING, run_resumable
from mjxbench.envs import make
from mjxbench.envs.placements import stream
from mjxbench.eval.evaluator import EvalConfig, Evaluator, evaluate_pooled
from mjxbench.eval.report import print_training_summary
from mjxbench.policies import artifact
from mjxbench.policies.export import recipe
from mjxbench.logs import cli_log
from mjxbench.provenance import provenance, write_result_json

@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    demos: pathlib.Path | None = None  # episode store; None: collect --n-demos with the scripted expert
    n_demos: int | None = None  # demonstrations to use (default: collect 10, or all of --demos)
    demo_seed: int = 0
    collect_batch: int = 16  # fresh demonstrations per program run (train_dqn.py's --collect-batch says why)
    demo_action_space: Literal["ee_delta", "joint_delta"] = "ee_delta"  # how collected demos are driven
    action_space: Literal["ee_delta", "joint_delta"] | None = None  # how the policy acts (default: as the demos)
    deadband: float = 0.5  # joint_delta: a joint moves once its accumulated predicted motion reaches this fraction of a step
    seeds: int = 1
    out: pathlib.Path = pathlib.Path("runs/mlp")
    resume: bool = False
    perturbation: str = "paper"
    episode_steps: int = 150
    eval_rollouts: int = 16  # per seed, perturbed placements (the paper's protocol: 50)
    fixed_rollouts: int = 1  # at the fixed placement; the MLP policy there is deterministic
    eval_seed: int = 0  # seed of the test placement stream (disjoint from the demonstrations' by construction)
    checkpoint_every: int = 5
    tensorboard: bool = True  # write <out>/tensorboard event files (losses, throughput, evaluation)
    bc: BCConfig = BCConfig()
    backbone: str = "efficientnet_lite0"  # --bc.agent-image: the frozen encoder of the agent view (the VLA heads')

    def __post_init__(self):
        if self.fixed_rollouts < 1:
            raise ValueError(f"fixed_rollouts={self.fixed_rollouts} must be >= 1 (Table 1's fixed-placement column)")
        image_input.check_store(self.bc.agent_image, self.demos, "--bc.agent-image")


def main(args: Args) -> dict:
    t_start = time.perf_counter()
    demo_env = make(args.scene, action_space=args.demo_action_space, perturbation=args.perturbation,
                    episode_steps=args.episode_steps)
    n_demos = args.n_demos if args.n_demos is not None or args.demos is not None else 10
    episodes, demo_info = load_demos(demo_env, args.demos, n_demos, args.demo_seed, args.collect_batch)
    images, image = (image_input.demo_features(args.demos, demo_info["count"], args.backbone) if args.bc.agent_image
                     else (None, None))
    steps = demo_steps(episodes, args.bc.smoothing, images)
    train, val = steps.split(args.bc.val_fraction, args.demo_seed)
    problem = make_bc(train, val, args.bc)
    print(f"[{args.scene}] {demo_info['count']} demonstrations ({demo_info['source']}): {len(problem.train['dq'])} "
          f"training / {len(problem.val['dq'])} validation steps")
    action_space = args.action_space or demo_info["action_space"]
    artifact_cfg = artifact_config(problem, args.bc.hidden, action_space, args.deadband, image)
    state = jax.jit(jax.vmap(problem.fitter.init))(seed_keys(range(args.seeds)))
    fit_chunk = jax.jit(jax.vmap(problem.fitter.chunk, in_axes=(0, None, None)))
    chunk = lambda s: fit_chunk(s, problem.train, problem.val)  # noqa: E731
    meta = {
        "trainer": "train_mlp",
        "scene": args.scene,
        "config": {k: v for k, v in dataclasses.asdict(args).items()
                   if k not in NOT_TRAINING},
        "demos": demo_info,
        "network": {"hidden": list(args.bc.hidden), "inputs": int(train.obs.shape[1]), "outputs": int(problem.dq_norm.center.shape[0]) + 1},
        "artifact": recipe("mlp", artifact_cfg, args.scene),
    }

    def postfix(stage, row):
        return {"loss": f"{np.mean(row['train_loss']):.3g}", "val": f"{np.mean(row['val_loss']):.3g}"}

    log = cli_log(args, {"fit": {"updates": args.bc.fit.steps_per_chunk}})
    t_train = time.perf_counter()
    # The deployed BCParams' fields beside the weights, so any checkpoint exports to an artifact.
    constants = {"obs_norm": problem.obs_norm, "dq_norm": problem.dq_norm}
    state, history = run_resumable([("fit", chunk, problem.fitter.chunks)], state, directory=args.out / "checkpoints",
                                        meta=meta, resume=args.resume, every=args.checkpoint_every, postfix=postfix,
                                        desc=f"mlp {args.scene}", constants=constants, on_row=log.row)
    train_seconds = time.perf_counter() - t_train
    curve = lambda key: np.asarray([row[key] for row in history], float)  # noqa: E731  (chunks, seeds)
    val_error = float(curve("val_joint_angle_error")[-1].mean())  # held-out one-step error of the regressed motion
    overfit = overfit_signal(curve("train_loss").mean(1), curve("val_loss").mean(1), args.bc.overfit_tolerance)
    error_name = "joint-angle error (rad/step)" if args.bc.target == "motion" else "label motion error (action units)"
    plot_history(history, args.out / "curves.png",
                      {"loss": ["train_loss", "val_loss"], error_name: ["train_joint_angle_error", "val_joint_angle_error"],
                       "suction accuracy": ["train_suction_accuracy", "val_suction_accuracy"]},
                      title=f"MLP on {args.scene} ({args.seeds} seed(s))")

    per_seed = [problem.params(jax.tree_util.tree_map(lambda a, i=i: a[i], state)) for i in range(args.seeds)]
    env = image_input.image_env(artifact_cfg, make(args.scene, action_space=action_space, perturbation=args.perturbation,
                                       episode_steps=args.episode_steps))
    policy, _ = artifact.build("mlp", artifact_cfg, env)
    evaluator = Evaluator(env, policy, EvalConfig(n_rollouts=args.eval_rollouts, seed=args.eval_seed,
                                                  fixed_rollouts=args.fixed_rollouts))
    result = evaluate_pooled(evaluator, [image_input.deploy(p, artifact_cfg) for p in per_seed])
    fixed = result.pop("fixed")
    policy_path = artifact.save(args.out / artifact.ARTIFACT_DIR, family="mlp", params=per_seed[0],
                                config=artifact_cfg, env=env, seed=0,
                                extra={"trainer": "train_mlp", "run": 0,
                                       "test": {"stream": stream("test", args.eval_seed), "n_rollouts": args.eval_rollouts,
                                                **result["per_seed"][0]}})
    log.rates(len(history), result)
    log.rates(len(history), fixed, "eval_fixed")
    log.close()
    result.update(
        policy="MLP",
        action_space=action_space,
        artifact=str(policy_path),
        n_demos=demo_info["count"],
        pickup_fixed=fixed["pickup"],
        fixed=fixed,
        # A label network's error is in ee_delta action units, not radians: Table 1's column stays empty.
        **({"joint_angle_error": val_error} if args.bc.target == "motion"
           else {"joint_angle_error": None, "label_error": val_error}),
        overfit=overfit["overfit"],
        overfit_detail=overfit,
        demos=demo_info,
        history=history,
        train_seconds=train_seconds,
        wall_seconds=time.perf_counter() - t_start,
        **provenance(args),
    )
    path = write_result_json(args.out / "result.json", result)
    print_training_summary(f"MLP on {args.scene} ({args.seeds} seed(s) x {args.eval_rollouts} rollouts):", result, "loss",
                           {"result": path, "curves": args.out / "curves.png", "artifact": policy_path})
    return result
