"""Throughput of the DQN trainer: gradient updates/s offline, env steps/s and updates/s online.

    python benchmarks/train_throughput.py                                   # CPU: small batches
    python benchmarks/train_throughput.py --num-envs 1024 4096 --seeds 4    # GPU

Times the jitted, seed-vmapped chunks the CLI runs (compile excluded and reported apart), on
the real env; the demonstration rows are synthetic (`DemoSteps.synthetic`), since throughput
depends on their shapes, not their content. Env steps/s counts every vectorised env of every
run; an online iteration is one step of each env plus --updates-per-iteration updates.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import time

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax

from mjxbench.agents.dqn import DQNConfig, make_trainer, run_keys
from mjxbench.learn.demos import DemoSteps
from mjxbench.envs import make
from mjxbench.provenance import provenance, write_result_json


@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    num_envs: tuple[int, ...] = (16,)  # each setting compiles its own program (minutes on CPU)
    seeds: int = 1
    chunk: int = 20  # iterations per timed program run
    repeats: int = 3  # timed runs per setting (after one compile-and-warm-up run)
    updates_per_iteration: int = 1
    batch_size: int = 128
    demo_rows: int = 4096
    out: pathlib.Path = pathlib.Path("results/train_throughput.json")


def timed(fn, state, repeats):
    t0 = time.perf_counter()
    state, metrics = fn(state)
    jax.block_until_ready(metrics)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        state, metrics = fn(state)
    jax.block_until_ready(metrics)
    return state, first, (time.perf_counter() - t0) / repeats


def main(args: Args) -> list[dict]:
    env = make(args.scene, action_space="joint_delta", perturbation="paper")
    fake = DemoSteps.synthetic(env.n_joints, args.demo_rows)
    train, val = fake.select(fake.episode == 0), fake.select(fake.episode == 1)
    rows = []
    for n_env in args.num_envs:
        config = DQNConfig(alphas=(1.0,), steps_per_chunk=args.chunk, offline_updates=args.chunk, online_iterations=args.chunk,
                           num_envs=n_env, updates_per_iteration=args.updates_per_iteration, batch_size=args.batch_size,
                           buffer_size=max(10_000, 4 * n_env * args.chunk))
        trainer = make_trainer(env, config, train, val)
        t0 = time.perf_counter()
        state = jax.jit(jax.vmap(trainer.init))(*run_keys(config, range(args.seeds)))
        jax.block_until_ready(state)
        init_s = time.perf_counter() - t0
        offline = jax.jit(jax.vmap(trainer.offline, in_axes=(0, None, None)))
        online = jax.jit(jax.vmap(trainer.online, in_axes=(0, None, None)))
        # The trainer's transitions, not the demonstration steps `val` the next setting's trainer is built from.
        demo_t, val_t = trainer.demo, trainer.val
        state, off_first, off_s = timed(lambda s, f=offline, d=demo_t, v=val_t: f(s, d, v), state, args.repeats)
        state, on_first, on_s = timed(lambda s, f=online, d=demo_t, v=val_t: f(s, d, v), state, args.repeats)
        row = {
            "num_envs": n_env,
            "seeds": args.seeds,
            "offline_updates_per_s": args.seeds * args.chunk / off_s,
            "online_env_steps_per_s": args.seeds * n_env * args.chunk / on_s,
            "online_updates_per_s": args.seeds * args.chunk * args.updates_per_iteration / on_s,
            "compile_s": {"init": init_s, "offline": off_first - off_s, "online": on_first - on_s},
        }
        rows.append(row)
        print(f"num_envs={n_env:5d} seeds={args.seeds}: offline {row['offline_updates_per_s']:8.0f} updates/s | online "
              f"{row['online_env_steps_per_s']:8.0f} env steps/s, {row['online_updates_per_s']:6.0f} updates/s | compile "
              f"init {init_s:.0f}s, offline {row['compile_s']['offline']:.0f}s, online {row['compile_s']['online']:.0f}s", flush=True)
        # Written after every setting, so a run stopped at a time limit keeps what it measured.
        write_result_json(args.out, {"benchmark": "train_throughput", "scene": args.scene, "rows": rows,
                                     "device": jax.devices()[0].device_kind, "load_average": os.getloadavg(),
                                     **provenance(args)})
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
