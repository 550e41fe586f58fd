"""The sample-efficiency sweep's label learner on constructed demonstrations (its rows, targets and
normalisers per count; more demonstrations, a better fit), and reusing an earlier sweep's curves."""

import dataclasses

import jax
import numpy as np
import pytest

from mjxbench.agents.mlp_bc import LABEL_MLP, FitConfig, regression_rows
from mjxbench.bench import sweep
from mjxbench.learn.demos import DemoSteps
from mjxbench.provenance import to_json_safe

EPISODES, LENGTH, JOINTS = 24, 6, 7


def _store(seed: int = 0) -> DemoSteps:
    """Episodes of LENGTH rows in order, whose label motion is a fixed linear map of the observation
    and whose joint motion is not (a learner regressing dq would not fit the label)."""
    rows = EPISODES * LENGTH
    steps = DemoSteps.synthetic(JOINTS, rows, EPISODES, seed)
    rng = np.random.default_rng(seed + 1)
    w = np.zeros((steps.obs.shape[1], 6), np.float32)
    w[:4] = rng.normal(size=(4, 6)) / 2  # on 4 of the observation's columns
    label = np.concatenate([steps.obs @ w, np.ones((rows, 1), np.float32)], 1)
    return steps._replace(episode=np.repeat(np.arange(EPISODES), LENGTH).astype(np.int32),
                          terminal=np.arange(rows) % LENGTH == LENGTH - 1, label=label,
                          suction=(np.arange(rows) % LENGTH >= LENGTH // 2).astype(np.float32))


def _config(**kw) -> sweep.SweepConfig:
    fit = FitConfig(learning_rate=3e-3, batch_size=64, steps=600, steps_per_chunk=600)
    return sweep.SweepConfig(counts=(1, 20), seeds=2, label=dataclasses.replace(LABEL_MLP, hidden=(64,), fit=fit), **kw)


def test_the_label_learner_regresses_every_steps_stored_label():
    steps = _store()
    rows, motion = regression_rows(steps, "label")
    assert len(rows.obs) == len(steps.obs)  # the terminal rows too: their labels are often the release
    np.testing.assert_array_equal(motion, steps.label[:, :6])
    rows, motion = regression_rows(steps, "motion")
    assert len(rows.obs) == EPISODES * (LENGTH - 1)  # the joint motion needs a next observation
    np.testing.assert_array_equal(motion, rows.dq)


def test_label_learner_fits_each_count_on_its_own_labels_and_more_demos_fit_better():
    steps, config = _store(), _config()
    params, model = sweep.train_mlp(steps, config.label, config)
    assert params.dq_norm.center.shape == (2, 2, 6)  # (counts, seeds, label motion)
    held_out = steps.episode >= max(config.counts)
    errors = []
    for i, count in enumerate(config.counts):
        mine = steps.episode < count
        # Each count's normalisers come from its own demonstrations' labels, terminal rows included.
        np.testing.assert_allclose(params.dq_norm.center[i, 0], steps.label[mine, :6].mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(params.obs_norm.center[i, 1], steps.obs[mine].mean(0), rtol=1e-5, atol=1e-6)
        per_seed = []
        for s in range(config.seeds):
            p = jax.tree_util.tree_map(lambda a, i=i, s=s: a[i, s], params)
            out = np.asarray(model.apply(p.net, p.obs_norm.normalize(steps.obs[held_out])))
            per_seed.append(np.abs(np.asarray(p.dq_norm.unnormalize(out[:, :6])) - steps.label[held_out, :6]).mean())
        errors.append(float(np.mean(per_seed)))
    # One demonstration (6 rows) cannot tell the 4 columns the label reads from the other 24; 20
    # (120 rows) can: the held-out label error falls, and below that of predicting the mean label.
    baseline = np.abs(steps.label[held_out, :6] - steps.label[~held_out, :6].mean(0)).mean()
    assert errors[1] < 0.5 * errors[0] and errors[1] < 0.5 * baseline


def test_sweep_config_keeps_each_mlp_learner_on_its_target():
    with pytest.raises(ValueError, match="label"):
        sweep.SweepConfig(label=dataclasses.replace(LABEL_MLP, target="motion"))
    with pytest.raises(ValueError, match="unknown"):
        sweep.SweepConfig(learners=("mlp_ee",))
    assert sweep.LEARNERS["mlp_label"].action_space == "ee_delta" and sweep.SweepConfig().label == LABEL_MLP


def _previous(config: sweep.SweepConfig, sha: str = "abc") -> dict:
    return {"config": to_json_safe(dataclasses.asdict(config)), "episode_steps": 150, "git_rev": "r0", "created": "t0",
            "learners": {name: {"learner": name, "curve": [], "demos": {"sha256": sha}} for name in config.learners}}


def test_reusable_keeps_a_learner_only_with_its_settings_and_store():
    config = sweep.SweepConfig()
    previous = _previous(dataclasses.replace(config, learners=("mlp", "dqn")))
    kept = sweep.reusable(previous, "dqn", config, {"sha256": "abc"}, 150)
    assert kept["reused_from"] == {"git_rev": "r0", "created": "t0"} and kept["learner"] == "dqn"
    assert sweep.reusable(previous, "mlp_label", config, {"sha256": "abc"}, 150) is None  # not in it
    assert sweep.reusable(previous, "dqn", config, {"sha256": "other"}, 150) is None  # another store
    assert sweep.reusable(previous, "dqn", config, {"sha256": "abc"}, 250) is None  # another episode length
    assert sweep.reusable(previous, "dqn", dataclasses.replace(config, seeds=2), {"sha256": "abc"}, 150) is None
    other = dataclasses.replace(config, bc=dataclasses.replace(config.bc, fit=FitConfig(steps=10, steps_per_chunk=10)))
    assert sweep.reusable(previous, "mlp", other, {"sha256": "abc"}, 150) is None  # its own config changed
    assert sweep.reusable(previous, "dqn", other, {"sha256": "abc"}, 150) is not None  # another learner's did
    # A field the earlier result predates counts as its default, and only then.
    del previous["config"]["bc"]["release_weight"]
    assert sweep.reusable(previous, "mlp", config, {"sha256": "abc"}, 150) is not None
    heavier = dataclasses.replace(config, bc=dataclasses.replace(config.bc, release_weight=3.0))
    assert sweep.reusable(previous, "mlp", heavier, {"sha256": "abc"}, 150) is None
    # Results before per-learner stores recorded the joint_delta store once for the file.
    legacy = {**previous, "demos": {"sha256": "abc"},
              "learners": {k: {kk: vv for kk, vv in v.items() if kk != "demos"} for k, v in previous["learners"].items()}}
    assert sweep.reusable(legacy, "dqn", config, {"sha256": "abc"}, 150)["demos"] == {"sha256": "abc"}
