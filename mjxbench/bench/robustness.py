"""Robustness: success vs perturbation magnitude, from the fixed placement to twice the training range.

The magnitude m scales every half-range of the scene's perturbation (PanelEnv.reset's
`magnitude`: m = 1 is what the policies were trained and tested on, the paper's slight panel
perturbation), and it is data: one compiled program evaluates a policy at every magnitude on the
same test placements (the same unit draws scaled by m), so the curve's steps are the magnitude's
effect, not placement luck.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import numpy as np
from matplotlib.figure import Figure

from mjxbench.bench.grid import grid_outcomes
from mjxbench.envs import make
from mjxbench.eval.evaluator import STAGES
from mjxbench.eval.stats import rate_with_ci
from mjxbench.policies import artifact


@dataclasses.dataclass(frozen=True)
class RobustnessConfig:
    # x the training range: five steps from none to twice it, as the committed curves (nine cost the
    # default protocol about 10 min more on 2 cores).
    magnitudes: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)
    eval_rollouts: int = 50  # test placements per magnitude (the paper's protocol: 50 per cell)
    seed: int = 0  # of the test placement stream
    perturbation: str = "paper"  # the range m = 1 means

    def __post_init__(self):
        if not self.magnitudes or any(not 0 <= m <= 10 for m in self.magnitudes):
            raise ValueError(f"magnitudes={self.magnitudes} must be a non-empty tuple of scales in [0, 10] (1: the training range)")
        if self.eval_rollouts < 1:
            raise ValueError(f"eval_rollouts={self.eval_rollouts} must be >= 1")


def episode_steps(path: pathlib.Path) -> int | None:
    """The episode length the policy was checked with (its expected.json), if recorded."""
    expected = pathlib.Path(path) / "expected.json"
    return int(json.loads(expected.read_text())["max_steps"]) if expected.is_file() else None


def policy_env(path, config: RobustnessConfig, max_steps: int | None = None):
    """(spec, env) of the artifact at `path`: its scene ending episodes at the policy's episode
    length (as the sweep's env does: the same policy structure then runs the sweep's compiled grid
    program), seen as the policy observes it; env.reset(key, magnitude) scales the perturbation."""
    spec = artifact.read_spec(path)
    base = make(spec.scene, action_space=spec.action_space, perturbation=config.perturbation,
                episode_steps=max_steps or episode_steps(path))
    return spec, artifact.env_for(path, base)


def curve_result(spec, path, steps: int, config: RobustnessConfig, outcomes: dict, timing: dict) -> dict:
    """A curve's result from `outcomes` ({outcome: [magnitudes, rollouts]}): rate blocks per stage and
    the per-placement outcomes behind them (rows on the same placements compare paired, e.g. the
    ablation's arms)."""
    return {
        "policy": spec.family, "scene": spec.scene, "artifact": str(path), "max_steps": steps,
        "magnitudes": list(config.magnitudes), "eval_rollouts": config.eval_rollouts,
        **{stage: [rate_with_ci(np.asarray(row, bool)) for row in outcomes[stage]] for stage in STAGES},
        "peak_force": [float(np.mean(row)) for row in outcomes["peak_force"]],
        "per_rollout": {stage: [np.asarray(row, bool).tolist() for row in outcomes[stage]] for stage in STAGES},
        "timing": timing,
    }


def curve(path, config: RobustnessConfig = RobustnessConfig(), max_steps: int | None = None) -> dict:
    """Success of the artifact at `path` at every magnitude: {"magnitudes", stage: [rate blocks]}."""
    path = pathlib.Path(path)
    spec, env = policy_env(path, config, max_steps)
    policy, params = artifact.load(path, env)
    steps = int(env.episode_steps)
    mags = np.asarray(config.magnitudes, np.float32)
    # The params are data, one copy per magnitude (not constants of the program).
    settings = (jax.tree_util.tree_map(lambda a: np.broadcast_to(np.asarray(a), (len(mags), *np.shape(a))), params), mags)
    timing: dict = {}
    t0, c0 = time.perf_counter(), time.process_time()
    out = grid_outcomes(env, policy, steps, settings, config.eval_rollouts, seed=config.seed, timing=timing)
    timing.update(wall_seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0)
    print(f"robustness {path}: {len(config.magnitudes)} magnitudes x {config.eval_rollouts} rollouts in "
          f"{timing['wall_seconds']:.0f}s ({timing['cpu_seconds']:.0f} CPU s)", flush=True)
    return curve_result(spec, path, steps, config, out, timing)


def score(result: dict, at: float = 2.0) -> dict | None:
    """The pickup block of a curve at magnitude `at` (Stage III's robustness column), if measured."""
    mags = [float(m) for m in result["magnitudes"]]
    return result["pickup"][mags.index(at)] if at in mags else None


def figure(curves: dict[str, dict]) -> Figure:
    """Success vs perturbation magnitude per stage, one line per policy, 95% Wilson bands."""
    fig = Figure(figsize=(12, 3.4))
    axes = fig.subplots(1, len(STAGES), sharey=True)
    for ax, stage in zip(axes, STAGES, strict=True):
        for name, result in curves.items():
            mags = result["magnitudes"]
            rate = np.array([b["rate"] for b in result[stage]])
            lo, hi = np.array([b["ci"] for b in result[stage]]).T
            line = ax.plot(mags, 100 * rate, marker="o", ms=3, label=name)[0]
            ax.fill_between(mags, 100 * lo, 100 * hi, color=line.get_color(), alpha=0.15)
        ax.axvline(1.0, color="grey", lw=0.6, ls=":")
        ax.set_title(stage)
        ax.set_xlabel("perturbation magnitude (x training range)")
    axes[0].set_ylabel("success on test placements (%)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def table(curves: dict[str, dict]) -> str:
    """Markdown: pickup / place per policy at each magnitude."""
    mags = next(iter(curves.values()))["magnitudes"] if curves else []
    lines = ["| Policy | " + " | ".join(f"{m:g}x" for m in mags) + " |", "|---|" + "---|" * len(mags)]
    for name, result in curves.items():
        cells = [f"{100 * p['rate']:.0f} / {100 * q['rate']:.0f}" for p, q in zip(result["pickup"], result["place"], strict=True)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n(pickup % / place %; intervals in the JSON)"


def load_rows(out: pathlib.Path, names) -> dict[str, dict]:
    """{name: its row, <out>/<name>.json} for each of `names`, in their order."""
    return {n: json.loads((out / f"{n}.json").read_text()) for n in names}



@dataclasses.dataclass(frozen=True)
class RowsArgs:
    """python -m mjxbench.bench.robustness --rows ground_mlp: (re-)evaluate shipped RL policies' rows of an
    existing <out>/robustness.json (its magnitudes, placements, seed) and redraw robustness.{md,png},
    the other rows kept (a retrained or newly shipped policy without rerunning the whole stage).
    With --source, the rows are taken from another robustness stage's output instead of evaluated:
    the ablation's arms, which only the stage trains (benchmark.py --stage robustness --out elsewhere
    with no shipped policies selected), join the committed table without re-evaluating its other rows."""

    rows: tuple[str, ...]  # directory names of shipped RL policies under --policies (new ones become rows)
    out: pathlib.Path = pathlib.Path("results/robustness")
    policies: pathlib.Path = pathlib.Path("checkpoints")
    source: pathlib.Path | None = None  # a robustness output (robustness.json and rows) of the same magnitudes, placements, seed


def rerun_rows(args: RowsArgs) -> list[pathlib.Path]:
    from mjxbench.provenance import machine_load, provenance, write_result_json

    summary = json.loads((args.out / "robustness.json").read_text())
    if args.source is not None:
        return copy_rows(args, summary)
    config = RobustnessConfig(**{**summary["config"], "magnitudes": tuple(summary["config"]["magnitudes"])})
    vla = summary["vla"]["policies"]
    unknown = [n for n in args.rows if n in vla or n in summary.get("ablation", {})
               or not (args.policies / n / "artifact.json").is_file()]
    if unknown:
        raise ValueError(f"--rows {unknown} are not shipped RL policies in {args.policies} (VLA heads and the "
                         f"ablation's arms have their own programs; rows of {args.out / 'robustness.json'}: "
                         f"{summary['policies']})")
    written = []
    for name in args.rows:
        payload = {**curve(args.policies / name, config), "machine": machine_load(), **provenance(config)}
        written.append(write_result_json(args.out / f"{name}.json", payload))
    return written + redraw(args, summary)


def redraw(args: RowsArgs, summary: dict, arm_training: dict | None = None, rows_from: dict | None = None) -> list[pathlib.Path]:
    from mjxbench.bench import robustness_vla

    # No new VLA curves: add_rows keeps the summary's VLA heads from their JSONs in --out.
    return robustness_vla.add_rows(args.out, {}, summary["vla"], rl_rows=args.rows, arm_training=arm_training,
                                   rows_from=rows_from)


def copy_rows(args: RowsArgs, summary: dict) -> list[pathlib.Path]:
    """--source: --rows' JSONs from another stage output (the same protocol), and its training
    record of those that are ablation arms, into --out; the summary notes where they came from."""
    from mjxbench.provenance import write_result_json

    source = json.loads((args.source / "robustness.json").read_text())
    if source["config"] != summary["config"]:
        raise ValueError(f"{args.source / 'robustness.json'}'s protocol {source['config']} is not "
                         f"{args.out / 'robustness.json'}'s {summary['config']}: its rows would not compare")
    missing = [n for n in args.rows if n not in source["policies"]]
    if missing:
        raise ValueError(f"--rows {missing} are not rows of {args.source / 'robustness.json'} ({source['policies']})")
    written = [write_result_json(args.out / f"{n}.json", row) for n, row in load_rows(args.source, args.rows).items()]
    ablation = {n: source["ablation"][n] for n in args.rows if n in source.get("ablation", {})}
    origin = {key: source[key] for key in ("benchmark", "created", "git_rev", "machine", "wall_seconds", "cpu_seconds")}
    return written + redraw(args, summary, ablation, {n: origin for n in args.rows})


if __name__ == "__main__":
    import tyro

    for path in rerun_rows(tyro.cli(RowsArgs)):
        print(f"wrote {path}")
