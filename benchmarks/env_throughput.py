"""MJX env throughput against C MuJoCo on the same model (not part of CI).

    python benchmarks/env_throughput.py [--scenes desk ground] [--batches 1 16 64 256] [--steps 20]
        [--devices 1 2] [--out results/env_throughput.json]

Reports physics steps/s (control steps x substeps) of the jitted, vmapped env.step under
lax.scan, sharded over `--devices` local devices (each setting its own program), with compile
time separately, and C MuJoCo's `mujoco.rollout` on the same model with the same servo targets
held fixed. Prints a Markdown table and writes every row to JSON as it goes.
"""

import dataclasses
import os
import pathlib
import time

import tyro

import mjxbench  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from mujoco import rollout

from mjxbench import programs
from mjxbench.envs import make
from mjxbench.provenance import provenance, write_result_json
from mjxbench.sharding import check_cpu_batch


@dataclasses.dataclass(frozen=True)
class Args:
    scenes: tuple[str, ...] = ("desk",)
    batches: tuple[int, ...] = (1, 16, 64, 256)
    steps: int = 20  # control steps per timed call
    devices: tuple[int, ...] = (0,)  # 0: every local device
    c_threads: int = os.cpu_count() or 1
    c_mujoco: bool = True
    out: pathlib.Path = pathlib.Path("results/env_throughput.json")


def mjx_rate(env, batch: int, steps: int, n_dev: int):
    def run(keys):
        state = jax.vmap(env.reset)(keys)

        def body(s, _):
            return jax.vmap(env.step)(s, jnp.zeros((batch, 7)).at[:, 2].set(-0.2)), None

        return jax.lax.scan(body, state, None, length=steps)[0].data.qpos

    sharding = NamedSharding(Mesh(np.array(jax.local_devices()[:n_dev]), ("batch",)), PartitionSpec("batch"))
    fn = programs.jit(run, name="env_throughput", identity=(env.identity, batch, steps),
                      in_shardings=sharding, out_shardings=sharding)
    keys = jax.device_put(jax.random.split(jax.random.PRNGKey(0), batch), sharding)
    t0 = time.perf_counter()
    fn(keys).block_until_ready()
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fn(keys).block_until_ready()
    run_s = time.perf_counter() - t0
    # What the first call pays beyond a steady one: tracing (or loading the stored program) and compiling.
    return batch * steps * env.task.n_substeps / run_s, first_s - run_s


def c_rate(env, batch: int, steps: int, threads: int):
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    n_sim = steps * env.task.n_substeps
    full = np.zeros(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(m, d, full, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state0 = np.tile(full, (batch, 1))
    ctrl = np.tile(d.ctrl, (batch, n_sim, 1))
    datas = [mujoco.MjData(m) for _ in range(threads)]
    with rollout.Rollout(nthread=threads) as r:
        r.rollout([m] * batch, datas, state0, ctrl)
        t0 = time.perf_counter()
        r.rollout([m] * batch, datas, state0, ctrl)
        return batch * n_sim / (time.perf_counter() - t0)


def main(args: Args) -> None:
    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.device_kind} x{jax.local_device_count()}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS')}, load {os.getloadavg()[0]:.1f}")
    print("| scene | batch | devices | MJX physics steps/s | compile (s) | C MuJoCo rollout steps/s |")
    print("|---|---|---|---|---|---|")
    rows = []
    for scene in args.scenes:
        env = make(scene, perturbation="paper")
        for batch in args.batches:
            c = c_rate(env, batch, args.steps, args.c_threads) if args.c_mujoco else None
            for n_dev in args.devices:
                n_dev = n_dev or jax.local_device_count()
                if batch % n_dev:
                    continue
                try:
                    check_cpu_batch(batch, n_dev, "batch")
                except ValueError as refused:
                    print(f"| {scene} | {batch} | {n_dev} | refused: {refused} | | |", flush=True)
                    continue
                rate, compile_s = mjx_rate(env, batch, args.steps, n_dev)
                rows.append(dict(scene=scene, batch=batch, devices=n_dev, mjx_steps_per_s=rate, compile_s=compile_s,
                                 c_mujoco_steps_per_s=c, c_threads=args.c_threads, load_average=os.getloadavg()))
                c_text = f"{c:,.0f}" if c else "-"
                print(f"| {scene} | {batch} | {n_dev} | {rate:,.0f} | {compile_s:.1f} | {c_text} |", flush=True)
                write_result_json(args.out, {"rows": rows, "device": dev.device_kind, **provenance(args)})


if __name__ == "__main__":
    main(tyro.cli(Args))
