"""Every Stage I learner on both demonstration sources: the scripted expert vs the simulated operator.

    python experiments/demo_sources.py                                  # desk, 100 demos each, 50 test placements
    python experiments/demo_sources.py --n-demos 20 --rollouts 10 --agents mlp   # smaller

Both sources run on the same demonstration placements 0..--pool - 1 (collect_demos.py, every
episode kept); the first --n-demos placements where BOTH reached align form each source's
training set, so the two sets differ only in who demonstrated. Each learner then trains on each
set with Table 1's settings (benchmark.stage1_runs: joint_delta demonstrations and actions) and
is evaluated on the same --rollouts test placements and the fixed placement. Writes
<out>/desk_<agent>_<source>.json (the trainer's result, provenance included, plus the source's
settings and the matched placements) and <out>/learners.md (the comparison table).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Literal

import tyro

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
from mjxbench.commands import benchmark, collect_demos
from mjxbench.learn.loop import run_cli
from mjxbench.demos.collect import CollectConfig
from mjxbench.demos.dataset import Dataset, EpisodeWriter
from mjxbench.demos.operator import PRESETS, OperatorConfig
from mjxbench.eval.report import format_rate
from mjxbench.provenance import provenance, write_result_json

SOURCES = ("expert", "operator")
STAGES = ("pickup", "place", "align")


@dataclasses.dataclass(frozen=True)
class Args:
    scene: str = "desk"
    n_demos: int = 100  # per source (Table 1's count)
    pool: int = 140  # demonstration placements tried by both sources
    match: Literal["pickup", "align"] = "align"  # the stage both sources' demonstrations must reach
    rollouts: int = 50  # test placements per learner
    agents: tuple[str, ...] = ("mlp", "dqn")
    operator: OperatorConfig = PRESETS["typical"]
    out: pathlib.Path = pathlib.Path("results/demo_sources")
    runs: pathlib.Path = pathlib.Path("runs/demo_sources")
    data: pathlib.Path = pathlib.Path("data/demo_sources")
    resume: bool = False
    reuse: bool = True  # keep a finished run whose result.json has the same config


def matched_stores(args: Args) -> tuple[dict[str, pathlib.Path], list[int]]:
    """Each source's first --n-demos episodes on the placements where both sources reached --match."""
    pools = {}
    for source in SOURCES:
        pools[source] = Dataset(collect_demos.collect_to_store(collect_demos.Args(
            scene=args.scene, n_demos=args.pool, out=args.data / f"{source}_pool", action_space="joint_delta",
            collect=CollectConfig(require=None), source=source, operator=args.operator)))
    # A store may hold more than --pool episodes from an earlier, larger run: placements < pool only.
    reached = {s: {ep.seed: i for i, ep in enumerate(pools[s]) if ep.seed < args.pool and ep.success[args.match]}
               for s in SOURCES}
    both = sorted(set(reached["expert"]) & set(reached["operator"]))
    print({s: f"{len(reached[s])}/{args.pool} reached {args.match}" for s in SOURCES} | {"both": len(both)})
    if len(both) < args.n_demos:
        raise RuntimeError(f"only {len(both)} of {args.pool} placements reached {args.match} with both sources; "
                           f"raise --pool above {args.pool} or lower --n-demos {args.n_demos}")
    chosen = both[: args.n_demos]
    stores = {}
    for source in SOURCES:
        path = args.data / f"{source}{args.n_demos}_{args.match}_matched"
        with EpisodeWriter(path, args.scene, {**pools[source].config, "placements": chosen, "match": args.match}) as writer:
            for seed in chosen[len(writer.completed):]:
                writer.write(pools[source][reached[source][seed]])
        stores[source] = path
    return stores, chosen


def main(args: Args) -> list[dict]:
    stores, chosen = matched_stores(args)
    rows = []
    for source, store in stores.items():
        # Table 1's lattice MLP on every scene (ground's own Stage I MLP learns from ee_delta demonstrations).
        bench = benchmark.Args(eval_rollouts=args.rollouts, agents=args.agents, runs=args.runs / source,
                               resume=args.resume, mlp_ground=benchmark.TABLE1_MLP)
        for agent, (train, run_args) in benchmark.stage1_runs(bench, args.scene, {"joint_delta": store}).items():
            result = benchmark.finished(run_args) if args.reuse else None
            result = result if result is not None else train(run_args)
            kept = {k: v for k, v in result.items() if k not in ("history", "subgoal_history")}
            kept.update(demo_source=source, demo_store=str(store), demo_placements=chosen,
                        source_config=Dataset(store).config, comparison=provenance(args))
            write_result_json(args.out / f"{args.scene}_{agent}_{source}.json", kept)
            rows.append(kept)
            print(f"{agent} on {source} demos: pickup {format_rate(kept['pickup'])}  place {format_rate(kept['place'])}  "
                  f"align {format_rate(kept['align'])}", flush=True)
    # Every learner's JSON in <out>, so runs of single --agents in parallel make one table.
    everything = [json.loads(p.read_text()) for p in sorted(args.out.glob(f"{args.scene}_*_*.json"))]
    (args.out / "learners.md").write_text(markdown([r for r in everything if "demo_source" in r], args))
    return rows


def markdown(rows, args: Args) -> str:
    def rate(block):
        lo, hi = block["ci"]
        return f"{100 * block['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"

    lines = ["| Learner | Demos from | Pickup | Place | Align | Pickup (fixed) | Joint-angle error (rad) | Train (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['demo_source']} | {rate(r['pickup'])} | {rate(r['place'])} | {rate(r['align'])} | "
                     f"{rate(r['pickup_fixed'])} | {r['joint_angle_error']:.4f} | {r['train_seconds']:.0f} |")
    op = json.dumps(dataclasses.asdict(args.operator))
    return (f"Stage I learners on {args.n_demos} {args.scene} joint_delta demonstrations from each source (the same "
            f"placements, each reaching {args.match}), {args.rollouts} test placements each (95% Wilson intervals). "
            f"Operator: sliders, {op}.\n\n"
            + "\n".join(lines) + "\n")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
