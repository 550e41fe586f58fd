"""MJX env throughput against C MuJoCo on the same model (not part of CI).

    python benchmarks/env_throughput.py [--scene desk] [--batches 1 16 64 256 1024] [--steps 20]

Reports physics steps/s (control steps x substeps) of the jitted, vmapped env.step under
lax.scan, with compile time separately, and C MuJoCo's `mujoco.rollout` on the same model with
the same servo targets held fixed.
"""

import dataclasses
import os
import time

import tyro

import mjxbench  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from mjxbench.envs import make


@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    batches: tuple[int, ...] = (1, 16, 64, 256, 1024)
    steps: int = 20  # control steps per timed call
    c_threads: int = os.cpu_count() or 1


def mjx_rate(env, batch: int, steps: int):
    def run(keys):
        state = jax.vmap(env.reset)(keys)

        def body(s, _):
            return jax.vmap(env.step)(s, jnp.zeros((batch, 7)).at[:, 2].set(-0.2)), None

        return jax.lax.scan(body, state, None, length=steps)[0].data.qpos

    fn = jax.jit(run)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    t0 = time.perf_counter()
    fn(keys).block_until_ready()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fn(keys).block_until_ready()
    run_s = time.perf_counter() - t0
    return batch * steps * env.task.n_substeps / run_s, compile_s


def c_rate(env, batch: int, steps: int, threads: int):
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    n_sim = steps * env.task.n_substeps
    state0 = np.zeros((batch, mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    full = np.zeros(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(m, d, full, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state0[:] = full
    ctrl = np.tile(d.ctrl, (batch, n_sim, 1))
    datas = [mujoco.MjData(m) for _ in range(threads)]
    with rollout.Rollout(nthread=threads) as r:
        r.rollout([m] * batch, datas, state0, ctrl)
        t0 = time.perf_counter()
        r.rollout([m] * batch, datas, state0, ctrl)
        return batch * n_sim / (time.perf_counter() - t0)


def main(args: Args) -> None:
    env = make(args.scene, perturbation="paper")
    print(f"{args.scene}: jax {jax.__version__} on {jax.devices()[0].device_kind}, XLA_FLAGS={os.environ.get('XLA_FLAGS')}")
    print("| batch | MJX physics steps/s | compile (s) | C MuJoCo rollout steps/s |")
    print("|---|---|---|---|")
    for batch in args.batches:
        rate, compile_s = mjx_rate(env, batch, args.steps)
        c = c_rate(env, batch, args.steps, args.c_threads)
        print(f"| {batch} | {rate:,.0f} | {compile_s:.1f} | {c:,.0f} |", flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
