"""Where one batched MJX step's compile and run time go, part by part (not part of CI).

    python benchmarks/step_profile.py [--scene desk] [--batch 256] [--out benchmarks/step_profile.json]

Each part of `mjx.step`'s pipeline (forward.py: kinematics ... solver, then the Euler integrator),
the whole `mjx.step`, and the env's control step (the controller and `n_substeps` mjx.step) is
jitted alone, vmapped over `--batch` states (one device, no persistent cache or stored programs:
cold compiles), and timed: compile seconds, then the median of `--repeats` calls. The input is
the forward-dynamics state after reset, so collision and the solver see the resting contacts.

XLA's own split of a compile (HLO passes vs LLVM backend) comes from its logging: run with
TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=cpu_compiler=1 and read the `Running HLO passes on [...]`
and `Compiling [...] for CPU using JIT` lines on stderr.
"""

import dataclasses
import os
import pathlib
import statistics
import time

os.environ.setdefault("MJXBENCH_CACHE_DIR", "0")  # cold compiles are what is measured

import tyro  # noqa: E402

import mjxbench  # noqa: F401,E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from mujoco import mjx  # noqa: E402
from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver  # noqa: E402

from mjxbench.envs import make  # noqa: E402
from mjxbench.provenance import provenance, write_result_json  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    batch: int = 256
    repeats: int = 5
    out: pathlib.Path = pathlib.Path("benchmarks/step_profile.json")


# mjx.step = forward (fwd_position's parts, fwd_velocity, fwd_actuation, fwd_acceleration, solve) + euler.
PARTS = {
    "kinematics": smooth.kinematics,
    "com_pos": smooth.com_pos,
    "crb": smooth.crb,
    "factor_m": smooth.factor_m,
    "collision": collision_driver.collision,
    "make_constraint": constraint.make_constraint,
    "transmission": smooth.transmission,
    "fwd_velocity (incl. rne)": forward.fwd_velocity,
    "fwd_actuation": forward.fwd_actuation,
    "fwd_acceleration": forward.fwd_acceleration,
    "solver.solve": solver.solve,
    "euler": forward.euler,
    "mjx.step (all of the above)": mjx.step,
}


def timed(fn, *args, repeats: int):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return compile_s, statistics.median(runs)


def main(args: Args) -> None:
    env = make(args.scene, perturbation="paper")
    m = env.mjx_model
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    state = jax.jit(jax.vmap(env.reset))(keys)
    d = jax.jit(jax.vmap(lambda d: mjx.forward(m, d)))(state.data)
    print(f"{args.scene}, batch {args.batch}, one device, {env.task.n_substeps} substeps per control step; "
          f"load {os.getloadavg()[0]:.1f}")
    print("| part | compile (s) | run (ms per call) | share of mjx.step's run |")
    print("|---|---|---|---|")
    rows = {}
    for name, fn in PARTS.items():
        rows[name] = timed(jax.vmap(lambda d, fn=fn: fn(m, d)), d, repeats=args.repeats)
    action = jnp.zeros((args.batch, 7)).at[:, 2].set(-0.2)
    rows[f"env.step (controller + {env.task.n_substeps} mjx.step)"] = timed(jax.vmap(env.step), state, action,
                                                                           repeats=args.repeats)
    whole = rows["mjx.step (all of the above)"][1]
    for name, (compile_s, run_s) in rows.items():
        print(f"| {name} | {compile_s:.1f} | {run_s * 1e3:.1f} | {run_s / whole:.0%} |", flush=True)
    step_s = rows[f"env.step (controller + {env.task.n_substeps} mjx.step)"][1]
    print(f"physics steps/s: {args.batch / whole:,.0f} (mjx.step alone), "
          f"{args.batch * env.task.n_substeps / step_s:,.0f} (env.step); load {os.getloadavg()[0]:.1f}")
    write_result_json(args.out, {"parts": {k: {"compile_s": c, "run_ms": r * 1e3} for k, (c, r) in rows.items()},
                                 "load_average": os.getloadavg(), **provenance(args)})


if __name__ == "__main__":
    main(tyro.cli(Args))
