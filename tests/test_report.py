"""Report tables/plots from hand-written result files, and the provenance every result carries."""

import copy
import dataclasses
import datetime
import enum
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxbench  # noqa: F401  (sets XLA flags before JAX starts)
from mjxbench.eval import report
from mjxbench.eval.report import ResultError, load_result, render_report, table1, table2, tolerance_header
from mjxbench.provenance import VERSIONED_DISTRIBUTIONS, git_revision, provenance, to_json_safe, write_result_json

STAND_TOL = {"lift_height": 0.05, "place_pos_tol": 0.02, "align_angle_tol": 0.0873}
FRAME_TOL = {"lift_height": 0.05, "place_pos_tol": 0.01, "align_angle_tol": 0.0349}


def stage(rate, lo, hi, n=50):
    return {"rate": rate, "ci": [lo, hi], "successes": round(rate * n), "n": n, "confidence": 0.95}


def evaluator_result(policy, scene, tolerances, pickup, place, align, **extra):
    """A result in the evaluator's schema (values hand-picked so rounding has no ties)."""
    return {
        "scene": scene,
        "policy": policy,
        "n_rollouts": 50,
        "seed": 0,
        "pickup": pickup,
        "place": place,
        "align": align,
        "episode_length": 120.5,
        "peak_force": 31.2,
        "tolerances": tolerances,
        "per_rollout": {"pickup": [True, False], "place": [False, False], "align": [False, False]},
        "config": {"scene": scene},
        "git_rev": "0123456789abcdef0123456789abcdef01234567",
        "versions": {"jax": "0.10.2"},
        **extra,
    }


MLP = evaluator_result(
    "mlp",
    "stand",
    STAND_TOL,
    stage(0.72, 0.5833, 0.8253),
    stage(0.44, 0.3114, 0.5771),
    stage(0.2, 0.1124, 0.3304),
    pickup_fixed={"rate": 0.96, "ci": [0.8654, 0.989], "confidence": 0.95},
    joint_angle_error=0.0412,
    overfit=True,
)
DQN = evaluator_result(
    "dqn",
    "stand",
    STAND_TOL,
    stage(0.1, 0.0434, 0.2136),
    stage(0.0, 0.0, 0.0713),
    stage(0.0, 0.0, 0.0713),
)
VLA = evaluator_result(
    "vla-flow",
    "frame",
    FRAME_TOL,
    stage(0.9, 0.7864, 0.9566),
    stage(0.82, 0.6921, 0.9023),
    stage(0.66, 0.5216, 0.7756),
    n_demos=50,
)


@pytest.fixture
def files(tmp_path):
    paths = []
    for name, payload in (("mlp", MLP), ("dqn", DQN), ("vla", VLA)):
        paths.append(write_result_json(tmp_path / f"{name}.json", payload))
    return paths


def test_table1_exact_rows(files):
    rows = table1([load_result(p) for p in files]).splitlines()
    assert rows == [
        "| Model | Pickup success (perturbed) | Pickup success (fixed) | Mean joint-angle error (rad) | Overfit |",
        "|---|---|---|---|---|",
        "| mlp | 72.0% [58.3, 82.5] | 96.0% [86.5, 98.9] | 0.041 | yes |",
        "| dqn | 10.0% [4.3, 21.4] | — | — | — |",
        "| vla-flow (50 demos) | 90.0% [78.6, 95.7] | — | — | — |",
    ]
    # Stage I on another scene: the same columns, then place and align (the ground rows' point).
    wide = table1([load_result(files[0])], ("place", "align")).splitlines()
    assert wide[0].endswith("| Overfit | Place (perturbed) | Align (perturbed) |") and wide[1] == "|---" * 7 + "|"
    assert wide[2] == "| mlp | 72.0% [58.3, 82.5] | 96.0% [86.5, 98.9] | 0.041 | yes | 44.0% [31.1, 57.7] | 20.0% [11.2, 33.0] |"
    label = dict(MLP, action_space="ee_delta", joint_angle_error=None, config={"bc": {"target": "label"}})
    assert load_result(write_result_json(files[0].parent / "label.json", label)).label == "mlp (acting in ee_delta, label target)"


def test_table2_exact_rows(files):
    rows = table2([load_result(p) for p in files]).splitlines()
    assert rows == [
        "| Model | Scene | Pickup | Place | Align |",
        "|---|---|---|---|---|",
        "| mlp | stand | 72.0% [58.3, 82.5] | 44.0% [31.1, 57.7] | 20.0% [11.2, 33.0] |",
        "| dqn | stand | 10.0% [4.3, 21.4] | 0.0% [0.0, 7.1] | 0.0% [0.0, 7.1] |",
        "| vla-flow (50 demos) | frame | 90.0% [78.6, 95.7] | 82.0% [69.2, 90.2] | 66.0% [52.2, 77.6] |",
    ]


def test_tolerance_header_and_mixed_tolerance_warning(files, tmp_path):
    results = [load_result(p) for p in files]
    header = tolerance_header(results)
    assert (
        "- `align_angle_tol` = 0.0873, `lift_height` = 0.05, `place_pos_tol` = 0.02: mlp on `stand`, dqn on `stand`"
        in header
    )
    assert (
        "- `align_angle_tol` = 0.0349, `lift_height` = 0.05, `place_pos_tol` = 0.01: vla-flow (50 demos) on `frame`"
        in header
    )
    assert "Warning" not in header
    loose = dict(DQN, tolerances={**STAND_TOL, "place_pos_tol": 0.05})
    results.append(load_result(write_result_json(tmp_path / "loose.json", loose)))
    assert "**Warning:** scene `stand` uses different tolerances" in tolerance_header(results)


def test_render_report_sections(files, tmp_path):
    results = [load_result(p) for p in files]
    plots = [tmp_path / "plots" / "stage_success.png"]
    text = render_report(results, tables=(2,), plots=plots, report_dir=tmp_path)
    assert text.startswith("# Evaluation report\n\n## Success criteria")
    assert "[lo, hi] is the 95% confidence interval" in text
    assert "## Table 1" not in text and "| vla-flow (50 demos) | frame |" in text
    assert "![stage_success](plots/stage_success.png)" in text
    assert f"- `{files[0]}`: git 0123456789abcdef0123456789abcdef01234567" in text
    unlabelled = dict(DQN, pickup={"rate": 0.1, "ci": [0.0434, 0.2136]})
    results.append(load_result(write_result_json(tmp_path / "unlabelled.json", unlabelled)))
    assert "level not recorded in every file" in render_report(results)


def test_plots_are_non_empty_pngs(files, tmp_path):
    sweep = []
    for policy, rates in (("vla-flow", (0.3, 0.6, 0.9)), ("mlp", (0.1, 0.3, 0.5))):
        for n_demos, rate in zip((10, 50, 200), rates, strict=False):
            sweep.append(dict(VLA, policy=policy, n_demos=n_demos, pickup=stage(rate, rate - 0.1, rate + 0.08)))
    # Two training seeds at one point are pooled with a bootstrap interval.
    sweep.append(dict(sweep[0], pickup=stage(0.36, 0.24, 0.5)))
    results = [load_result(p) for p in files]
    results += [load_result(write_result_json(tmp_path / f"sweep{i}.json", r)) for i, r in enumerate(sweep)]
    paths = report.write_plots(results, tmp_path / "plots")
    assert [p.name for p in paths] == ["stage_success.png", "demo_sweep.png"]
    for p in paths:
        data = p.read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 5000


def test_bad_json_and_missing_keys_name_file_and_key(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"policy": "mlp",\n "pickup": }')
    with pytest.raises(ResultError, match=re.escape(f"{bad}: not valid JSON (line 2, column 12")):
        load_result(bad)
    with pytest.raises(ResultError, match=re.escape(f"{tmp_path / 'nope.json'}: cannot read result file")):
        load_result(tmp_path / "nope.json")
    no_tol = write_result_json(tmp_path / "no_tol.json", {k: v for k, v in MLP.items() if k != "tolerances"})
    with pytest.raises(ResultError, match=re.escape(f"{no_tol}: missing key 'tolerances'")):
        load_result(no_tol)
    no_place = write_result_json(tmp_path / "no_place.json", {k: v for k, v in MLP.items() if k != "place"})
    result = load_result(no_place)
    assert "| mlp |" in table1([result])  # Table 1 does not need place
    with pytest.raises(ResultError, match=re.escape(f"{no_place}: missing key 'place' (needed for Table 2)")):
        table2([result])
    broken = copy.deepcopy(MLP)
    broken["pickup"]["ci"] = [0.9, 0.1]
    with pytest.raises(ResultError, match=r"'pickup': 'ci' must be \[lo, hi\]"):
        table1([load_result(write_result_json(tmp_path / "broken.json", broken))])
    with pytest.raises(ResultError, match="'overfit' must be true or false"):
        table1([load_result(write_result_json(tmp_path / "o.json", dict(MLP, overfit="yes")))])
    not_object = tmp_path / "list.json"
    not_object.write_text("[1, 2]")
    with pytest.raises(ResultError, match="top level"):
        load_result(not_object)


def test_cli_writes_report_and_plots(files, tmp_path, capsys):
    out = tmp_path / "out" / "report.md"
    assert report.main([*map(str, files), "--out", str(out), "--plots", str(tmp_path / "out")]) == 0
    text = out.read_text()
    assert "| mlp | 72.0% [58.3, 82.5] | 96.0% [86.5, 98.9] | 0.041 | yes |" in text
    assert "![stage_success](stage_success.png)" in text and "![demo_sweep](demo_sweep.png)" in text
    assert (tmp_path / "out" / "demo_sweep.png").stat().st_size > 0
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(SystemExit) as exit_info:
        report.main([str(files[0]), str(bad)])
    assert exit_info.value.code == 2
    assert f"error: {bad}: not valid JSON" in capsys.readouterr().err


def test_cli_module_entry_point(files):
    proc = subprocess.run(
        [sys.executable, "-m", "mjxbench.eval.report", str(files[1]), "--tables", "1"],
        capture_output=True,
        text=True,
        check=True,
        cwd=pathlib.Path(__file__).parents[1],
    )
    assert "| dqn | 10.0% [4.3, 21.4] | — | — | — |" in proc.stdout


# --- provenance: what every result file carries, and how it is written ---------------------


class Mode(enum.Enum):
    JOINT = "joint"


@dataclasses.dataclass(frozen=True)
class Inner:
    friction: tuple = (0.8, 1.2)
    mass: object = dataclasses.field(default_factory=lambda: np.float32(0.5))


@dataclasses.dataclass(frozen=True)
class Config:
    inner: Inner = Inner()
    mode: Mode = Mode.JOINT
    out: pathlib.Path = pathlib.Path("runs/x")
    offsets: object = dataclasses.field(default_factory=lambda: np.array([1, 2]))
    scale: object = dataclasses.field(default_factory=lambda: jnp.float32(2.0))
    bad: float = float("nan")


def test_provenance_fields_present_and_json_serialisable():
    out = provenance(Config())
    assert set(out) == {"config", "git_rev", "versions", "platform", "created"}
    assert out["config"] == {
        "inner": {"friction": [0.8, 1.2], "mass": 0.5},
        "mode": "joint",
        "out": "runs/x",
        "offsets": [1, 2],
        "scale": 2.0,
        "bad": None,  # strict JSON has no NaN
    }
    assert out["git_rev"] == "unknown" or re.fullmatch(r"[0-9a-f]{40}(-dirty)?", out["git_rev"])
    assert set(out["versions"]) == {"python", *VERSIONED_DISTRIBUTIONS}
    assert out["versions"]["jax"] == jax.__version__
    assert out["platform"]["backend"] == jax.default_backend()
    assert out["platform"]["device_kind"] == jax.devices()[0].device_kind
    assert {"device_count", "system", "machine"} <= set(out["platform"])
    if pathlib.Path("/proc/cpuinfo").is_file():  # the ISA XLA:CPU compiled for decides bit-level results
        assert out["platform"]["cpu_isa"] in {"AVX512", "AVX2", "AVX", "SSE4_2", None}
        assert "cpu" in out["platform"]
    assert os.uname().nodename not in json.dumps(out)
    assert datetime.datetime.fromisoformat(out["created"]).utcoffset() == datetime.timedelta(0)
    assert json.loads(json.dumps(out, allow_nan=False)) == out


def test_provenance_rejects_non_config():
    with pytest.raises(TypeError, match="not its class"):
        provenance(Config)
    with pytest.raises(TypeError, match="dataclass instance or a mapping"):
        provenance(3)


def test_to_json_safe_names_where_the_bad_value_is():
    with pytest.raises(TypeError, match=r"payload\['env'\]\['fn'\]: cannot store type function"):
        to_json_safe({"env": {"fn": lambda x: x}})
    with pytest.raises(TypeError, match="JSON keys must be strings"):
        to_json_safe({(1, 2): 3})
    assert to_json_safe({"s": {3, 1, 2}, 1: np.bool_(True), "a": jnp.arange(2)}) == {
        "s": [1, 2, 3],
        "1": True,
        "a": [0, 1],
    }


@pytest.fixture(scope="module")
def git_repo(tmp_path_factory):
    if shutil.which("git") is None:
        pytest.skip("git not installed")
    repo = tmp_path_factory.mktemp("repo")

    def git(*args):
        cmd = ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args]
        return subprocess.run(cmd, cwd=repo, check=True, capture_output=True, text=True).stdout.strip()

    git("init", "-q")
    (repo / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-q", "-m", "init")
    return repo, git("rev-parse", "HEAD")


def test_git_revision_clean_dirty_and_outside_a_checkout(git_repo, tmp_path):
    repo, head = git_repo
    assert git_revision(repo) == head
    (repo / "a.py").write_text("x = 2\n")
    assert git_revision(repo) == head + "-dirty"
    (repo / "a.py").write_text("x = 1\n")
    (repo / "new.py").write_text("")  # untracked source also makes the tree dirty
    assert git_revision(repo) == head + "-dirty"
    (repo / "new.py").unlink()
    assert git_revision(repo) == head
    assert git_revision(tmp_path / "does-not-exist") == "unknown"
    assert git_revision(tmp_path) == "unknown"  # pytest's tmp dir is in no checkout


def test_write_result_json_atomic_sorted_and_creates_dirs(tmp_path):
    path = tmp_path / "a" / "b" / "result.json"
    assert write_result_json(path, {"z": 1, "a": {"y": np.float64(0.5), "b": (1, 2)}}) == path
    text = path.read_text()
    assert json.loads(text) == {"a": {"b": [1, 2], "y": 0.5}, "z": 1}
    assert text.index('"a"') < text.index('"z"') and text.index('"b"') < text.index('"y"')
    assert text.endswith("\n") and path.stat().st_mode & 0o777 == 0o644
    assert [p.name for p in path.parent.iterdir()] == ["result.json"]


def test_write_result_json_failure_keeps_old_file_and_leaves_no_temp(tmp_path):
    path = tmp_path / "result.json"
    write_result_json(path, {"ok": True})
    with pytest.raises(TypeError, match=r"payload\['ok'\]: cannot store type object"):
        write_result_json(path, {"ok": object()})
    assert json.loads(path.read_text()) == {"ok": True}
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]
    with pytest.raises(TypeError, match="payload must be a dict"):
        write_result_json(path, [1, 2])
    (tmp_path / "taken").mkdir()  # os.replace onto a directory fails after the temp file exists
    with pytest.raises(OSError):
        write_result_json(tmp_path / "taken", {"ok": True})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json", "taken"]


def test_format_rate_is_percent_with_interval():
    from mjxbench.eval.report import format_rate

    assert format_rate({"rate": 0.72, "ci": [0.583, 0.826]}) == "72% [58, 83]"
    assert format_rate({"rate": 0.0, "ci": [0.0, 0.0714]}) == "0% [0, 7]"


RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results"


def test_committed_results_readme_matches_its_json_files():
    """results/README.md's tables are exactly what the report makes of the committed JSONs."""
    assert report.regenerate_readme(RESULTS, check=True), (
        f"{RESULTS / 'README.md'} is stale: run python -m mjxbench.eval.report results/")


def test_results_directory_regeneration_and_check(files, tmp_path, capsys):
    (tmp_path / "table1").mkdir()
    shutil.copy(files[0], tmp_path / "table1" / "desk_mlp.json")
    with pytest.raises(SystemExit) as stale:
        report.main([str(tmp_path), "--check"])  # no README.md yet: stale
    assert stale.value.code == 1
    assert report.main([str(tmp_path)]) == 0
    text = (tmp_path / "README.md").read_text()
    assert report.BEGIN in text and "MLP (paper, 100 demos) | — | 100% | 0.020 | yes" in text
    assert "(no results in" in text  # Table 2's slot, empty until its JSONs land
    (tmp_path / "README.md").write_text(text.replace(report.END, report.END + "\nprose kept\n"))
    assert report.main([str(tmp_path), "--check"]) == 0
    assert "prose kept" in (tmp_path / "README.md").read_text()
