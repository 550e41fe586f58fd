"""Markdown tables and plots from evaluator result files.

    python -m mjxbench.eval.report results/*.json --out results/report.md --plots results/
    python -m mjxbench.eval.report results/            # regenerate the tables in results/README.md
    python -m mjxbench.eval.report results/ --check    # exit 1 when results/README.md is stale

A results directory holds table1/*.json (Stage I on desk: experiments/benchmark.py --stage 1),
table1_<scene>/*.json (the Stage I agents on another scene) and table2/*.json (Stage II, the VLA
variants); its README.md carries the generated tables (beside the
paper's numbers) between two marker lines, and everything outside them is prose kept as written.

Table 1 (paper: MLP vs DQN): Model | Pickup success (perturbed) | Pickup success (fixed) |
Mean joint-angle error (rad) | Overfit. Table 2 (paper: VLA models): Model | Scene | Pickup |
Place | Align. Rates are percentages with the interval stored in each file. The report opens
with the success tolerances recorded in the files, so every table says what success meant.

A result file is the evaluator's JSON (see mjxbench.eval.evaluator): every file needs "policy"
and "tolerances"; each table or plot needs the stage blocks it shows ({"rate", "ci": [lo, hi]},
optionally "successes", "n", "confidence"). Optional: "pickup_fixed", "joint_angle_error",
"overfit", and "n_demos" (files carrying it also feed the success-vs-demonstrations plot).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from mjxbench.eval.stats import aggregate_seeds

STAGES = ("pickup", "place", "align")
MISSING = "—"

TABLE1_HEADER = (
    "| Model | Pickup success (perturbed) | Pickup success (fixed) | Mean joint-angle error (rad) | Overfit |"
)
TABLE2_HEADER = "| Model | Scene | Pickup | Place | Align |"


class ResultError(ValueError):
    """A result file the report cannot use; the message names the file and the key."""


@dataclasses.dataclass(frozen=True)
class Rate:
    rate: float
    lo: float
    hi: float
    confidence: float | None


@dataclasses.dataclass(frozen=True)
class Result:
    """One parsed result file; `path` is kept so every error can name the file."""

    path: str
    data: Mapping[str, Any]

    def require(self, key: str, needed_for: str):
        if key not in self.data:
            raise ResultError(f"{self.path}: missing key {key!r} (needed for {needed_for})")
        return self.data[key]

    def rate(self, key: str, needed_for: str) -> Rate:
        return _parse_rate(self.require(key, needed_for), f"{self.path}: {key!r}")

    def optional_rate(self, key: str) -> Rate | None:
        value = self.data.get(key)
        return None if value is None else _parse_rate(value, f"{self.path}: {key!r}")

    @property
    def label(self) -> str:
        details = [f"{self.data['n_demos']} demos"] if self.data.get("n_demos") is not None else []
        if self.data.get("action_space") is not None:
            details.append(f"acting in {self.data['action_space']}")
        config = self.data.get("config")
        if isinstance(config, dict) and isinstance(config.get("bc"), dict) and config["bc"].get("target") == "label":
            details.append("label target")  # the MLP regressing the ee_delta label, not the joint motion
        return str(self.data["policy"]) + (f" ({', '.join(details)})" if details else "")


def load_result(path: str | os.PathLike) -> Result:
    """Read and check one result file; ResultError names the file and what is wrong."""
    try:
        text = pathlib.Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise ResultError(f"{path}: cannot read result file ({e.strerror or e})") from e
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ResultError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from e
    if not isinstance(data, dict):
        raise ResultError(f"{path}: expected a JSON object at the top level, got {type(data).__name__}")
    result = Result(str(path), data)
    result.require("policy", "every table")
    if not isinstance(result.require("tolerances", "the success-criteria header"), dict):
        raise ResultError(f"{path}: 'tolerances' must be an object mapping tolerance names to values")
    return result


def table1(results: Sequence[Result], stages: Sequence[str] = ()) -> str:
    """Paper Table 1 (MLP vs DQN), one row per result, in the order given; `stages` (of place, align)
    add their perturbed-placement rates as columns (the paper's Stage I reports pickup only)."""
    rows = [TABLE1_HEADER + "".join(f" {s.capitalize()} (perturbed) |" for s in stages),
            "|---|---|---|---|---|" + "---|" * len(stages)]
    for r in results:
        err = r.data.get("joint_angle_error")
        if err is not None and (isinstance(err, bool) or not isinstance(err, (int, float))):
            raise ResultError(f"{r.path}: 'joint_angle_error' must be a number (radians), got {err!r}")
        overfit = r.data.get("overfit")
        if overfit is not None and not isinstance(overfit, bool):
            raise ResultError(f"{r.path}: 'overfit' must be true or false, got {overfit!r}")
        cells = [
            _md(r.label),
            _fmt_rate(r.rate("pickup", "Table 1")),
            _fmt_rate(r.optional_rate("pickup_fixed")),
            MISSING if err is None else f"{err:.3f}",
            MISSING if overfit is None else ("yes" if overfit else "no"),
            *(_fmt_rate(r.rate(s, "a Stage I table's columns")) for s in stages),
        ]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def table2(results: Sequence[Result]) -> str:
    """Paper Table 2 (VLA models): pickup, place and align rates per model and scene."""
    rows = [TABLE2_HEADER, "|---|---|---|---|---|"]
    for r in results:
        cells = [_md(r.label), _md(str(r.require("scene", "Table 2")))]
        cells += [_fmt_rate(r.rate(stage, "Table 2")) for stage in STAGES]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def tolerance_header(results: Sequence[Result]) -> str:
    """Which success tolerances each result was scored with, warning when a scene mixes them."""
    groups: dict[str, list[Result]] = {}
    for r in results:
        groups.setdefault(json.dumps(r.data["tolerances"], sort_keys=True), []).append(r)
    lines = ["## Success criteria", "", "Tolerances recorded in the result files:", ""]
    for key, members in groups.items():
        who = list(dict.fromkeys(_who(r) for r in members))
        lines.append(f"- {_fmt_tolerances(json.loads(key))}: {', '.join(who)}")
    scenes: dict[Any, set[str]] = {}
    for key, members in groups.items():
        for r in members:
            scenes.setdefault(r.data.get("scene"), set()).add(key)
    mixed = [scene for scene, keys in scenes.items() if len(keys) > 1]
    for scene in mixed:
        where = f"scene `{scene}`" if scene is not None else "results without a scene"
        lines += ["", f"**Warning:** {where} uses different tolerances across files; those rows are not comparable."]
    return "\n".join(lines)


def plot_stage_success(results: Sequence[Result], path: str | os.PathLike) -> pathlib.Path:
    """Grouped bars: success rate per result (x) and stage (bars), CI as error bars."""
    if not results:
        raise ResultError("no results to plot")
    stages = [s for s in STAGES if all(s in r.data for r in results)]
    if not stages:
        raise ResultError(f"no stage of {STAGES} is present in every result file; nothing to plot")
    with_scene = len({r.data.get("scene") for r in results}) > 1
    labels = [r.label + (f"\n{r.data.get('scene')}" if with_scene else "") for r in results]
    fig = Figure(figsize=(max(4.0, 0.6 * len(results) * len(stages) + 1.5), 3.8))
    ax = fig.subplots()
    x = np.arange(len(results))
    width = 0.8 / len(stages)
    for i, stage in enumerate(stages):
        rates = [r.rate(stage, "the stage-success plot") for r in results]
        y = np.array([q.rate for q in rates]) * 100
        yerr = np.array([[q.rate - q.lo for q in rates], [q.hi - q.rate for q in rates]]) * 100
        # An interval need not contain the point estimate (e.g. an equal-tailed Beta at 0/n).
        ax.bar(x + (i - (len(stages) - 1) / 2) * width, y, width, yerr=np.clip(yerr, 0, None), capsize=3, label=stage)
    ax.set_xticks(x, labels)
    ax.set_ylabel("Success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(loc="upper right", fontsize="small")
    ax.set_title("Success rate per stage (error bars: stored CI)")
    return _save(fig, path)


def plot_demo_sweep(results: Sequence[Result], path: str | os.PathLike) -> pathlib.Path:
    """Success vs number of demonstrations: one line per (policy, scene), one panel per stage.

    Several files at the same (policy, scene, n_demos), e.g. training seeds, are pooled into
    their mean with a 95% bootstrap interval over files (`aggregate_seeds`); that band shows
    seed-to-seed spread only (it is zero-width when the seeds agree), while a single file shows
    its own stored rollout-level CI.
    """
    if not results:
        raise ResultError("no results to plot")
    stages = [s for s in STAGES if all(s in r.data for r in results)]
    if not stages:
        raise ResultError(f"no stage of {STAGES} is present in every result file; nothing to plot")
    series: dict[tuple[str, Any], dict[int, list[Result]]] = {}
    for r in results:
        n_demos = r.require("n_demos", "the success-vs-demonstrations plot")
        if isinstance(n_demos, bool) or not isinstance(n_demos, int) or n_demos < 1:
            raise ResultError(f"{r.path}: 'n_demos' must be a positive integer, got {n_demos!r}")
        key = (str(r.data["policy"]), r.data.get("scene"))
        series.setdefault(key, {}).setdefault(n_demos, []).append(r)
    with_scene = len({scene for _, scene in series}) > 1
    all_n = sorted({n for points in series.values() for n in points})
    fig = Figure(figsize=(4.2 * len(stages), 3.6))
    axes = np.atleast_1d(fig.subplots(1, len(stages), sharey=True))
    for ax, stage in zip(axes, stages, strict=False):
        for (policy, scene), points in series.items():
            xs = sorted(points)
            ys, los, his = zip(*(_pooled(points[n], stage) for n in xs), strict=False)
            label = policy + (f" ({scene})" if with_scene else "")
            (line,) = ax.plot(xs, 100 * np.array(ys), marker="o", label=label)
            ax.fill_between(xs, 100 * np.array(los), 100 * np.array(his), color=line.get_color(), alpha=0.2)
        if all_n[-1] >= 10 * all_n[0]:
            ax.set_xscale("log")
            ax.minorticks_off()
        ax.set_xticks(all_n, [str(n) for n in all_n])
        ax.set_title(stage)
        ax.set_xlabel("Demonstrations")
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("Success rate (%)")
    axes[0].legend(loc="lower right", fontsize="small")
    return _save(fig, path)


def write_plots(results: Sequence[Result], out_dir: str | os.PathLike) -> list[pathlib.Path]:
    """stage_success.png always; demo_sweep.png from the results that carry "n_demos"."""
    out_dir = pathlib.Path(out_dir)
    paths = [plot_stage_success(results, out_dir / "stage_success.png")]
    sweep = [r for r in results if r.data.get("n_demos") is not None]
    if sweep:
        paths.append(plot_demo_sweep(sweep, out_dir / "demo_sweep.png"))
    return paths


def render_report(
    results: Sequence[Result],
    tables: Sequence[int] = (1, 2),
    plots: Sequence[pathlib.Path] = (),
    report_dir: str | os.PathLike | None = None,
) -> str:
    """The whole markdown report; plot links are made relative to `report_dir`."""
    if not results:
        raise ResultError("no result files given")
    unknown = set(tables) - {1, 2}
    if unknown:
        raise ValueError(f"tables must be a subset of (1, 2); got {sorted(unknown)}")
    parts = ["# Evaluation report", tolerance_header(results), _interval_note(results)]
    if 1 in tables:
        parts += ["## Table 1: MLP vs DQN", table1(results)]
    if 2 in tables:
        parts += ["## Table 2: VLA models", table2(results)]
    if plots:
        base = pathlib.Path(report_dir) if report_dir is not None else pathlib.Path.cwd()
        links = [f"![{p.stem}]({pathlib.Path(os.path.relpath(p, base)).as_posix()})" for p in plots]
        parts += ["## Plots", "\n\n".join(links)]
    sources = [f"- `{r.path}`: git {r.data.get('git_rev', 'not recorded')}" for r in results]
    parts += ["## Sources", "\n".join(sources) or "(none yet)"]
    return "\n\n".join(parts) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mjxbench.eval.report", description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="+", type=pathlib.Path, help="result JSON files, or one results directory")
    parser.add_argument("--check", action="store_true", help="with a directory: fail when its README.md is stale")
    parser.add_argument("--out", type=pathlib.Path, help="markdown file to write (default: stdout)")
    parser.add_argument("--plots", type=pathlib.Path, help="directory for PNG plots (default: no plots)")
    parser.add_argument("--tables", type=int, nargs="+", choices=(1, 2), default=[1, 2], help="tables to include")
    args = parser.parse_args(argv)
    if len(args.results) == 1 and args.results[0].is_dir():
        try:
            fresh = regenerate_readme(args.results[0], check=args.check)
        except ResultError as e:
            parser.exit(2, f"error: {e}\n")
        where = args.results[0] / README
        if args.check and not fresh:
            parser.exit(1, f"{where} is stale: regenerate it with python -m mjxbench.eval.report {args.results[0]}\n")
        print(f"{where}: {'up to date' if fresh else 'tables regenerated'}")
        return 0
    if args.check:
        parser.error("--check needs one results directory")
    try:
        results = [load_result(p) for p in args.results]
        plots = write_plots(results, args.plots) if args.plots is not None else []
        report_dir = args.out.parent if args.out is not None else pathlib.Path.cwd()
        text = render_report(results, args.tables, plots, report_dir)
    except ResultError as e:
        parser.exit(2, f"error: {e}\n")
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
    return 0


# The paper's reported numbers (single runs, no intervals), shown beside the measured tables. Its
# Table 1 gives one pickup rate; its Stage II text says the DQN was evaluated at a fixed
# placement, so that rate sits in the fixed column.
PAPER_TABLE1 = ("| DQN (paper, 100 demos) | — | 100% | 0.184 | no |", "| MLP (paper, 100 demos) | — | 100% | 0.020 | yes |")
PAPER_TABLE2 = ("| π0 (paper) | desk | 60% | 44% | 32% |", "| π0.5 (paper) | ground | 100% | 96% | 80% |",
                "| OpenVLA (paper) | ground/desk | 0% | 0% | 0% |")
README = "README.md"
BEGIN = "<!-- begin generated tables: python -m mjxbench.eval.report results/ (do not edit by hand) -->"
END = "<!-- end generated tables -->"


# Titles name their file's stem as {stem} (the sweep writes one file per scene).
EXTRA_SECTIONS = (("Sample efficiency ({stem})", "sweep/*.md"), ("Robustness", "robustness/robustness.md"),
                  ("Stage III: best RL vs best VLA", "stage3/comparison.md"))


def directory_tables(root: str | os.PathLike) -> str:
    """The markdown tables of a results directory: Table 1 from table1/*.json, Table 2 from
    table2/*.json, and Table 1's columns with place and align for the Stage I agents on another scene from
    table1_<scene>/*.json (the paper's Table 1 is desk only, so those have no paper rows)."""
    root = pathlib.Path(root)
    others = sorted(p.name for p in root.glob("table1_*") if p.is_dir())
    sections = [("table1", "Table 1: MLP vs DQN (Stage I, desk)", table1, PAPER_TABLE1),
                ("table2", "Table 2: VLA models (Stage II)", table2, PAPER_TABLE2),
                *((d, f"Stage I agents on {d.removeprefix('table1_')} (Table 1's columns, place and align; not in the paper)",
                   lambda rs: table1(rs, ("place", "align")), None) for d in others)]
    results = {d: [load_result(p) for p in sorted(root.glob(f"{d}/*.json"))] for d, *_ in sections}
    everything = [r for rs in results.values() for r in rs]
    parts = [tolerance_header(everything), _interval_note(everything)] if everything else []
    for d, title, table, paper in sections:
        measured = table(results[d]) if results[d] else f"(no results in {root.name}/{d}/ yet)"
        parts += [f"## {title}", "Measured:", measured]
        if paper is not None:
            header = TABLE1_HEADER if table is table1 else TABLE2_HEADER
            parts += ["The paper:", "\n".join([header, "|---|---|---|---|---|", *paper])]
    for title, pattern in EXTRA_SECTIONS:  # written by mjxbench/bench/stages.py, beside their JSON and figure
        for md in sorted(root.glob(pattern)):
            figure = md.with_suffix(".png").relative_to(root).as_posix()
            named = title.format(stem=md.stem)
            parts += [f"## {named}", md.read_text(encoding="utf-8").strip(), f"![{named}]({figure})"]
    sources = [f"- `{pathlib.Path(r.path).relative_to(root).as_posix()}`: git {r.data.get('git_rev', 'not recorded')}, "
               f"stream {json.dumps(r.data.get('stream'))}" for r in everything]
    parts += ["## Sources", "\n".join(sources) or "(none yet)"]
    return "\n\n".join(parts)


def regenerate_readme(root: str | os.PathLike, check: bool = False) -> bool:
    """Rewrite the generated block of root/README.md (check: only compare). -> whether it was up to date."""
    path = pathlib.Path(root) / README
    text = path.read_text(encoding="utf-8") if path.exists() else f"# Results\n\n{BEGIN}\n{END}\n"
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise ResultError(f"{path}: needs exactly one {BEGIN!r} line followed by one {END!r} line")
    head, rest = text.split(BEGIN)
    old, tail = rest.split(END)
    new = "\n" + directory_tables(root) + "\n"
    if old != new and not check:
        path.write_text(head + BEGIN + new + END + tail, encoding="utf-8")
    return old == new


def _parse_rate(block, where: str) -> Rate:
    if not isinstance(block, dict):
        raise ResultError(f"{where} must be an object with 'rate' and 'ci', got {block!r}")
    for key in ("rate", "ci"):
        if key not in block:
            raise ResultError(f"{where}: missing key {key!r}")
    rate, ci = block["rate"], block["ci"]
    if not _is_unit(rate):
        raise ResultError(f"{where}: 'rate' must be a number in [0, 1], got {rate!r}")
    if not (isinstance(ci, list) and len(ci) == 2 and all(_is_unit(v) for v in ci) and ci[0] <= ci[1]):
        raise ResultError(f"{where}: 'ci' must be [lo, hi] with 0 <= lo <= hi <= 1, got {ci!r}")
    confidence = block.get("confidence")
    return Rate(float(rate), float(ci[0]), float(ci[1]), None if confidence is None else float(confidence))


def _is_unit(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and 0.0 <= v <= 1.0


def _pooled(results: Sequence[Result], stage: str) -> tuple[float, float, float]:
    rates = [r.rate(stage, "the success-vs-demonstrations plot") for r in results]
    if len(rates) == 1:
        return rates[0].rate, rates[0].lo, rates[0].hi
    agg = aggregate_seeds([q.rate for q in rates])
    return agg["mean"], agg["mean_ci"][0], agg["mean_ci"][1]


def _interval_note(results: Sequence[Result]) -> str:
    levels = set()
    for r in results:
        for key in (*STAGES, "pickup_fixed"):
            block = r.data.get(key)
            if isinstance(block, dict):
                levels.add(block.get("confidence"))
    known = sorted(f"{100 * c:g}%" for c in levels if c is not None)
    if known and None not in levels:
        level = " / ".join(known) + " confidence interval"
    else:
        level = "confidence interval stored in the file (level not recorded in every file)"
    return f"Rates are success percentages over the evaluation rollouts; [lo, hi] is the {level}."


def _fmt_rate(q: Rate | None) -> str:
    if q is None:
        return MISSING
    return f"{100 * q.rate:.1f}% [{100 * q.lo:.1f}, {100 * q.hi:.1f}]"


def _fmt_tolerances(tolerances: Mapping[str, Any]) -> str:
    if not tolerances:
        return "(no tolerances recorded)"
    items = []
    for name, value in sorted(tolerances.items()):
        shown = f"{value:g}" if isinstance(value, float) and math.isfinite(value) else json.dumps(value)
        items.append(f"`{name}` = {shown}")
    return ", ".join(items)


def _who(r: Result) -> str:
    scene = r.data.get("scene")
    return _md(r.label) + (f" on `{scene}`" if scene is not None else "")


def _md(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _save(fig: Figure, path: str | os.PathLike) -> pathlib.Path:
    # Figure (not pyplot) renders through Agg without touching matplotlib's global backend, so
    # importing this module in a notebook leaves its inline backend alone.
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


if __name__ == "__main__":
    sys.exit(main())


def format_result_row(result: Mapping[str, Any]) -> str:
    """A small printable table of one evaluator result (per-stage rate and 95% interval)."""
    lines = [
        f"{result.get('policy', '?')} on {result['scene']}: {result['n_rollouts']} rollouts, seed {result['seed']}",
        "| stage | success | 95% CI |",
        "|---|---|---|",
    ]
    for stage in ("pickup", "place", "align"):
        block = result[stage]
        lo, hi = block["ci"]
        lines.append(f"| {stage} | {block['rate']:.1%} | [{lo:.1%}, {hi:.1%}] |")
    lines.append(
        f"episode length {result['episode_length']:.1f} steps, peak installation force "
        f"{result['peak_force']:.1f} N (mean), tolerances {_fmt_tolerances(result['tolerances'])}"
    )
    return "\n".join(lines)


def format_rate(block: Mapping[str, Any]) -> str:
    """'72% [58, 82]' from an evaluator stage block {"rate", "ci"}."""
    lo, hi = block["ci"]
    return f"{100 * block['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"



def print_training_summary(title: str, result: Mapping[str, Any], loss_name: str, paths: Mapping[str, Any],
                           baseline: str = "") -> None:
    """What train_mlp.py / train_dqn.py print at the end: the Table 1 quantities of `result`."""
    fixed, overfit = result["fixed"], result["overfit_detail"]
    print(title)
    print(f"  pickup {format_rate(result['pickup'])}  place {format_rate(result['place'])}  align {format_rate(result['align'])}"
          f"{baseline}")
    print(f"  fixed placement: pickup {format_rate(fixed['pickup'])}  place {format_rate(fixed['place'])}  align {format_rate(fixed['align'])}")
    error = (f"joint-angle error {result['joint_angle_error']:.4f} rad/step" if result.get("joint_angle_error") is not None
             else f"label error {result['label_error']:.4f} (ee_delta action units)")
    print(f"  {error} (held-out, one step), overfit: "
          f"{'yes' if overfit['overfit'] else 'no'} ({loss_name} train {overfit['final_train_loss']:.3g}, "
          f"val {overfit['final_val_loss']:.3g}, best val {overfit['best_val_loss']:.3g})")
    phases = "".join(f", {k.replace('_', ' ')} {v:.0f}s" for k, v in result.get("phase_seconds", {}).items() if k != "train")
    print(f"  trained in {result['train_seconds']:.0f}s, total {result['wall_seconds']:.0f}s{phases}; "
          f"wrote {paths['result']} and {paths['curves']}")
    print(f"  policy artifact: {paths['artifact']}  (python experiments/evaluate.py --policy {paths['artifact']})")
