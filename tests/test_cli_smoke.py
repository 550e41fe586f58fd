"""The evaluation CLI end to end: the scripted expert, every policy shipped in checkpoints/, and a
tiny policy trained by the real trainer CLI (interrupted by SIGTERM, resumed) evaluated from its
artifact.

Shipped policies live in checkpoints/<scene>_<family>/: the artifact (artifact.json, params.npz)
and expected.json, the rates it must reproduce on a few test placements:

    {"rollouts": 4, "seed": 0, "max_steps": null, "perturbation": "paper",
     "pickup": [lo, hi], "place": [lo, hi], "align": [lo, hi]}

(intervals recorded when the policy was trained, e.g. the 95% interval over 50 test placements).
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mjxbench.commands import evaluate

ROOT = Path(__file__).resolve().parents[1]

REQUIRED = {"scene", "policy", "n_rollouts", "seed", "stream", "pickup", "place", "align", "episode_length",
            "peak_force", "config", "git_rev", "versions", "tolerances"}
STAGES = ("pickup", "place", "align")
CHECKPOINTS = ROOT / "checkpoints"


def test_expert_smoke_evaluation_writes_the_result_schema(tmp_path, capsys):
    out = tmp_path / "expert.json"
    evaluate.main(evaluate.Args(scene="desk", policy="expert", eval_rollouts=2, eval_max_steps=100, out=out))
    result = json.loads(out.read_text())
    assert REQUIRED <= set(result)
    assert result["stream"] == {"purpose": "test", "seed": 0}
    assert result["pickup"]["rate"] == 1.0 and result["align"]["rate"] == 1.0
    assert len(result["pickup"]["ci"]) == 2 and result["config"]["eval_rollouts"] == 2
    assert "| pickup | 100.0% |" in capsys.readouterr().out


def test_learned_policy_without_checkpoint_is_refused():
    with pytest.raises(ValueError, match="needs --checkpoint PATH.*train_dqn.py"):
        evaluate.main(evaluate.Args(policy="dqn"))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate.main(evaluate.Args(policy="flow", checkpoint=Path("/nonexistent/ckpt")))
    with pytest.raises(FileNotFoundError, match="policy 'ppo' does not exist; choose one of .*'expert'.* or an artifact"):
        evaluate.main(evaluate.Args(policy="ppo"))
    with pytest.raises(ValueError, match="built in and takes no --checkpoint"):
        evaluate.main(evaluate.Args(policy="expert", checkpoint=Path("runs/x")))


SHIPPED = sorted(p for p in CHECKPOINTS.glob("*") if p.is_dir()) if CHECKPOINTS.is_dir() else []


@pytest.mark.parametrize("shipped", SHIPPED or [None], ids=[p.name for p in SHIPPED] or ["none-shipped"])
def test_shipped_policies_reproduce_their_rates(shipped):
    if shipped is None:
        if CHECKPOINTS.is_dir():
            pytest.fail(f"{CHECKPOINTS} exists but holds no policy directory (<scene>_<family>/ with artifact.json "
                        "and expected.json)")
        pytest.skip(f"no policies shipped yet: {CHECKPOINTS} does not exist")
    expected_file = shipped / "expected.json"
    assert (shipped / "artifact.json").is_file(), f"{shipped} holds no artifact.json"
    assert expected_file.is_file(), f"{shipped} has no expected.json to check it against"
    expected = json.loads(expected_file.read_text())
    result = evaluate.main(evaluate.Args(policy=str(shipped), eval_rollouts=expected["rollouts"], eval_seed=expected["seed"],
                                         eval_max_steps=expected.get("max_steps"),
                                         perturbation=expected.get("perturbation", "paper")))
    assert result["stream"] == {"purpose": "test", "seed": expected["seed"]}
    outside = {s: (result[s]["rate"], expected[s]) for s in STAGES
               if not expected[s][0] <= result[s]["rate"] <= expected[s][1]}
    assert not outside, f"{shipped.name}: rates outside the recorded intervals {outside}"


def _trainer(args, **popen):
    env = {**os.environ, "PYTHONPATH": str(ROOT),
           "JAX_COMPILATION_CACHE_DIR": os.environ.get("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/mjxbench/jax")),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1"}
    return subprocess.Popen([sys.executable, str(ROOT / "experiments" / "train_mlp.py"), *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


@pytest.mark.slow  # two trainer processes (collect, fit, evaluate) and two evaluations
def test_tiny_trained_policy_survives_sigterm_and_evaluates_from_its_artifact(tmp_path):
    out = tmp_path / "run"
    args = ["--out", str(out), "--n-demos", "2", "--episode-steps", "100", "--eval-rollouts", "2", "--fixed-rollouts", "1",
            "--bc.hidden", "32", "32", "--bc.fit.steps", "4000", "--bc.fit.steps-per-chunk", "20", "--checkpoint-every", "5"]
    proc = _trainer(args)
    deadline = time.monotonic() + 900
    while not any(p.name.isdigit() for p in (out / "checkpoints").glob("*")) and proc.poll() is None:
        assert time.monotonic() < deadline, "the trainer wrote no checkpoint in 15 minutes"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "SIGTERM: stopped after" in err and "--resume" in err, err[-2000:]
    stopped_at = max(int(p.name) for p in (out / "checkpoints").glob("*") if p.name.isdigit())
    assert 0 < stopped_at < 200

    resumed = _trainer([*args, "--resume"])
    stdout, err = resumed.communicate(timeout=1800)
    assert resumed.returncode == 0, err[-2000:]
    artifact_dir = out / "artifact"
    assert f"policy artifact: {artifact_dir}" in stdout
    trained = json.loads((out / "result.json").read_text())
    assert len(trained["history"]) == 200 and trained["artifact"] == str(artifact_dir)

    # The artifact reproduces the trainer's own test numbers (same placements, same steps).
    recorded = json.loads((artifact_dir / "artifact.json").read_text())["extra"]["test"]
    result = evaluate.main(evaluate.Args(policy=str(artifact_dir), eval_rollouts=2, eval_max_steps=100))
    assert result["policy"] == "mlp" and result["artifact"]["path"] == str(artifact_dir)
    assert {s: result[s]["rate"] for s in STAGES} == {s: recorded[s] for s in STAGES}
    # --policy NAME --checkpoint: the run's training checkpoint exported on the fly gives the same.
    again = evaluate.main(evaluate.Args(policy="mlp", checkpoint=out / "checkpoints", eval_rollouts=2, eval_max_steps=100))
    assert again["per_rollout"] == result["per_rollout"]
