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
