"""The VLA heads' robustness rows (mjxbench.bench.robustness_vla) on a tiny batch of the shipped desk head."""

import pathlib

import jax
import numpy as np
import pytest

from mjxbench.bench import robustness_vla
from mjxbench.bench.robustness import RobustnessConfig, policy_env
from mjxbench.envs.placements import placement_keys

CHECKPOINTS = pathlib.Path(__file__).resolve().parents[1] / "checkpoints"
HEAD = CHECKPOINTS / "desk_pi0"
CONFIG = RobustnessConfig(magnitudes=(0.0, 2.0), eval_rollouts=2)


@pytest.fixture(scope="module")
def result():
    return robustness_vla.curve(HEAD, CONFIG)


def test_curve_has_a_wilson_block_per_magnitude(result):
    assert result["policy"] == "pi0" and result["scene"] == "desk"
    assert result["magnitudes"] == [0.0, 2.0] and result["eval_rollouts"] == 2
    for stage in ("pickup", "place", "align"):
        assert [b["n"] for b in result[stage]] == [2, 2]
        for block, outcomes in zip(result[stage], result["per_rollout"][stage], strict=True):
            assert block["successes"] == sum(outcomes)
            assert block["ci"][0] <= block["rate"] <= block["ci"][1]
    # A rollout that aligned placed, and one that placed picked up (latched stages).
    for m in range(2):
        pick, place, align = (np.asarray(result["per_rollout"][s][m]) for s in ("pickup", "place", "align"))
        assert np.all(place <= pick) and np.all(align <= place)
    assert len(result["timing"]["magnitude_seconds"]) == 2


def test_magnitude_changes_the_placements_the_head_sees():
    _, env = policy_env(HEAD, CONFIG)
    keys = placement_keys("test", CONFIG.seed, np.arange(2))
    reset = jax.jit(jax.vmap(env.reset))
    fixed, wide = (reset(keys, np.full(2, m, np.float32)) for m in (0.0, 2.0))
    # Magnitude 0 is the one unperturbed placement whatever the key; 2 moves it, per key.
    np.testing.assert_array_equal(fixed.data.qpos[0], fixed.data.qpos[1])
    assert np.all(np.abs(wide.data.qpos - fixed.data.qpos).max(axis=1) > 1e-3)
    assert np.abs(wide.data.qpos[0] - wide.data.qpos[1]).max() > 1e-3
    # ... and the head's cameras see the moved panel.
    view = "images/agent"
    assert np.abs(np.asarray(wide.obs[view], np.float32) - np.asarray(fixed.obs[view], np.float32)).max() > 0


def test_heads_refuse_a_missing_or_non_vla_policy():
    with pytest.raises(FileNotFoundError, match="desk_pi0"):
        robustness_vla.heads(CHECKPOINTS, ("desk_pi9",))
    with pytest.raises(ValueError, match="not a VLA head"):
        robustness_vla.heads(CHECKPOINTS, ("desk_mlp",))
    assert robustness_vla.heads(CHECKPOINTS, ("desk_pi0", "ground_pi05"), scenes=("desk",)) == {"desk_pi0": HEAD}


def test_rerun_rows_refuses_what_is_not_a_shipped_rl_policy():
    from mjxbench.bench import robustness

    committed = pathlib.Path(__file__).resolve().parents[1] / "results" / "robustness"
    for row in ("desk_pi0", "desk_dqn_noise_on", "ground_mlp9"):  # a VLA head, an ablation arm, not shipped
        with pytest.raises(ValueError, match=rf"--rows \['{row}'\] are not shipped RL policies"):
            robustness.rerun_rows(robustness.RowsArgs(rows=(row,), out=committed, policies=CHECKPOINTS))


def test_rerun_rows_source_takes_the_ablation_arms_from_another_stage_output(tmp_path):
    """--source: the arms' rows and training records replace the committed ones, the other rows stay."""
    import json
    import shutil

    from mjxbench.bench import robustness

    committed = pathlib.Path(__file__).resolve().parents[1] / "results" / "robustness"
    out, source = tmp_path / "out", tmp_path / "source"
    shutil.copytree(committed, out)
    source.mkdir()
    summary = json.loads((committed / "robustness.json").read_text())
    arms = ("desk_dqn_noise_off", "desk_dqn_noise_on")
    # A stage output holding only the arms, as benchmark.py --stage robustness with no shipped policy writes it.
    ablation = {n: {**summary["ablation"][n], "train_seconds": 1.5} for n in arms}
    (source / "robustness.json").write_text(json.dumps({**summary, "policies": list(arms), "ablation": ablation}))
    for name in arms:
        row = json.loads((committed / f"{name}.json").read_text())
        row["place"][2] = {**row["place"][2], "rate": 0.5, "successes": 25}  # the 1x cell, changed
        (source / f"{name}.json").write_text(json.dumps(row))
    others = {p.name: p.read_bytes() for p in out.glob("*.json") if p.stem not in (*arms, "robustness")}

    robustness.rerun_rows(robustness.RowsArgs(rows=arms, out=out, policies=CHECKPOINTS, source=source))
    merged = json.loads((out / "robustness.json").read_text())
    assert merged["policies"] == summary["policies"] and merged["config"] == summary["config"]
    assert {n: merged["ablation"][n]["train_seconds"] for n in arms} == dict.fromkeys(arms, 1.5)
    assert set(merged["rows_from"]) == set(arms)
    for name in arms:
        assert json.loads((out / f"{name}.json").read_text())["place"][2]["successes"] == 25
        assert [line for line in (out / "robustness.md").read_text().splitlines() if line.startswith(f"| {name} |")][0] \
            .split(" | ")[3] == f"{json.loads((committed / f'{name}.json').read_text())['pickup'][2]['rate'] * 100:.0f} / 50"
    assert {p.name: p.read_bytes() for p in out.glob("*.json") if p.stem not in (*arms, "robustness")} == others
    # Rows of another protocol (here: another seed) would not compare with the table's.
    (source / "robustness.json").write_text(json.dumps({**summary, "config": {**summary["config"], "seed": 1}}))
    with pytest.raises(ValueError, match="would not compare"):
        robustness.rerun_rows(robustness.RowsArgs(rows=arms, out=out, policies=CHECKPOINTS, source=source))


def test_re_evaluating_one_head_keeps_the_other_vla_rows_as_vla_rows(tmp_path):
    """add_rows with one head's new curve: the table's other heads stay VLA rows (listed, last, described)."""
    import json
    import shutil

    committed = pathlib.Path(__file__).resolve().parents[1] / "results" / "robustness"
    out = tmp_path / "out"
    shutil.copytree(committed, out)
    before = json.loads((committed / "robustness.json").read_text())
    heads = before["vla"]["policies"]
    assert len(heads) >= 2, "the committed table should hold several VLA heads"
    new_name = heads[0]
    new = json.loads((committed / f"{new_name}.json").read_text())

    robustness_vla.add_rows(out, {new_name: new}, {"evaluated": [new_name]})
    after = json.loads((out / "robustness.json").read_text())
    assert after["vla"]["policies"] == sorted(heads) and after["vla"]["evaluated"] == [new_name]
    assert after["policies"] == before["policies"]
    lines = [line for line in (out / "robustness.md").read_text().splitlines() if line.startswith("| ")]
    assert {line.split(" | ")[0][2:] for line in lines[-len(heads):]} == set(heads)  # the VLA heads come last
    assert all(name in (out / "robustness.md").read_text().split("VLA rows (")[1].split(";")[0] for name in heads)
