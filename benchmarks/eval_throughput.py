"""Wall time of the paper's evaluation protocol (50 perturbed rollouts) per scene (not in CI).

    python benchmarks/eval_throughput.py [--rollouts 50] [--scenes desk ground]

Compile time is reported separately from the steady-state run of the same program.
"""

import dataclasses
import time

import tyro

import mjxbench  # noqa: F401
import jax

from mjxbench.demos.expert import make_expert
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator


@dataclasses.dataclass(frozen=True)
class Args:
    rollouts: int = 50
    scenes: tuple[str, ...] = ("desk", "ground")
    chunk_size: int | None = None


def main(args: Args) -> None:
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} x{jax.local_device_count()}")
    print("| scene | rollouts | steps each | compile + first run (s) | run (s) | control steps/s | expert pickup / place / align |")
    print("|---|---|---|---|---|---|---|")
    for scene in args.scenes:
        env = make(scene, perturbation="paper")
        ev = Evaluator(env, make_expert(env), EvalConfig(n_rollouts=args.rollouts, chunk_size=args.chunk_size))
        t0 = time.perf_counter()
        ev.evaluate(None)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = ev.evaluate(None)
        run = time.perf_counter() - t0
        steps = args.rollouts * ev.max_steps
        print(f"| {scene} | {args.rollouts} | {ev.max_steps} | {first:.1f} | {run:.2f} | {steps / run:,.0f} | "
              f"{result['pickup']['rate']:.0%} / {result['place']['rate']:.0%} / {result['align']['rate']:.0%} |", flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
