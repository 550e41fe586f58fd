"""Pretraining plumbing: corpus frames put back to back; a shipped head artifact restores for fine-tuning."""

import dataclasses
import pathlib
import runpy

import jax
import numpy as np
import pytest

from mjxbench.learn.normalize import Normalizer
from mjxbench.learn.state import CheckpointError
from mjxbench.vla import data as vdata
from mjxbench.vla.policy import export_artifact, restore_policy, save_policy
from mjxbench.vla.pretrain import concat_frames
from mjxbench.vla.variants import make_policy_params, make_variant

TINY = dict(state_dim=vdata.STATE_DIM, width=32, depth=1, num_heads=2, mlp_dim=64, horizon=8, num_steps=4)


def _frames(lengths, offset):
    n = sum(lengths)
    rows = np.arange(n, dtype=np.float32)[:, None] + offset
    return vdata.Frames(
        agent_image=np.repeat(rows, 4, 1), wrist_image=np.repeat(rows, 4, 1), instruction=np.repeat(rows, 3, 1),
        state=np.repeat(rows, vdata.STATE_DIM, 1), action=np.repeat(rows, 7, 1), prev_action=np.repeat(rows, 7, 1),
        phase=np.arange(n, dtype=np.int32) % 5, lengths=tuple(lengths),
    )


def test_concat_frames_keeps_episodes_in_order():
    a, b = _frames((3, 2), 0.0), _frames((4,), 100.0)
    both = concat_frames([a, b])
    assert both.lengths == (3, 2, 4) and len(both) == 9 and both.n_episodes == 3
    for f in dataclasses.fields(vdata.Frames):
        if f.name != "lengths":
            np.testing.assert_array_equal(getattr(both, f.name), np.concatenate([getattr(a, f.name), getattr(b, f.name)]))
    np.testing.assert_array_equal(both.select([2]).state, b.state)
    with pytest.raises(ValueError, match="at least one"):
        concat_frames([])


def test_a_head_artifact_restores_as_a_fine_tuning_base(tmp_path):
    variant = make_variant("pi05", **TINY)
    norms = (Normalizer(center=np.full(vdata.STATE_DIM, 0.5, np.float32), scale=np.full(vdata.STATE_DIM, 1.5, np.float32)),
             Normalizer(center=np.zeros(7, np.float32), scale=np.ones(7, np.float32)))
    head = make_policy_params(variant, variant.init(jax.random.PRNGKey(1)), *norms)
    meta = {"scene": "desk", "image_size": 32, "wrist_size": 32, "backbone": "efficientnet_lite0",
            "replan_every": 4, "pretrained_on": "generated task corpus"}
    save_policy(tmp_path / "policy", 10, variant, head, meta)
    path = export_artifact(tmp_path / "policy", tmp_path / "pretrained_pi05")
    restored, got, got_meta = restore_policy(path, expect_variant="pi05")
    assert restored.config == variant.config
    assert got_meta["replan_every"] == 4 and got_meta["scene"] == "desk"
    assert got_meta["pretrained_on"] == "generated task corpus"
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(head), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(CheckpointError, match="holds a 'pi05' head but this run is --variant pi0"):
        restore_policy(path, expect_variant="pi0")


def test_pretrain_script_builds_the_head_its_flags_name_and_refuses_another_pretrained_form(tmp_path):
    # The corpus head takes finetune_flow_head's --head.* (e.g. the action-expert state path); the
    # compare stage's heads all take the pretrained head's form, so flags naming another are refused
    # before any demonstration is collected.
    script = runpy.run_path(str(pathlib.Path(__file__).parents[1] / "experiments" / "pretrain_flow_head.py"),
                            run_name="pretrain_flow_head")
    Args, Head = script["Args"], script["Head"]
    default = script["build_variant"](Args())
    assert (default.config.horizon, default.config.state_path) == (10, "prefix")
    expert = script["build_variant"](Args(head=Head(state_path="expert", state_octaves=6)))
    assert (expert.config.horizon, expert.config.state_path, expert.config.state_octaves) == (10, "expert", 6)

    variant = make_variant("pi05", **TINY)
    head = make_policy_params(variant, variant.init(jax.random.PRNGKey(0)), Normalizer.identity(vdata.STATE_DIM),
                              Normalizer.identity(7))
    save_policy(tmp_path / "policy", 1, variant, head, {"scene": "desk", "image_size": 32, "wrist_size": 32,
                                                       "backbone": "efficientnet_lite0", "replan_every": 4})
    with pytest.raises(ValueError, match=r"holds a head with \{'state_path': 'prefix'\}.*--head"):
        script["stage_compare"](Args(head=Head(horizon=8, state_path="expert"), out=tmp_path / "out"),
                                tmp_path / "policy")
    with pytest.raises(ValueError, match=r"holds a head with \{'horizon': 8\}"):
        script["stage_compare"](Args(out=tmp_path / "out"), tmp_path / "policy")
    assert not (tmp_path / "out").exists()
