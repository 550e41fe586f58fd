"""Wall time of the paper's evaluation protocol (50 perturbed rollouts) per scene (not in CI).

    python benchmarks/eval_throughput.py [--rollouts 50] [--scenes desk ground] [--out results/eval_throughput.json]

Per scene, with the scripted expert: `cold` is a fresh Evaluator compiling into an empty cache
directory plus its first run; `warm` is a new Evaluator after jax.clear_caches(), loading the
program from that persistent cache, plus its run (what a second run of a command pays); `run`
is the steady-state run alone. The evaluator stops once every rollout has finished, so the
mean episode length (not max_steps) sets the run time. Writes JSON after each scene.
"""

import dataclasses
import os
import pathlib
import tempfile
import time

import tyro

import mjxbench  # noqa: F401
import jax
from jax.experimental.compilation_cache import compilation_cache as cc

from mjxbench.demos.expert import make_expert
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.provenance import provenance, write_result_json


@dataclasses.dataclass(frozen=True)
class Args:
    rollouts: int = 50
    scenes: tuple[str, ...] = ("desk", "ground")
    chunk_size: int | None = None
    check_every: int | None = 25
    out: pathlib.Path = pathlib.Path("results/eval_throughput.json")


def _timed_evaluate(env, config):
    t0 = time.perf_counter()
    ev = Evaluator(env, make_expert(env), config)
    return ev, ev.evaluate(None), time.perf_counter() - t0


def main(args: Args) -> None:
    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.device_kind} x{jax.local_device_count()}, load {os.getloadavg()[0]:.1f}")
    print("| scene | rollouts | mean steps (max) | cold (s) | warm (s) | run (s) | control steps/s | expert pickup / place / align |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for scene in args.scenes:
        env = make(scene, perturbation="paper")
        config = EvalConfig(n_rollouts=args.rollouts, chunk_size=args.chunk_size, check_every=args.check_every)
        with tempfile.TemporaryDirectory() as cache:
            jax.config.update("jax_compilation_cache_dir", cache)
            cc.reset_cache()
            jax.clear_caches()
            _, _, cold = _timed_evaluate(env, config)
            jax.clear_caches()
            ev, _, warm = _timed_evaluate(env, config)
            t0 = time.perf_counter()
            result = ev.evaluate(None)
            run = time.perf_counter() - t0
            cc.reset_cache()
        steps = float(result["episode_length"]) * args.rollouts
        rows.append(dict(scene=scene, rollouts=args.rollouts, max_steps=ev.max_steps, mean_steps=result["episode_length"],
                         cold_s=cold, warm_s=warm, run_s=run, control_steps_per_s=steps / run,
                         **{stage: result[stage]["rate"] for stage in ("pickup", "place", "align")},
                         load_average=os.getloadavg()))
        print(f"| {scene} | {args.rollouts} | {result['episode_length']:.0f} ({ev.max_steps}) | {cold:.1f} | {warm:.1f} | "
              f"{run:.2f} | {steps / run:,.0f} | {result['pickup']['rate']:.0%} / {result['place']['rate']:.0%} / "
              f"{result['align']['rate']:.0%} |", flush=True)
        write_result_json(args.out, {"rows": rows, "device": dev.device_kind, "devices": jax.local_device_count(),
                                     **provenance(args)})


if __name__ == "__main__":
    main(tyro.cli(Args))
