"""experiments/ship_policy.py: the expected.json a shipped policy is checked against is computed from
the first test rollouts of its evaluation, and it can fail."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import ship_policy  # noqa: E402


def _result(pickup, place, align):
    return {"seed": 0, "max_steps": 140, "config": {"perturbation": "paper"},
            "per_rollout": {"pickup": pickup, "place": place, "align": align}}


def test_expected_rates_cover_the_replayed_rollouts_and_exclude_a_collapse():
    expected = ship_policy.expected_rates(_result([1, 1, 1, 1, 0, 0], [1, 1, 0, 0, 1, 1], [0] * 6), 4)
    assert (expected["rollouts"], expected["seed"], expected["max_steps"]) == (4, 0, 140)
    assert expected["perturbation"] == "paper"
    assert [expected[f"{s}_observed"] for s in ship_policy.STAGES] == [1.0, 0.5, 0.0]
    for stage in ship_policy.STAGES:
        lo, hi = expected[stage]
        assert lo <= expected[f"{stage}_observed"] <= hi
    # 4 of 4 tolerates one flipped rollout, not two; 0 of 4 tolerates one success, not two.
    assert expected["pickup"][0] <= 0.75 and expected["pickup"][0] > 0.5
    assert expected["align"][1] >= 0.25 and expected["align"][1] < 0.5


def test_too_few_rollouts_are_refused():
    with pytest.raises(ValueError, match="fewer than --ci-rollouts 4"):
        ship_policy.expected_rates(_result([1, 1], [1, 1], [1, 1]), 4)
