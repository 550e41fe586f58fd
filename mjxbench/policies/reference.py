"""Reference policies: artifacts shipped in checkpoints/<name>/ (default <scene>_<family>) with the rates CI checks.

    dest = ship(artifact_dir, checkpoints, test_result)   # copy, replay, write expected.json
    result = replay(dest)                                 # what tests/test_cli_smoke.py runs
    outside(result, expected(dest))                       # stages whose replayed rate left its interval

`expected.json` holds the replay's evaluator config (rollouts, seed, max_steps, perturbation,
devices, check_every) and, per stage, the interval the replayed rate must fall in: the hull of
the 95% interval measured on the policy's test placements (e.g. 50, `test_result`) and the
Wilson interval of the replay itself. The replay is run here, at shipping time, with the very
function CI runs: the few-rollout batch is vectorised differently from the 50-rollout one, and
stochastic heads (the VLA policies) diverge from there, so the first few outcomes of the long
evaluation are no prediction of the replay. Rollout i depends on its placement key alone, so the
replay scores the same unless loading, the env or the policy changes behaviour; the replay's own
interval leaves room for last-bit numeric drift across machines (one flipped rollout of a few).
"""

from __future__ import annotations

import json
import pathlib
import shutil
from collections.abc import Mapping
from typing import Any

import jax

from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.eval.report import format_rate
from mjxbench.eval.stats import wilson_interval
from mjxbench.policies import artifact

STAGES = ("pickup", "place", "align")
EXPECTED = "expected.json"
# A shipped artifact's size limit: inference parameters only. The faithful pi0.5 (a reasoning trunk
# and an action expert, 1.6M parameters) is 6.1 MiB; issue 11 asked ~5 MB of the earlier heads.
MAX_BYTES = 8 * 2**20
REPLAY_KEYS = ("rollouts", "seed", "max_steps", "perturbation", "devices", "check_every")


def expected(path) -> dict:
    """The expected.json of the shipped policy at `path`."""
    file = pathlib.Path(path) / EXPECTED
    if not file.is_file():
        raise FileNotFoundError(f"{path} has no {EXPECTED}: ship it with python experiments/ship_policy.py")
    return json.loads(file.read_text())


def replay(path, config: Mapping[str, Any] | None = None) -> dict:
    """Evaluate the artifact at `path` with the replay config of its expected.json (or `config`)."""
    cfg = expected(path) if config is None else config
    spec = artifact.read_spec(path)
    env = artifact.env_for(path, make(spec.scene, action_space=spec.action_space, perturbation=cfg["perturbation"]))
    policy, params = artifact.load(path, env)
    evaluator = Evaluator(env, policy, EvalConfig(n_rollouts=cfg["rollouts"], seed=cfg["seed"], max_steps=cfg["max_steps"],
                                                  devices=cfg.get("devices"), check_every=cfg.get("check_every", 25)))
    return evaluator.evaluate(params)


def outside(result: Mapping, expected: Mapping) -> dict:
    """{stage: (replayed rate, interval)} for each stage whose rate left its recorded interval."""
    return {s: (result[s]["rate"], expected[s]) for s in STAGES if not expected[s][0] <= result[s]["rate"] <= expected[s][1]}


def hull(config: Mapping, replayed: Mapping, test: Mapping) -> dict:
    """expected.json from a replay result and the policy's result on its test placements."""
    out = {k: config[k] for k in REPLAY_KEYS}
    for stage in STAGES:
        block = replayed[stage]
        lo, hi = wilson_interval(block["successes"], block["n"])
        out[stage] = [float(min(lo, test[stage]["ci"][0])), float(max(hi, test[stage]["ci"][1]))]
        out[f"{stage}_measured"] = {"replay": {**block, "ci": [float(lo), float(hi)]}, "test": test[stage]}
    out["n_demos"] = test.get("n_demos")
    return out


def replay_config(test: Mapping, rollouts: int) -> dict:
    """The replay of `test` (an evaluator result): its first `rollouts` placements, same stream and steps."""
    perturbation = test.get("config", {}).get("perturbation", "paper")
    return {"rollouts": rollouts, "seed": test["seed"], "max_steps": test["max_steps"], "perturbation": perturbation,
            "devices": jax.local_device_count(), "check_every": EvalConfig.check_every}


def ship(source, root, test: Mapping, rollouts: int = 4, name: str | None = None) -> pathlib.Path:
    """Copy the artifact `source` to <root>/<name>/, replay it and write its expected.json.

    `test` is the policy's evaluator result on its test placements (stream "test", e.g. 50 of
    them); `rollouts` are the placements CI replays. `name` defaults to <scene>_<family>, the
    scene's reference policy of that family; another policy of the same scene and family (e.g. a
    pretrained head) needs its own name so it does not replace that one. `source` may already be
    a directory of `root` (re-recording a shipped policy's expected.json): it keeps its name.
    """
    if test.get("stream", {}).get("purpose") != "test":
        raise ValueError(f"the result to ship with was not scored on the test stream ({test.get('stream')}); "
                         "evaluate the policy with experiments/evaluate.py (test placements)")
    src = artifact.resolve(pathlib.Path(source))
    spec = artifact.read_spec(src)
    size = sum(p.stat().st_size for p in src.iterdir() if p.is_file() and p.name != EXPECTED)
    if size > MAX_BYTES:
        raise ValueError(f"the artifact {src} is {size / 2**20:.1f} MiB, over {MAX_BYTES / 2**20:.0f} MiB: train a "
                         "smaller network (e.g. --head.width / --head.depth, --bc.hidden)")
    if name is None:  # a shipped policy being re-recorded keeps its directory
        name = src.name if src.parent.resolve() == pathlib.Path(root).resolve() else f"{spec.scene}_{spec.family}"
    if not name or pathlib.Path(name).name != name or name.startswith("."):
        raise ValueError(f"name={name!r} is not a directory name under {root}: pass a plain name, e.g. "
                         f"'pretrained_{spec.family}'")
    dest = pathlib.Path(root) / name
    if dest.resolve() != src.resolve():
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(src, dest)
    config = replay_config(test, rollouts)
    (dest / EXPECTED).write_text(json.dumps(hull(config, replay(dest, config), test), indent=2) + "\n")
    write_readme(pathlib.Path(root))
    return dest


README_HEAD = """# Shipped reference policies

Each directory is a policy artifact (`python experiments/evaluate.py --policy checkpoints/<name>`)
with `expected.json`: the evaluator config `tests/test_cli_smoke.py` replays it with (its first
few test placements) and, per stage, the interval the replayed rate must fall in (the hull of the
95% interval on the test placements below and that of the replay, run when the policy was
shipped). Rebuild them all (and this list) with

    python experiments/benchmark.py --stage all --checkpoints checkpoints/

Success on the test placements (95% Wilson interval), as measured when each was trained:

| Policy | Scene | Acts in | Demos | Test placements | Pickup | Place | Align | CI replay | Size |
|---|---|---|---|---|---|---|---|---|---|
"""
README_END = "<!-- end of the generated list: write_readme keeps what follows -->\n"


def write_readme(root: pathlib.Path) -> pathlib.Path:
    """<root>/README.md: one row per shipped policy, from its artifact and expected.json."""
    rows = []
    for d in sorted(p for p in root.iterdir() if (p / EXPECTED).is_file()):
        spec, exp = artifact.read_spec(d), expected(d)
        if any("test" not in exp.get(f"{s}_measured", {}) for s in STAGES):
            raise ValueError(f"{d / EXPECTED} was not written by reference.ship (no replay and test measurements): "
                             f"re-record it with python experiments/ship_policy.py {d} --result <its test result JSON>")
        test = [exp[f"{s}_measured"]["test"] for s in STAGES]
        size = sum(f.stat().st_size for f in d.iterdir() if f.name != EXPECTED) / 2**20
        replayed = "/".join(str(exp[f"{s}_measured"]["replay"]["successes"]) for s in STAGES)
        rows.append(f"| `{d.name}` | {spec.scene} | {spec.action_space} | {exp.get('n_demos') or '—'} | {test[0]['n']} | "
                    + " | ".join(format_rate(t) for t in test)
                    + f" | {replayed} of {exp['rollouts']} | {size:.2f} MiB |")
    path = root / "README.md"
    # What follows the generated list (hand-written notes) is kept as it is.
    old = path.read_text() if path.is_file() else ""
    kept = old.split(README_END, 1)[1] if README_END in old else ""
    path.write_text(README_HEAD + "\n".join(rows) + "\n\n" + README_END + kept)
    return path
