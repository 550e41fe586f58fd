"""Teleoperation interfaces, headless: scripted key / slider events drive the real desk env."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import tyro

from mjxbench.demos.dataset import Dataset, EpisodeWriter
from mjxbench.demos.teleop import (
    DEFAULT_KEYS,
    SUCTION,
    JointSliderInterface,
    KeyboardEEInterface,
    TeleopSession,
    key_name,
)
from mjxbench.envs import controllers as ctl
from mjxbench.envs import make
from mjxbench.envs.rotations import quat_conj, quat_mul, quat_to_axis_angle

SPEED = 0.5


@pytest.fixture(scope="module")
def keyboard():
    env = make("desk", action_space="ee_delta")
    return TeleopSession(env, KeyboardEEInterface(speed=SPEED), seed=0)


@pytest.fixture(scope="module")
def sliders():
    env = make("desk", action_space="joint_delta")
    interface = JointSliderInterface(env.n_joints, env.mj_model.jnt_range[: env.n_joints])
    return TeleopSession(env, interface, seed=0)


def _rotation(q_from, q_to) -> np.ndarray:
    return np.asarray(quat_to_axis_angle(quat_mul(q_to, quat_conj(q_from))))


# -- input state machines, no env --------------------------------------------------------------


def test_keyboard_action_from_held_and_tapped_keys():
    kb = KeyboardEEInterface(speed=0.5)
    assert kb.action().tolist() == [0, 0, 0, 0, 0, 0, -1]
    assert kb.press("W") and kb.press("u")  # names are case-insensitive
    np.testing.assert_allclose(kb.action(), [0.5, 0, 0, 0, 0, 0.5, -1])
    np.testing.assert_allclose(kb.action(), [0.5, 0, 0, 0, 0, 0.5, -1])  # held keys persist
    kb.press("s")  # opposite key cancels
    assert kb.action()[0] == 0
    kb.release("w"), kb.release("s"), kb.release("u")
    assert kb.tap("f")
    assert kb.action()[2] == -0.5 and kb.action()[2] == 0  # a tap lasts one action
    assert not kb.press("q") and not kb.tap("enter")  # unbound keys are ignored
    kb.press("space"), kb.press("space")  # auto-repeat of a held key must not re-toggle
    assert kb.action()[6] == 1
    kb.release("space"), kb.press("space")
    assert kb.action()[6] == -1
    kb.tap("space")
    assert kb.suction


def test_keyboard_rejects_bad_configuration():
    with pytest.raises(ValueError, match="speed=1.5"):
        KeyboardEEInterface(speed=1.5)
    with pytest.raises(ValueError, match=r"key_map\['x'\]"):
        KeyboardEEInterface({**DEFAULT_KEYS, "x": (6, 1)})
    with pytest.raises(ValueError, match="exactly one key"):
        KeyboardEEInterface({"w": (0, 1)})
    with pytest.raises(ValueError, match="twice"):
        KeyboardEEInterface({"w": (0, 1), "W": (0, -1), "space": SUCTION})


def test_key_names_of_viewer_codes():
    assert [key_name(c) for c in (87, 32, 257, 259, 256, 265)] == ["w", "space", "enter", "backspace", "escape", "up"]
    assert key_name(1000) is None


def test_sliders_snap_to_grid_through_origin_and_clip_to_limits():
    limits = [[-1.0, 1.0], [-0.5, 0.26]]
    s = JointSliderInterface(2, limits, origin=[0.03, 0.0])
    assert s.set_slider(0, 0.44) == pytest.approx(0.43)  # grid 0.03 + 0.1 k
    assert s.set_slider(0, 5.0) == pytest.approx(0.93)  # last grid point inside the limit
    assert s.set_slider(1, 0.3) == pytest.approx(0.2)
    assert s.nudge(1, -1) == pytest.approx(0.1)
    assert s.set_slider(1, -9) == pytest.approx(-0.5)  # a limit on the grid stays reachable
    with pytest.raises(IndexError, match="joint 2"):
        s.set_slider(2, 0.0)
    with pytest.raises(ValueError, match="nan"):
        s.set_slider(0, float("nan"))
    with pytest.raises(ValueError, match="limits"):
        JointSliderInterface(2, [[1.0, -1.0], [0, 1]])


def test_sliders_act_on_the_largest_error_and_suction_first():
    s = JointSliderInterface(3, [[-3, 3]] * 3)
    s.set_slider(0, 0.2), s.set_slider(2, -0.5)
    q = np.zeros(3)
    assert s.action(q, 0.0) == ctl.joint_action_index(2, -1)
    assert s.action([0.0, 0, -0.46], 0.0) == ctl.joint_action_index(0, +1)
    assert s.action([0.2, 0.04, -0.5], 0.0) == 0  # within half a step everywhere
    s.toggle_suction()
    assert s.action(q, 0.0) == ctl.suction_on_action(3)
    s.toggle_suction()
    assert s.action(q, 1.0) == ctl.suction_off_action(3)


# -- sessions on the desk env ------------------------------------------------------------------


def test_holding_up_moves_the_cup_up(keyboard):
    keyboard.reset(0)
    ee0 = keyboard.obs["ee"].copy()
    keyboard.interface.press("r")
    for _ in range(5):
        keyboard.tick()
    keyboard.interface.release("r")
    for _ in range(3):  # let the servos settle
        keyboard.tick()
    dpos = keyboard.obs["ee"][:3] - ee0[:3]
    assert dpos[2] == pytest.approx(5 * 0.05 * SPEED, rel=0.15)
    assert np.abs(dpos[:2]).max() < 0.02
    assert keyboard.steps == 8


@pytest.mark.parametrize("key, axis, sign", [("u", 2, +1), ("i", 0, +1)])
def test_rotation_keys_rotate_the_cup(keyboard, key, axis, sign):
    keyboard.reset(0)
    q0 = keyboard.obs["ee"][3:].copy()
    keyboard.interface.press(key)
    for _ in range(3):
        keyboard.tick()
    keyboard.interface.release(key)
    for _ in range(3):
        keyboard.tick()
    rot = _rotation(q0, keyboard.obs["ee"][3:])
    assert sign * rot[axis] == pytest.approx(3 * 0.5 * SPEED, rel=0.2)
    assert np.abs(np.delete(rot, axis)).max() < 0.1


def test_suction_key_toggles_the_command(keyboard):
    keyboard.reset(0)
    assert keyboard.obs["suction"][0] == 0
    keyboard.interface.tap("space")
    keyboard.tick()
    assert keyboard.obs["suction"][0] == 1
    keyboard.tick()
    assert keyboard.obs["suction"][0] == 1
    keyboard.interface.tap("space")
    keyboard.tick()
    assert keyboard.obs["suction"][0] == 0


def test_slider_moves_a_joint_by_whole_steps_and_stops(sliders):
    sliders.reset(0)
    n, q0 = sliders.env.n_joints, sliders.obs["joints"][: sliders.env.n_joints].copy()
    sliders.interface.set_slider(1, q0[1] + 0.32)  # snaps to 3 steps
    sliders.interface.nudge(3, -1)
    actions = [int(sliders.tick()) for _ in range(10)]
    up1, down3 = ctl.joint_action_index(1, +1), ctl.joint_action_index(3, -1)
    assert sorted(actions[:4]) == sorted([up1] * 3 + [down3])
    assert actions[4:] == [0] * 6
    dq = sliders.obs["joints"][:n] - q0
    np.testing.assert_allclose(dq[[1, 3]], [0.3, -0.1], atol=0.01)
    assert np.abs(np.delete(dq, [1, 3])).max() < 0.01


def test_session_rejects_a_mismatched_env_and_empty_episodes(keyboard):
    interface = JointSliderInterface(7, [[-3, 3]] * 7)
    with pytest.raises(ValueError, match="action_space='joint_delta'"):
        TeleopSession(keyboard.env, interface)
    keyboard.reset(5)
    with pytest.raises(ValueError, match="no steps"):
        keyboard.finish()


@pytest.mark.parametrize("which", ["keyboard", "sliders"])
def test_episode_round_trips_through_the_store(request, tmp_path, which):
    session = request.getfixturevalue(which)
    session.reset(7)
    if which == "keyboard":
        session.interface.tap("space")
        session.interface.press("d")
    else:
        session.interface.toggle_suction()
        session.interface.nudge(0, +1)
    for _ in range(4):
        session.tick()
    episode = session.finish()
    T = episode.length
    assert T == 4 and episode.seed == 7
    assert episode.instruction == session.env.task.instruction
    assert episode["action/joint_delta"].shape == (T,) and episode["action/ee_delta"].shape == (T, 7)
    n = session.env.n_joints
    # Either way, the derived or recorded joint labels start with suction on.
    assert episode["action/joint_delta"][0] == ctl.suction_on_action(n)
    assert (episode["action/ee_delta"][:, 6] == 1).all()
    if which == "keyboard":
        assert episode["action/ee_delta"][1, 1] == -SPEED
    else:
        assert episode["action/joint_delta"][1] == ctl.joint_action_index(0, +1)
        assert np.abs(episode["action/ee_delta"][1, :3]).max() > 0  # the label follows the motion
    with EpisodeWriter(tmp_path / which, "desk", session.config) as writer:
        assert session.save(writer) == 0
    (loaded,) = list(Dataset(tmp_path / which))
    assert loaded.instruction == episode.instruction and loaded.seed == 7
    assert loaded.scene_config["interface"] == session.interface.name
    for key, value in episode.arrays.items():
        np.testing.assert_array_equal(loaded[key], value)


def test_viewer_front_end_imports_without_a_display():
    path = Path(__file__).resolve().parents[1] / "experiments" / "teleop.py"
    spec = importlib.util.spec_from_file_location("teleop_gui", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["teleop_gui"] = module
    spec.loader.exec_module(module)
    args = tyro.cli(module.Args, args=["--interface", "sliders", "--episodes", "2", "--ctrl-hz", "100"])
    assert args.interface == "sliders" and args.episodes == 2 and args.ctrl_hz == 100
    with pytest.raises(ValueError, match="--episodes 0"):
        module.Args(episodes=0)
