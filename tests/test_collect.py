"""Demonstration collection on the real desk scene: both action labels, images, resumable store."""

import sys
from pathlib import Path

import numpy as np
import pytest

from mjxbench.demos.collect import CollectConfig, Collector, joint_delta_labels
from mjxbench.demos.dataset import Dataset
from mjxbench.envs import make

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import collect_demos  # noqa: E402

CFG = CollectConfig(batch_size=2, max_steps=100, image_size=16)


@pytest.fixture(scope="module")
def env():
    return make("desk", perturbation="paper")


@pytest.fixture(scope="module")
def episodes(env):
    return list(Collector(env, config=CFG).episodes(2))


def test_episodes_hold_both_action_spaces_and_images(env, episodes):
    for ep in episodes:
        T = ep.length
        assert 40 < T <= 100
        assert ep["images/agent"].shape == (T, 16, 16, 3) and ep["images/agent"].dtype == np.uint8
        assert ep["images/agent"].std() > 5  # a real picture, not a blank
        assert ep["action/ee_delta"].shape == (T, 7)
        labels = ep["action/joint_delta"]
        assert labels.dtype == np.int32 and labels.min() >= 0 and labels.max() < env.num_actions
        assert (labels == 1 + 2 * env.n_joints).sum() == 1  # suction switched on once
        assert ep["stage/align"][-1] and not ep["stage/pickup"][0]
        assert ep.success == {"pickup": True, "place": True, "align": True}
        assert ep.instruction == env.task.instruction
    assert episodes[0].seed != episodes[1].seed


def test_joint_labels_explain_joint_motion(env):
    q = np.zeros((4, 2 * env.n_joints))
    q[1, 2] = 0.1  # joint 2 up
    q[2, 2] = 0.1
    q[3, 2] = 0.1
    q[3, 0] = -0.1  # joint 0 down
    suction = np.array([0, 0, 1, 1], float)
    labels = joint_delta_labels(env, q, suction)
    assert labels.tolist() == [1 + 2 * 2, 1 + 2 * env.n_joints, 2 + 2 * 0]


def test_store_resumes_where_it_stopped(tmp_path):
    out = tmp_path / "desk"
    args = collect_demos.Args(scene="desk", n=2, out=out, collect=CollectConfig(batch_size=2, max_steps=100))
    collect_demos.collect_to_store(args)
    first = [(ep.seed, ep["obs/joints"].sum()) for ep in Dataset(out)]
    collect_demos.collect_to_store(collect_demos.Args(**{**args.__dict__, "n": 3}))
    ds = Dataset(out)
    assert len(ds) == 3
    assert [(ep.seed, ep["obs/joints"].sum()) for ep in ds][:2] == first
    assert ds[2].seed > ds[1].seed
    with pytest.raises(ValueError, match="scene|config"):
        collect_demos.collect_to_store(collect_demos.Args(**{**args.__dict__, "scene": "ground", "n": 4}))
