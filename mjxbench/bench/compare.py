"""Stage III: the best RL policy against the best VLA policy of each scene, on cost and benefit.

Everything is read from a results directory and the policies' artifacts, or measured here:
- success: pickup / place / align on the test placements (the Stage I / II result files);
- demonstrations: how many each was trained on, and, where the sample-efficiency sweep measured
  the learner (sweep/<scene>.json), the fewest that reach 80% pickup, with its interval;
- training wall time (the trainer's train_seconds) and parameters (counted in the artifact);
- inference latency: the policy's jitted step measured here on one observation, median and max
  over consecutive steps (a chunked VLA head replans every few steps: that is the max);
- peak installation force (mean over test rollouts, and the largest);
- robustness: pickup at twice the training perturbation range (robustness/<scene>_<family>.json).

"Best" within a family is the highest mean of the three stage rates (ties: pickup, then fewer
demonstrations). The artifact of a result is the path it records if that exists, else
<checkpoints>/<scene>_<name> (the shipped copy).
"""

from __future__ import annotations

import json
import pathlib
import time
from collections.abc import Mapping

import jax
import numpy as np
from matplotlib.figure import Figure

from mjxbench.envs import make
from mjxbench.eval.evaluator import STAGES
from mjxbench.policies import artifact

# Result directories per family: Stage I writes table1/ (desk) and table1_<scene>/ (ground, ...).
FAMILIES = {"RL": "table1*", "VLA": "table2"}
COLUMNS = ("Family", "Policy", "Pickup", "Place", "Align", "Demos (trained / 80% pickup)", "Train time",
           "Parameters", "Latency median / max", "Peak force mean / max", "Pickup at 2x range")


def load_rows(root: pathlib.Path) -> list[dict]:
    rows = []
    for family, table in FAMILIES.items():
        for path in sorted(root.glob(f"{table}/*.json")):
            data = json.loads(path.read_text())
            rows.append({"family": family, "name": path.stem, "file": str(path.relative_to(root)), "data": data})
    return rows


def score(row: dict) -> tuple:
    d = row["data"]
    return (float(np.mean([d[s]["rate"] for s in STAGES])), d["pickup"]["rate"], -float(d.get("n_demos") or 0))


def best_per_scene(rows: list[dict]) -> dict[str, dict[str, dict]]:
    """{scene: {family: best row}}; a scene lacking a family's result has no entry for it."""
    best: dict[str, dict[str, dict]] = {}
    for row in rows:
        scene = row["data"]["scene"]
        current = best.setdefault(scene, {}).get(row["family"])
        if current is None or score(row) > score(current):
            best[scene][row["family"]] = row
    return best


def artifact_dir(row: dict, checkpoints: pathlib.Path) -> pathlib.Path | None:
    recorded = row["data"].get("artifact")
    if isinstance(recorded, str) and (pathlib.Path(recorded) / "artifact.json").is_file():
        return pathlib.Path(recorded)
    shipped = checkpoints / row["name"]
    return shipped if (shipped / "artifact.json").is_file() else None


def parameter_count(path: pathlib.Path) -> int:
    """Numbers in the artifact's parameter file (weights and the normalisers deployed with them)."""
    with np.load(path / "params.npz") as params:
        return int(sum(params[k].size for k in params.files))


def latency(path: pathlib.Path, steps: int = 24, seed: int = 0) -> dict:
    """Wall milliseconds of the policy's jitted step on this machine, over `steps` consecutive steps."""
    spec = artifact.read_spec(path)
    env = artifact.env_for(path, make(spec.scene, action_space=spec.action_space))
    policy, params = artifact.load(path, env)
    key = jax.random.PRNGKey(seed)
    obs = jax.jit(env.reset)(key).obs
    carry = jax.jit(policy.init)(params, obs, key)
    step = jax.jit(policy.apply)
    t0 = time.perf_counter()
    jax.block_until_ready(step(params, obs, carry, key))
    compile_ms = 1e3 * (time.perf_counter() - t0)
    times = []
    for k in jax.random.split(key, steps):
        t0 = time.perf_counter()
        _, carry = jax.block_until_ready(step(params, obs, carry, k))
        times.append(1e3 * (time.perf_counter() - t0))
    return {"median_ms": float(np.median(times)), "max_ms": float(np.max(times)), "mean_ms": float(np.mean(times)),
            "steps": steps, "first_call_ms": compile_ms}


def sweep_minimum(root: pathlib.Path, scene: str, learner: str) -> dict | None:
    path = root / "sweep" / f"{scene}.json"
    if not path.is_file():
        return None
    learners = json.loads(path.read_text()).get("learners", {})
    return learners.get(learner, {}).get("min_demos", {}).get("pickup_80")


def row_sweep_minimum(root: pathlib.Path, row: dict) -> dict | None:
    """The sweep's fewest demonstrations to 80% pickup for the row's learner: a label MLP row (desk's
    mlp_ee, ground's mlp) is the sweep's "mlp_label", a joint_delta row the learner of its name; a
    row acting otherwise is none of the sweep's learners: None."""
    d = row["data"]
    if d.get("config", {}).get("bc", {}).get("target") == "label":
        return sweep_minimum(root, d["scene"], "mlp_label")
    if d.get("action_space") != "joint_delta":
        return None
    return sweep_minimum(root, d["scene"], row["name"].split("_", 1)[1])


def robustness_at_2x(root: pathlib.Path, name: str) -> dict | None:
    path = root / "robustness" / f"{name}.json"
    if not path.is_file():
        return None
    from mjxbench.bench.robustness import score as at_2x

    return at_2x(json.loads(path.read_text()))


def compare(root: pathlib.Path, checkpoints: pathlib.Path) -> dict:
    """Stage III's comparison of the results in `root`: {"scenes": {scene: {family: entry}}}."""
    scenes = {}
    for scene, families in sorted(best_per_scene(load_rows(root)).items()):
        scenes[scene] = {}
        for family, row in families.items():
            d = row["data"]
            path = artifact_dir(row, checkpoints)
            scenes[scene][family] = {
                "policy": d["policy"], "name": row["name"], "result_file": row["file"],
                "artifact": None if path is None else str(path),
                **{stage: d[stage] for stage in STAGES},
                "n_demos": d.get("n_demos"),
                "min_demos_pickup_80": row_sweep_minimum(root, row),
                "train_seconds": d.get("train_seconds"),
                "parameters": None if path is None else parameter_count(path),
                "latency": None if path is None else latency(path),
                "peak_force": d.get("peak_force"), "peak_force_max": d.get("peak_force_max"),
                "robustness_pickup_2x": robustness_at_2x(root, row["name"]),
            }
    return {"scenes": scenes, "rule": "best = highest mean of pickup/place/align rates; ties: pickup, fewer demos"}


def _rate(block: Mapping | None) -> str:
    if not block:
        return "—"
    lo, hi = block["ci"]
    return f"{100 * block['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def _demos(e: dict) -> str:
    m = e["min_demos_pickup_80"]
    if m is None:
        return f"{e['n_demos']} / —"
    count = "not reached" if m["count"] is None else str(m["count"])
    lo, hi = ("—" if v is None else str(v) for v in m["ci"])
    return f"{e['n_demos']} / {count} [{lo}, {hi}]"


def table(comparison: dict) -> str:
    lines = ["| Scene | " + " | ".join(COLUMNS) + " |", "|" + "---|" * (len(COLUMNS) + 1)]
    for scene, families in comparison["scenes"].items():
        for family in FAMILIES:
            e = families.get(family)
            if e is None:
                lines.append(f"| {scene} | {family} | (no result) |" + " — |" * (len(COLUMNS) - 2))
                continue
            lat = e["latency"]
            cells = [scene, family, e["policy"], *(_rate(e[s]) for s in STAGES), _demos(e),
                     "—" if e["train_seconds"] is None else f"{e['train_seconds']:.0f} s",
                     "—" if e["parameters"] is None else f"{e['parameters']:,}",
                     "—" if lat is None else f"{lat['median_ms']:.2f} / {lat['max_ms']:.2f} ms",
                     "—" if e["peak_force"] is None else f"{e['peak_force']:.0f} / {e['peak_force_max']:.0f} N",
                     _rate(e["robustness_pickup_2x"])]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(comparison: dict) -> Figure:
    """Success per stage, and the cost columns (log scale), of each scene's best RL and VLA policy."""
    entries = [(f"{scene}\n{family}: {e['policy']}", e) for scene, fams in comparison["scenes"].items()
               for family, e in fams.items()]
    fig = Figure(figsize=(13, 3.6))
    axes = fig.subplots(1, 4)
    x = np.arange(len(entries))
    for j, stage in enumerate(STAGES):
        rates = np.array([e[stage]["rate"] for _, e in entries])
        ci = np.array([e[stage]["ci"] for _, e in entries]).reshape(-1, 2)
        axes[0].bar(x + (j - 1) * 0.27, 100 * rates, 0.27, yerr=100 * np.abs(ci.T - rates), label=stage, capsize=2)
    axes[0].set_ylabel("success (%)")
    axes[0].legend(fontsize=7)
    costs = (("train_seconds", "training wall time (s)", lambda e: e["train_seconds"]),
             ("parameters", "parameters", lambda e: e["parameters"]),
             ("latency", "step latency, median (ms)", lambda e: e["latency"] and e["latency"]["median_ms"]))
    for ax, (_, label, get) in zip(axes[1:], costs, strict=True):
        values = [get(e) or np.nan for _, e in entries]  # unmeasured: no bar
        ax.bar(x, values, color=["C0" if "RL" in n else "C3" for n, _ in entries])
        ax.set_yscale("log")
        ax.set_ylabel(label)
    for ax in axes:
        ax.set_xticks(x, [n for n, _ in entries], fontsize=6)
    fig.suptitle("Stage III: best RL vs best VLA per scene")
    fig.tight_layout()
    return fig
