"""mjxbench.policies.reference: a shipped policy's expected.json is the hull of its test-placement
interval and the interval of the CI replay recorded at shipping, and the check it makes can fail."""

import json
import shutil
from pathlib import Path

import pytest

from mjxbench.eval.stats import rate_with_ci
from mjxbench.policies import reference

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "checkpoints" / "desk_mlp"


def _result(n, seed=0, **successes):
    """An evaluator result: `successes[stage]` of n rollouts, on the test stream."""
    blocks = {s: rate_with_ci([1] * successes[s] + [0] * (n - successes[s])) for s in reference.STAGES}
    return {"seed": seed, "max_steps": 150, "stream": {"purpose": "test", "seed": seed}, "n_rollouts": n,
            "config": {"perturbation": "paper"}, "n_demos": 100, **blocks}


def test_hull_covers_replay_and_test_interval_and_excludes_a_collapse():
    test = _result(50, pickup=49, place=9, align=0)
    config = reference.replay_config(test, 4)
    assert (config["rollouts"], config["seed"], config["max_steps"], config["perturbation"]) == (4, 0, 150, "paper")
    expected = reference.hull(config, _result(4, pickup=4, place=2, align=1), test)
    for stage, replayed in (("pickup", 1.0), ("place", 0.5), ("align", 0.25)):
        lo, hi = expected[stage]
        assert lo <= replayed <= hi and lo <= test[stage]["rate"] <= hi
        assert lo <= min(test[stage]["ci"][0], expected[f"{stage}_measured"]["replay"]["ci"][0])
        assert expected[f"{stage}_measured"]["test"] == test[stage]
    # 4 of 4 at shipping tolerates one flipped rollout, not two.
    assert not reference.outside(_result(4, pickup=3, place=2, align=1), expected)
    assert set(reference.outside(_result(4, pickup=2, place=2, align=1), expected)) == {"pickup"}
    # Align: 0/50 on the test placements but 1/4 in the replay; 3 of 4 is out.
    assert set(reference.outside(_result(4, pickup=4, place=2, align=3), expected)) == {"align"}
    assert expected["n_demos"] == 100 and set(reference.REPLAY_KEYS) <= set(expected)


def test_ship_refuses_a_result_off_the_test_stream_and_an_oversized_artifact(tmp_path):
    off = dict(_result(50, pickup=50, place=0, align=0), stream={"purpose": "validation", "seed": 0})
    with pytest.raises(ValueError, match="not scored on the test stream"):
        reference.ship(SHIPPED, tmp_path / "ckpt", off)
    big = shutil.copytree(SHIPPED, tmp_path / "big")
    (big / "padding.bin").write_bytes(bytes(reference.MAX_BYTES))
    with pytest.raises(ValueError, match=r"MiB, over 8 MiB: train a smaller network"):
        reference.ship(big, tmp_path / "ckpt", _result(50, pickup=50, place=0, align=0))
    with pytest.raises(FileNotFoundError, match="has no expected.json: ship it with"):
        reference.expected(tmp_path / "ckpt")


def test_readme_lists_each_shipped_policy_and_keeps_the_notes_below(tmp_path):
    dest = shutil.copytree(SHIPPED, tmp_path / "desk_mlp")
    test = _result(50, pickup=49, place=9, align=9)
    expected = reference.hull(reference.replay_config(test, 4), _result(4, pickup=4, place=0, align=0), test)
    (dest / reference.EXPECTED).write_text(json.dumps(expected))
    (tmp_path / "README.md").write_text("old list\n" + reference.README_END + "## Notes\nkept\n")
    text = reference.write_readme(tmp_path).read_text()
    assert "| `desk_mlp` | desk | joint_delta | 100 | 50 | 98% [90, 100] | 18% [10, 31] | 18% [10, 31] | 4/0/0 of 4 |" in text
    assert text.endswith(reference.README_END + "## Notes\nkept\n") and "old list" not in text
    (dest / reference.EXPECTED).write_text(json.dumps({"rollouts": 4, "pickup": [0.5, 1.0], "pickup_observed": 1.0}))
    with pytest.raises(ValueError, match="desk_mlp/expected.json was not written by reference.ship.*ship_policy.py"):
        reference.write_readme(tmp_path)


def test_ship_names_its_destination_and_never_replaces_the_scene_reference_under_another_name(tmp_path, monkeypatch):
    # The replay itself is what tests/test_cli_smoke.py checks; here only where ship puts things.
    monkeypatch.setattr(reference, "replay", lambda path, config: _result(4, pickup=4, place=0, align=0))
    root = tmp_path / "ckpt"
    reference_copy = shutil.copytree(SHIPPED, root / "desk_mlp")
    before = {p.name: p.read_bytes() for p in reference_copy.iterdir()}
    test = _result(50, pickup=49, place=9, align=9)
    dest = reference.ship(SHIPPED, root, test, name="pretrained_mlp")
    assert dest == root / "pretrained_mlp" and (dest / reference.EXPECTED).is_file()
    assert {p.name: p.read_bytes() for p in reference_copy.iterdir()} == before
    assert "| `pretrained_mlp` | desk | joint_delta |" in (root / "README.md").read_text()
    assert reference.ship(SHIPPED, tmp_path / "fresh", test) == tmp_path / "fresh" / "desk_mlp"  # the default name
    # Re-recording a shipped policy keeps its directory, whatever its scene and family.
    assert reference.ship(dest, root, test) == dest
    assert {p.name: p.read_bytes() for p in reference_copy.iterdir()} == before
    for bad in ("", "../desk_mlp", "a/b", "."):
        with pytest.raises(ValueError, match="is not a directory name under"):
            reference.ship(SHIPPED, root, test, name=bad)
