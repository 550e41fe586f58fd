"""Smoke runs of the evaluation CLI: the scripted expert and every checkpoint shipped in checkpoints/."""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import evaluate  # noqa: E402

REQUIRED = {"scene", "policy", "n_rollouts", "seed", "pickup", "place", "align", "episode_length", "peak_force",
            "config", "git_rev", "versions", "tolerances"}


def test_expert_smoke_evaluation_writes_the_result_schema(tmp_path, capsys):
    out = tmp_path / "expert.json"
    evaluate.main(evaluate.Args(scene="desk", policy="expert", rollouts=2, max_steps=100, out=out))
    result = json.loads(out.read_text())
    assert REQUIRED <= set(result)
    assert result["pickup"]["rate"] == 1.0 and result["align"]["rate"] == 1.0
    assert len(result["pickup"]["ci"]) == 2 and result["config"]["rollouts"] == 2
    assert "| pickup | 100.0% |" in capsys.readouterr().out


def test_learned_policy_without_checkpoint_is_refused():
    with pytest.raises(ValueError, match="needs --checkpoint PATH.*train_dqn.py"):
        evaluate.main(evaluate.Args(policy="dqn"))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate.main(evaluate.Args(policy="flow", checkpoint=Path("/nonexistent/ckpt")))
    with pytest.raises(SystemExit, match="unknown policy 'ppo'"):
        evaluate.main(evaluate.Args(policy="ppo"))


SHIPPED = sorted(p for p in (ROOT / "checkpoints").glob("*/*") if p.is_dir())


@pytest.mark.parametrize("checkpoint", SHIPPED, ids=[f"{p.parent.name}/{p.name}" for p in SHIPPED])
def test_shipped_checkpoints_evaluate(checkpoint, tmp_path):
    """checkpoints/<policy>/<scene>[_...]/ holds a checkpoint the project's own trainers wrote."""
    policy, scene = checkpoint.parent.name, checkpoint.name.split("_")[0]
    result = evaluate.main(evaluate.Args(scene=scene, policy=policy, checkpoint=checkpoint, rollouts=2, max_steps=60))
    assert result["n_rollouts"] == 2 and 0.0 <= result["pickup"]["rate"] <= 1.0
