"""Train Brax's PPO or SAC on a scene (brax.training.agents.{ppo,sac}.train), with TensorBoard logs.

    python experiments/train_brax.py --algo ppo --scene desk                 # CPU smoke run, minutes
    python experiments/train_brax.py --algo sac --scene ground --num-timesteps 2000000 --num-envs 1024 \
        --out runs/sac_ground                                                  # GPU scale

The env acts in ee_delta (7-D end-effector deltas + suction in [-1, 1]: Brax's tanh-squashed
Gaussian policies fit it as is; joint_delta's discrete moves are refused). PPO reads the flat
`obs["state"]` of the dict observation (its networks' default `obs_key`); SAC, which refuses dict
observations, runs on `FlatObservation(env)`, the same vector. The reward is the env's shaped
-distance. Writes <out>/params (brax.io.model.save_params: normaliser + policy [+ value] params),
<out>/result.json (config, final metrics, provenance) and TensorBoard event files of every
progress report in <out>/tensorboard (--no-tensorboard: none).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Literal

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.compat.brax import FlatObservation, check_env  # also lets Brax run on this JAX
from mjxbench.envs import make
from mjxbench.logs import cli_log
from mjxbench.provenance import provenance, write_result_json


@dataclasses.dataclass(frozen=True)
class Args:
    algo: Literal["ppo", "sac"] = "ppo"
    scene: str = "desk"
    perturbation: str = "paper"
    episode_steps: int = 20  # per training episode (Brax's episode_length)
    num_timesteps: int = 160  # env steps in all
    num_envs: int = 4
    num_evals: int = 2  # progress reports (evaluations) including the initial one
    num_eval_envs: int = 4
    learning_rate: float = 3e-4
    discounting: float = 0.97
    seed: int = 0
    # PPO: one update reads batch_size * num_minibatches unrolls of unroll_length steps
    unroll_length: int = 5
    batch_size: int = 4
    num_minibatches: int = 2
    num_updates_per_batch: int = 2
    # SAC
    sac_batch_size: int = 32
    min_replay_size: int = 32
    max_replay_size: int = 100_000
    grad_updates_per_step: int = 1
    out: pathlib.Path = pathlib.Path("runs/brax")
    tensorboard: bool = True


def train(args: Args, progress=None):
    """-> (make_inference_fn, params, final metrics, env) of Brax's trainer on the scene."""
    env = make(args.scene, action_space="ee_delta", perturbation=args.perturbation, episode_steps=args.episode_steps)
    check_env(env)
    common = dict(num_timesteps=args.num_timesteps, episode_length=args.episode_steps, num_envs=args.num_envs,
                  num_evals=args.num_evals, num_eval_envs=args.num_eval_envs, learning_rate=args.learning_rate,
                  discounting=args.discounting, seed=args.seed, normalize_observations=True,
                  progress_fn=progress or (lambda step, metrics: None))
    if args.algo == "ppo":
        from brax.training.agents.ppo import train as ppo

        make_inference, params, metrics = ppo.train(
            environment=env, unroll_length=args.unroll_length, batch_size=args.batch_size,
            num_minibatches=args.num_minibatches, num_updates_per_batch=args.num_updates_per_batch, **common)
    else:
        from brax.training.agents.sac import train as sac

        env = FlatObservation(env)
        make_inference, params, metrics = sac.train(
            environment=env, batch_size=args.sac_batch_size, min_replay_size=args.min_replay_size,
            max_replay_size=args.max_replay_size, grad_updates_per_step=args.grad_updates_per_step, **common)
    return make_inference, params, metrics, env


def main(args: Args) -> dict:
    from brax.io import model

    t0 = time.perf_counter()
    log = cli_log(args)

    def progress(step, metrics):
        shown = {k: float(v) for k, v in metrics.items() if k in ("eval/episode_reward", "eval/episode_pickup",
                                                                  "training/sps", "training/total_loss",
                                                                  "training/policy_loss", "training/critic_loss")}
        print(f"  step {step:>8}: " + "  ".join(f"{k} {v:.4g}" for k, v in shown.items()) +
              f"  ({time.perf_counter() - t0:.0f}s)", flush=True)
        log.scalars(step, metrics)

    print(f"Brax {args.algo.upper()} on {args.scene}: {args.num_timesteps} env steps, {args.num_envs} envs, "
          f"episodes of {args.episode_steps}")
    _, params, metrics, _ = train(args, progress)
    log.close()
    args.out.mkdir(parents=True, exist_ok=True)
    model.save_params(str(args.out / "params"), params)
    result = {"algo": args.algo, "scene": args.scene, "metrics": {k: float(v) for k, v in metrics.items()},
              "wall_seconds": time.perf_counter() - t0, **provenance(args)}
    path = write_result_json(args.out / "result.json", result)
    print(f"  done in {result['wall_seconds']:.0f}s; wrote {args.out / 'params'}, {path}"
          + (f" and {log.logdir}" if args.tensorboard else ""))
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
