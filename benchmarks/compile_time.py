"""What the env programs cost XLA to compile, cold and warm from the persistent cache (not in CI).

    python benchmarks/compile_time.py [--scenes desk ground] [--batch 16] [--out results/compile_time.json]

For the jitted, vmapped `reset` and one control `step` (10 physics substeps) of each scene:
trace+lower seconds, XLA compile seconds with the persistent cache off (cold) and then loaded
from a fresh cache directory (warm), and the optimised HLO's instruction count.
"""

import dataclasses
import os
import pathlib
import tempfile
import time

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax
import jax.numpy as jnp
from jax.experimental.compilation_cache import compilation_cache as cc

from mjxbench.envs import make
from mjxbench.provenance import provenance, write_result_json


@dataclasses.dataclass(frozen=True)
class Args:
    scenes: tuple[str, ...] = ("desk", "ground")
    batch: int = 16
    out: pathlib.Path = pathlib.Path("results/compile_time.json")


def _programs(env, batch):
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    state = jax.eval_shape(jax.vmap(env.reset), keys)
    action = jnp.zeros((batch, env.action_size)) if env.action_space == "ee_delta" else jnp.zeros(batch, jnp.int32)
    return {"reset": (jax.vmap(env.reset), (keys,)), "step": (jax.vmap(env.step), (state, action))}


def _compile(fn, args):
    """-> (trace+lower s, compile wall s, compile CPU s, optimised HLO instructions).

    CPU seconds of this process are reported beside wall seconds: on a shared machine they are
    the steadier measure of what XLA:CPU's (single-threaded) compile costs."""
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    lower_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    compiled = lowered.compile()
    compile_s, compile_cpu = time.perf_counter() - t0, time.process_time() - c0
    hlo = compiled.as_text() or ""
    return lower_s, compile_s, compile_cpu, sum(1 for line in hlo.splitlines() if " = " in line)


def measure(scene: str, batch: int) -> list[dict]:
    env = make(scene, perturbation="paper")
    rows = []
    for name, (fn, args) in _programs(env, batch).items():
        with tempfile.TemporaryDirectory() as cache:
            jax.config.update("jax_compilation_cache_dir", cache)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
            cc.reset_cache()
            lower_s, cold_s, cold_cpu, n_hlo = _compile(fn, args)
            jax.clear_caches()
            _, warm_s, _, _ = _compile(fn, args)
            cc.reset_cache()
        rows.append(dict(scene=scene, program=name, batch=batch, lower_s=lower_s, compile_cold_s=cold_s, compile_cold_cpu_s=cold_cpu,
                         compile_warm_s=warm_s, hlo_instructions=n_hlo))
        print(f"| {scene} | {name} | {batch} | {lower_s:.1f} | {cold_s:.1f} ({cold_cpu:.1f}) | {warm_s:.2f} | {n_hlo:,} |",
              flush=True)
    return rows


def main(args: Args) -> None:
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} x{jax.local_device_count()}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS')}, load {os.getloadavg()[0]:.1f}")
    print("| scene | program | batch | trace+lower (s) | compile cold wall (CPU) s | compile warm (s) | HLO instructions |")
    print("|---|---|---|---|---|---|---|")
    rows = [r for scene in args.scenes for r in measure(scene, args.batch)]
    write_result_json(args.out, {"rows": rows, "load_average": os.getloadavg(), **provenance(args)})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main(tyro.cli(Args))
