"""Forward kinematics of the generated arms against an independent DH computation."""

import math

import mujoco
import numpy as np
import pytest

from mjxbench.scenes import get_task
from mjxbench.scenes.template import compile_task

# Published tables, written out again here so the test does not trust the package's copy.
PANDA_MDH = [  # a, d, alpha (Craig's modified convention), Franka docs
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
    (0.0, 0.107, 0.0),  # flange
]
UR5E_SDH = [  # a, d, alpha (standard convention), Universal Robots docs
    (0.0, 0.1625, math.pi / 2),
    (-0.425, 0.0, 0.0),
    (-0.3922, 0.0, 0.0),
    (0.0, 0.1333, math.pi / 2),
    (0.0, 0.0997, -math.pi / 2),
    (0.0, 0.0996, 0.0),
]


def _mdh(a, d, alpha, theta):
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [[ct, -st, 0, a], [st * ca, ct * ca, -sa, -d * sa], [st * sa, ct * sa, ca, d * ca], [0, 0, 0, 1]]
    )


def _sdh(a, d, alpha, theta):
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
    )


def _dh_flange(scene, q):
    if scene == "desk":
        t = np.eye(4)
        for (a, d, alpha), theta in zip(PANDA_MDH, list(q) + [0.0], strict=False):
            t = t @ _mdh(a, d, alpha, theta)
        return t
    t = np.eye(4)
    for (a, d, alpha), theta in zip(UR5E_SDH, q, strict=False):
        t = t @ _sdh(a, d, alpha, theta)
    return t


@pytest.mark.parametrize("scene", ["desk", "ground"])
def test_flange_pose_matches_dh(scene):
    task = get_task(scene)
    model = compile_task(task)
    data = mujoco.MjData(model)
    base = model.body("arm_base").id
    rng = np.random.default_rng(0)
    n = task.arm.n_joints
    for _ in range(20):
        lo, hi = model.jnt_range[:n, 0], model.jnt_range[:n, 1]
        q = rng.uniform(np.maximum(lo, -math.pi), np.minimum(hi, math.pi))
        data.qpos[:n] = q
        mujoco.mj_kinematics(model, data)
        base_rot = data.xmat[base].reshape(3, 3)
        flange = model.body("flange").id
        pos = base_rot.T @ (data.xpos[flange] - data.xpos[base])
        rot = base_rot.T @ data.xmat[flange].reshape(3, 3)
        expected = _dh_flange(scene, q)
        np.testing.assert_allclose(pos, expected[:3, 3], atol=1e-6)
        np.testing.assert_allclose(rot, expected[:3, :3], atol=1e-6)


@pytest.mark.parametrize("scene", ["desk", "ground"])
def test_joint_limits_are_published_ones(scene):
    task = get_task(scene)
    model = compile_task(task)
    n = task.arm.n_joints
    if scene == "desk":
        expected_hi = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
    else:
        expected_hi = [2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi]
    np.testing.assert_allclose(model.jnt_range[:n, 1], expected_hi, atol=1e-6)
    assert model.nu == n and all(model.actuator_trntype[:n] == mujoco.mjtTrn.mjTRN_JOINT)


def test_no_mesh_geoms_and_only_explicit_contacts():
    for scene in ("desk", "ground"):
        model = compile_task(get_task(scene))
        assert mujoco.mjtGeom.mjGEOM_MESH not in set(model.geom_type)
        assert not model.geom_contype.any() and not model.geom_conaffinity.any()
        assert model.npair > 0
