"""Build both scenes, evaluate the scripted expert and the random/no-op baselines, print a summary.

    python experiments/quickstart.py [--eval-rollouts 8] [--out runs/quickstart.json]
"""

import dataclasses
import time
from pathlib import Path

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.demos.expert import make_expert
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.policies import noop_policy, random_policy
from mjxbench.provenance import provenance, write_result_json


@dataclasses.dataclass(frozen=True)
class Args:
    eval_rollouts: int = 8
    eval_seed: int = 0  # of the test placement stream
    scenes: tuple[str, ...] = ("desk", "ground")
    out: Path = Path("runs/quickstart.json")


def main(args: Args) -> None:
    rows = []
    for scene in args.scenes:
        env = make(scene, perturbation="paper")
        m = env.mj_model
        print(f"[{scene}] {env.task.arm.name}: {m.nq} qpos, {m.ngeom} geoms, {m.npair} contact pairs, "
              f"{env.task.n_substeps} x {env.task.sim_dt}s substeps per {env.task.ctrl_dt}s step")
        for name, policy in (("expert", make_expert(env)), ("random", random_policy(env)), ("noop", noop_policy(env))):
            t0 = time.perf_counter()
            result = Evaluator(env, policy, EvalConfig(n_rollouts=args.eval_rollouts, seed=args.eval_seed)).evaluate(None)
            result.update(policy=name, wall_seconds=time.perf_counter() - t0)
            result.pop("per_rollout")
            rows.append(result)
            print(f"  {name:7s} pickup {result['pickup']['rate']:.0%}  place {result['place']['rate']:.0%}  "
                  f"align {result['align']['rate']:.0%}  ({result['wall_seconds']:.0f}s incl. compile)")
    tol = rows[0]["tolerances"]
    print(f"tolerances: lift {tol['lift_height']} m, place {tol['place_pos']} m, align {tol['align_angle']} rad")
    write_result_json(args.out, {"results": rows, **provenance(args)})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main(tyro.cli(Args))
