"""Args and main of experiments/train_dqn.py, importable (experiments/benchmark.py runs them in-process).

Usage and what the command writes: experiments/train_dqn.py.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
import time
from typing import Literal

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from mjxbench import programs
from mjxbench.agents.dqn import DQNConfig, NoiseConfig, artifact_config, make_trainer, run_keys, select_alpha
from mjxbench.agents.hrl import HRLConfig, make_hrl
from mjxbench.agents.hrl import artifact_config as hrl_artifact_config
from mjxbench.agents.mlp_bc import overfit_signal
from mjxbench.learn import image_input
from mjxbench.learn.curves import plot_history
from mjxbench.learn.demos import demo_steps, load_demos
from mjxbench.learn.loop import NOT_TRAINING, run_resumable
from mjxbench.envs import make
from mjxbench.envs.placements import stream
from mjxbench.eval.evaluator import EvalConfig, Evaluator, evaluate_pooled
from mjxbench.eval.report import format_rate, print_training_summary
from mjxbench.policies import artifact
from mjxbench.policies.core import env_identity
from mjxbench.policies.export import recipe
from mjxbench.logs import cli_log
from mjxbench.provenance import provenance, write_result_json

# HRL needs more than DQN's 10: its high level regresses the grasp pose from 8 training episodes
# to 1.4 cm on held-out ones (the touch tolerance is 1.2 cm), and 155 validation steps cannot tell
# its alphas apart (0.57 vs 0.56 agreement; the one chosen, 10, then picked up 0/16). With 30: 0.8
# cm, 0.78 vs 0.58, and 100% pickups on 16 test placements (benchmarks/RESULTS.md, 2026-12-15).
DEFAULT_DEMOS = {"dqn": 10, "hrl": 30}


@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    agent: Literal["dqn", "hrl"] = "dqn"
    demos: pathlib.Path | None = None  # episode store; None: collect --n-demos with the scripted expert
    n_demos: int | None = None  # demonstrations to use (default: collect DEFAULT_DEMOS[agent], or all of --demos)
    demo_seed: int = 0
    # Fresh demonstrations collected per program run; on a GPU all of --n-demos at once (100 desk demos
    # 16 at a time took 53 of a warm 98 s DQN run on an H100). Same placements, but another batch
    # layout rounds differently, so same numbers need the same value.
    collect_batch: int = 16
    seeds: int = 1  # training seeds (each alpha of --dqn.alphas is run with every seed)
    out: pathlib.Path = pathlib.Path("runs/dqn")
    resume: bool = False
    perturbation: str = "paper"
    episode_steps: int = 150  # online and evaluation episode length (the expert aligns in ~80)
    eval_rollouts: int = 16  # per seed, perturbed placements (the paper's protocol: 50)
    fixed_rollouts: int = 1  # at the fixed placement; a greedy policy there is deterministic
    eval_seed: int = 0  # seed of the test placement stream (disjoint from the demonstrations' by construction)
    checkpoint_every: int = 5  # chunks
    tensorboard: bool = True  # write <out>/tensorboard event files (losses, online success, throughput, evaluation)
    dqn: DQNConfig = DQNConfig(offline_updates=2000, online_iterations=200, steps_per_chunk=100)
    hrl: HRLConfig = HRLConfig()  # the subgoal network (used with --agent hrl)
    backbone: str = "efficientnet_lite0"  # --dqn.agent-image: the frozen encoder of the agent view (the VLA heads')

    def __post_init__(self):
        if self.fixed_rollouts < 1:
            raise ValueError(f"fixed_rollouts={self.fixed_rollouts} must be >= 1 (Table 1's fixed-placement column)")
        if self.dqn.agent_image and self.agent != "dqn":
            raise ValueError(f"--dqn.agent-image is an input of the plain DQN's Q-network; drop it or pass --agent dqn "
                             f"(got --agent {self.agent})")
        image_input.check_store(self.dqn.agent_image, self.demos, "--dqn.agent-image")


def run_meta(args: Args, demo_info: dict, trainer, artifact_cfg: dict) -> dict:
    """What a checkpoint must match to be resumed by this run."""
    config = dataclasses.asdict(args)
    for key in NOT_TRAINING:
        config.pop(key)
    return {
        "trainer": "train_dqn",
        "scene": args.scene,
        "config": config,
        "demos": demo_info,
        "network": {"hidden": list(args.dqn.hidden), "dueling": args.dqn.dueling, "num_actions": trainer.net.num_actions,
                    "heads": trainer.encoder.heads, "input_size": trainer.encoder.size},
        "artifact": recipe(args.agent, artifact_cfg, args.scene, {"metric": "val_accuracy", "groups": len(args.dqn.alphas)}),
    }


_CHUNKS: dict[str, dict] = {}  # this process's jitted DQN chunks, by what their trainer closes over


def shared_chunks(args: Args, env, trainer) -> dict:
    """The jitted chunks of an earlier run in this process whose trainer closes over the same env,
    config and demonstration constants ({} to fill, else theirs): the benchmark's noise-ablation arm
    then runs Stage I's DQN programs (the noise is state data) without tracing them again. HRL
    trainers close over their subgoal network too, so each keeps its own."""
    if args.agent != "dqn" or env_identity(env) is None:
        return {}
    key = programs.fingerprint(env_identity(env), dataclasses.replace(args.dqn, noise=NoiseConfig()), trainer.consts)
    return _CHUNKS.setdefault(key, {})


def main(args: Args) -> dict:
    t_start = time.perf_counter()
    env = make(args.scene, action_space="joint_delta", perturbation=args.perturbation, episode_steps=args.episode_steps)
    n_demos = args.n_demos if args.n_demos is not None or args.demos is not None else DEFAULT_DEMOS[args.agent]
    episodes, demo_info = load_demos(env, args.demos, n_demos, args.demo_seed, args.collect_batch)
    # Seconds per phase, so a wall-time target can be read against what is not training.
    phases = {"demos": time.perf_counter() - t_start}
    if demo_info["action_space"] != "joint_delta":
        print(f"warning: {args.demos} was collected in {demo_info['action_space']!r}; its joint_delta labels are "
              "quantised from the recorded motion, not the actions that produced it", file=sys.stderr)
    images, image = (image_input.demo_features(args.demos, demo_info["count"], args.backbone) if args.dqn.agent_image
                     else (None, None))
    steps = demo_steps(episodes, images=images)
    # With image features the online and the test envs render the agent view the Q-network reads.
    env = image_input.image_env(image_input.config_entry(image), env)
    train, val = steps.split(args.dqn.val_fraction, args.demo_seed)
    print(f"[{args.scene}] {demo_info['count']} demonstrations ({demo_info['source']}): {len(train.action)} training / "
          f"{len(val.action)} validation steps")
    hrl_curves = None
    if args.agent == "hrl":
        agent = make_hrl(env, args.hrl, args.dqn, train, val, seed=args.demo_seed)
        trainer, hrl_curves = agent.trainer, agent.subgoal_history
        artifact_cfg = hrl_artifact_config(agent, args.dqn, args.hrl)
        print(f"subgoal network: phase accuracy {hrl_curves['val_phase_accuracy'][-1]:.3f}, subgoal position error "
              f"{hrl_curves['val_subgoal_pos_error'][-1]:.4f} m (validation)")
    else:
        trainer = make_trainer(env, args.dqn, train, val, features=image_input.bound_reader(image))
        artifact_cfg = artifact_config(trainer, args.dqn, image)

    seeds = list(range(args.seeds))
    keys, alphas = run_keys(args.dqn, seeds)
    state = jax.jit(jax.vmap(trainer.init))(keys, alphas)
    shared = shared_chunks(args, env, trainer)

    def chunk(name, fn, place=lambda tree: tree):
        jitted = shared.get(name) or shared.setdefault(name, jax.jit(jax.vmap(fn, in_axes=(0, None, None))))
        return lambda s: jitted(*place((s, trainer.demo, trainer.val)))

    # The online phase splits its envs over the host's devices; a resumed state arrives on one.
    stages = [("offline", chunk("offline", trainer.offline), trainer.offline_chunks),
              ("online", chunk("online", trainer.online, trainer.place), trainer.online_chunks)]

    def postfix(stage, row):
        shown = {"td": np.mean(row["td"]), "val_acc": np.mean(row["val_accuracy"])}
        if stage == "online":
            shown["pickup"] = np.nanmean(row["online_pickup"]) if row["episodes"] and np.any(row["episodes"]) else float("nan")
        return {k: f"{v:.3g}" for k, v in shown.items()}

    meta = run_meta(args, demo_info, trainer, artifact_cfg)
    c = args.dqn
    log = cli_log(args, {"offline": {"updates": c.steps_per_chunk},
                         "online": {"env_steps": c.steps_per_chunk * c.num_envs, "updates": c.steps_per_chunk * c.updates_per_iteration}})
    if hrl_curves is not None:
        log.curves("subgoal", hrl_curves)
    t_train = time.perf_counter()
    phases["setup"] = t_train - t_start - phases["demos"]
    # The deployed QParams' fields beside the weights, so any checkpoint exports to an artifact.
    constants = {"consts": trainer.consts, "epsilon": jnp.zeros((), jnp.float32)}
    state, history = run_resumable(stages, state, directory=args.out / "checkpoints", meta=meta,
                                        resume=args.resume, every=args.checkpoint_every, postfix=postfix,
                                        desc=f"{args.agent} {args.scene}", constants=constants, on_row=log.row)
    train_seconds = phases["train"] = time.perf_counter() - t_train

    choice = select_alpha(args.dqn, history[-1]["val_accuracy"], len(seeds))
    runs = choice["runs"]
    pick = lambda key: np.asarray([row[key] for row in history], float)[:, runs].mean(1)  # noqa: E731
    # Overfitting to the demonstrations is read off the offline phase, which fits only them; the
    # online phase changes the training data itself.
    offline = np.array([row["stage"] == "offline" for row in history])
    phase = offline if offline.sum() >= 2 else slice(None)
    overfit = overfit_signal(pick("train_td")[phase], pick("val_td")[phase])
    plot_history(history, args.out / "curves.png",
                      {"TD loss": ["train_td", "val_td"], "margin loss": ["train_margin", "val_margin"],
                       "held-out action agreement": ["val_accuracy"], "online episodes": ["online_pickup", "online_place"]},
                      title=f"{args.agent.upper()} on {args.scene}: all runs (seeds x alphas {list(args.dqn.alphas)})")

    t_eval = time.perf_counter()
    policy, _ = artifact.build(args.agent, artifact_cfg, env)
    per_run = [trainer.params(jax.tree_util.tree_map(lambda a, i=i: a[i], state)) for i in runs]
    evaluator = Evaluator(env, policy, EvalConfig(n_rollouts=args.eval_rollouts, seed=args.eval_seed,
                                                  fixed_rollouts=args.fixed_rollouts))
    result = evaluate_pooled(evaluator, [image_input.deploy(p, artifact_cfg) for p in per_run])
    fixed = result.pop("fixed")
    phases["evaluate"] = time.perf_counter() - t_eval
    t_random = time.perf_counter()
    random_params = trainer.params(jax.tree_util.tree_map(lambda a: a[0], state), epsilon=1.0)
    random_result = evaluator.evaluate(image_input.deploy(random_params, artifact_cfg))
    phases["random_baseline"] = time.perf_counter() - t_random
    log.rates(len(history), result)
    log.rates(len(history), fixed, "eval_fixed")
    log.close()

    policy_path = artifact.save(args.out / artifact.ARTIFACT_DIR, family=args.agent, params=per_run[0], config=artifact_cfg,
                                env=env, seed=int(runs[0] % len(seeds)),
                                extra={"trainer": "train_dqn", "run": runs[0], "alpha": choice["alpha"],
                                       "test": {"stream": stream("test", args.eval_seed), "n_rollouts": args.eval_rollouts,
                                                **result["per_seed"][0]}})
    result.update(
        policy=args.agent.upper(),
        artifact=str(policy_path),
        n_demos=demo_info["count"],
        pickup_fixed=fixed["pickup"],
        fixed=fixed,
        joint_angle_error=float(pick("val_joint_angle_error")[-1]),
        overfit=overfit["overfit"],
        overfit_detail=overfit,
        alpha=choice,
        random_policy={s: random_result[s] for s in ("pickup", "place", "align")},
        demos=demo_info,
        history=history,
        train_seconds=train_seconds,
        wall_seconds=time.perf_counter() - t_start,
        phase_seconds=phases,
        **({"subgoal_history": hrl_curves} if hrl_curves is not None else {}),
        **provenance(args),
    )
    path = write_result_json(args.out / "result.json", result)
    print_training_summary(f"{args.agent.upper()} on {args.scene} (alpha={choice['alpha']:g}, {len(runs)} seed(s) x {args.eval_rollouts} rollouts):", result, "TD loss",
                           {"result": path, "curves": args.out / "curves.png", "artifact": policy_path},
                           f"  (random policy: pickup {format_rate(random_result['pickup'])})")
    return result
