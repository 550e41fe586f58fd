"""Env behaviour on the real scenes: physics, suction, perturbations, determinism, isolation, errors."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjxbench.demos.expert import make_expert
from mjxbench.envs import make
from mjxbench.envs import success
from mjxbench.envs.rotations import quat_to_mat
from mjxbench.scenes.template import Tolerances

BATCH = 4


class Driver:
    """One scene's jitted, batched reset/step/expert, compiled once and shared by the tests."""

    def __init__(self, scene):
        self.env = make(scene, perturbation="paper")
        self.expert = make_expert(self.env)
        self.reset = jax.jit(jax.vmap(self.env.reset))
        self.step = jax.jit(jax.vmap(self.env.step))
        self.expert_init = jax.jit(jax.vmap(self.expert.init, in_axes=(None, 0, 0)))
        self.expert_apply = jax.jit(jax.vmap(self.expert.apply, in_axes=(None, 0, 0, 0)))

    def keys(self, seed=0, n=BATCH):
        return jax.random.split(jax.random.PRNGKey(seed), n)

    def run_expert(self, seed=0, steps=None, stop=None):
        state = self.reset(self.keys(seed))
        carry = self.expert_init(None, state.obs, self.keys(seed + 1))
        history = [state]
        for t in range(steps or self.env.episode_steps):
            action, carry = self.expert_apply(None, state.obs, carry, self.keys(seed + 2 + t))
            state = self.step(state, action)
            history.append(state)
            if stop is not None and stop(state):
                break
        return history


@pytest.fixture(scope="module", params=["desk", "ground"])
def driver(request):
    return Driver(request.param)


@pytest.fixture(scope="module")
def expert_run(driver):
    return driver.run_expert(stop=lambda s: bool(jnp.all(s.metrics["align"] > 0)))


def test_scripted_motion_achieves_every_stage(driver, expert_run):
    final = expert_run[-1]
    for stage in ("pickup", "place", "align"):
        assert np.all(np.asarray(final.metrics[stage]) == 1.0), (driver.env.task.name, stage)
    assert not np.any(np.asarray(final.metrics["unstable"]))
    # Installing the piece loads the target fixture with (at least most of) its weight.
    weight = driver.env.task.piece.mass * 9.81
    assert np.all(np.asarray(final.metrics["peak_force"]) > 0.5 * weight)


def test_contact_normal_forces_match_mjx_contact_force(driver, expert_run):
    """The one-gather normal forces equal MJX's per-contact `contact_force` on a loaded state."""
    from mujoco.mjx._src.support import contact_force

    from mjxbench.envs._mjx import contacts

    from mjxbench.envs.panel_env import _contact_normal_forces

    d = jax.tree_util.tree_map(lambda x: x[0], expert_run[-1].data)
    model = driver.env.mjx_model
    expected = np.array([contact_force(model, d, i)[0] for i in range(contacts(d).dim.shape[0])])
    assert expected.max() > 1.0  # the installed piece rests on the target
    np.testing.assert_allclose(np.asarray(_contact_normal_forces(model, d)), expected, rtol=1e-6, atol=1e-6)


def test_suction_attaches_only_on_contact_and_lifts_the_piece(driver, expert_run):
    attached = np.array([np.asarray(s.info["attached"]) for s in expert_run])  # (T, B)
    commanded = np.array([np.asarray(s.info["suction_cmd"]) for s in expert_run])
    gap = np.array(
        [np.asarray(s.obs["ee"][:, 2] - s.obs["object"][:, 2]) for s in expert_run]
    )  # cup height above the piece centre
    first = attached.argmax(axis=0)
    for b in range(BATCH):
        t = first[b]
        assert t > 0 and commanded[t, b]
        # At the moment of attachment the cup sits on the piece's top face.
        assert abs(gap[t, b] - driver.env.task.piece.size[2]) < driver.env.task.tolerances.touch_distance + 0.005
    # While attached the piece follows the cup.
    lifted = expert_run[first.max() + 8]
    rise = np.asarray(lifted.obs["object"][:, 2]) - np.asarray(expert_run[0].obs["object"][:, 2])
    assert np.all(rise > 0.05)


def test_suction_away_from_the_piece_grabs_nothing(driver):
    state = driver.reset(driver.keys(3))
    suction_on = jnp.zeros((BATCH, 7)).at[:, 6].set(1.0)
    for _ in range(3):
        state = driver.step(state, suction_on)
    assert not np.any(np.asarray(state.info["attached"]))
    assert np.all(np.asarray(state.info["suction_cmd"]))


def test_release_drops_the_piece(driver, expert_run):
    attached = np.array([np.asarray(s.info["attached"]) for s in expert_run])
    held = expert_run[int(attached.argmax(axis=0).max()) + 8]
    assert np.all(np.asarray(held.info["attached"]))
    release = jnp.zeros((BATCH, 7)).at[:, 6].set(-1.0)
    state = held
    for _ in range(12):
        state = driver.step(state, release)
    assert not np.any(np.asarray(state.info["attached"]))
    drop = np.asarray(held.obs["object"][:, 2] - state.obs["object"][:, 2])
    assert np.all(drop > 0.04), drop


def test_perturbation_gives_distinct_poses_and_same_key_same_trajectory(driver):
    state = driver.reset(driver.keys(5, BATCH))
    poses = np.asarray(state.obs["object"])
    assert len({tuple(p.round(6)) for p in poses}) == BATCH
    task = driver.env.task
    spread = np.abs(poses[:, :2] - poses[:, :2].mean(0)).max(0)
    assert np.all(spread <= np.asarray(driver.env.perturbation.piece_xy) + 1e-6)

    def trajectory(seed):
        s = driver.reset(driver.keys(seed))
        out = []
        for t in range(5):
            a = jax.random.uniform(jax.random.PRNGKey(100 + t), (BATCH, 7), minval=-1, maxval=1)
            s = driver.step(s, a)
            out.append(np.asarray(s.data.qpos))
        return np.stack(out)

    np.testing.assert_array_equal(trajectory(7), trajectory(7))
    assert task.name in ("desk", "ground")


def test_no_perturbation_gives_identical_starts():
    env = make("desk", perturbation="none")
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 8))
    poses = np.asarray(state.obs["object"])
    np.testing.assert_array_equal(poses, np.broadcast_to(poses[0], poses.shape))


def test_mjx_matches_c_mujoco(driver):
    """The same servo targets give the same trajectory in MJX and in C MuJoCo."""
    env = driver.env
    state = driver.reset(driver.keys(11))
    qpos0 = np.asarray(state.data.qpos[0])
    mjx_qpos, targets = [], []
    for _ in range(10):
        a = jnp.zeros((BATCH, 7)).at[:, 0].set(0.5).at[:, 2].set(-0.3).at[:, 3].set(0.2)
        state = driver.step(state, a)
        mjx_qpos.append(np.asarray(state.data.qpos[0]))
        targets.append(np.asarray(state.info["q_target"][0]))
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    d.mocap_pos[:] = np.asarray(state.data.mocap_pos[0])
    d.mocap_quat[:] = np.asarray(state.data.mocap_quat[0])
    mujoco.mj_forward(m, d)
    for t in range(10):
        d.ctrl[:] = targets[t]
        for _ in range(env.task.n_substeps):
            mujoco.mj_step(m, d)
        np.testing.assert_allclose(d.qpos, mjx_qpos[t], atol=2e-3)


def test_diverged_env_is_flagged_and_isolated(driver):
    state = driver.reset(driver.keys(13))
    bad = state.replace(
        pipeline_state=state.data.replace(qvel=state.data.qvel.at[0].set(jnp.nan))
    )
    action = jnp.zeros((BATCH, 7))
    good_next = driver.step(state, action)
    bad_next = driver.step(bad, action)
    assert bad_next.done[0] == 1 and bad_next.metrics["unstable"][0] == 1
    for b in range(1, BATCH):
        np.testing.assert_array_equal(np.asarray(bad_next.data.qpos[b]), np.asarray(good_next.data.qpos[b]))
        assert bad_next.done[b] == 0
    assert np.all(np.isfinite(np.asarray(bad_next.data.qpos)))
    assert np.all(np.isfinite(np.asarray(bad_next.reward)))


# --- predicates on constructed states -------------------------------------------------------------

TOL = Tolerances()
IDENTITY = jnp.array([1.0, 0.0, 0.0, 0.0])


def _piece(pos, quat=IDENTITY, vel=(0.0, 0.0, 0.0), attached=False, start_z=0.01):
    return success.PieceState(
        jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32), jnp.asarray(vel, jnp.float32),
        jnp.asarray(attached), jnp.asarray(start_z, jnp.float32),
    )


def test_pickup_predicate():
    assert success.pickup(_piece((0, 0, 0.2), attached=True), TOL)
    assert not success.pickup(_piece((0, 0, 0.2), attached=False), TOL)  # falling, not held
    assert not success.pickup(_piece((0, 0, 0.03), attached=True), TOL)  # held but not lifted


def test_place_predicate():
    target = jnp.array([0.5, 0.3, 0.15])
    assert success.place(_piece((0.51, 0.3, 0.15)), target, jnp.asarray(True), TOL)
    assert not success.place(_piece((0.51, 0.3, 0.15), attached=True), target, jnp.asarray(True), TOL)
    assert not success.place(_piece((0.6, 0.3, 0.15)), target, jnp.asarray(True), TOL)
    assert not success.place(_piece((0.5, 0.3, 0.15), vel=(0, 0, -0.5)), target, jnp.asarray(True), TOL)
    assert not success.place(_piece((0.5, 0.3, 0.15)), target, jnp.asarray(False), TOL)  # never picked


def test_align_predicate_and_symmetry():
    target_q = IDENTITY
    small = jnp.array([np.cos(0.05), 0, 0, np.sin(0.05)])  # 0.1 rad about z
    large = jnp.array([np.cos(0.2), 0, 0, np.sin(0.2)])  # 0.4 rad about z
    half_turn = jnp.array([0.0, 0, 0, 1.0])  # 180 deg about the normal
    placed = jnp.asarray(True)
    assert success.align(_piece((0, 0, 0), small), target_q, placed, TOL, True)
    assert not success.align(_piece((0, 0, 0), large), target_q, placed, TOL, True)
    assert success.align(_piece((0, 0, 0), half_turn), target_q, placed, TOL, True)
    assert not success.align(_piece((0, 0, 0), half_turn), target_q, placed, TOL, False)
    assert not success.align(_piece((0, 0, 0), small), target_q, jnp.asarray(False), TOL, True)


def test_touching_is_the_cup_on_the_rotated_top_face():
    half, touch = (0.1, 0.05, 0.01), 0.012
    quarter = jnp.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])  # 90 deg about x: +z face looks along -y
    rot = quat_to_mat(quarter)
    on_face = lambda local: jnp.array([0.5, 0.2, 0.1]) + rot @ jnp.asarray(local)  # noqa: E731
    assert success.touching(on_face([0.09, 0.04, 0.015]), jnp.array([0.5, 0.2, 0.1]), rot, half, touch)
    assert not success.touching(on_face([0.11, 0.0, 0.015]), jnp.array([0.5, 0.2, 0.1]), rot, half, touch)  # off the edge
    assert not success.touching(on_face([0.0, 0.0, 0.03]), jnp.array([0.5, 0.2, 0.1]), rot, half, touch)  # hovering
    assert not success.touching(on_face([0.0, 0.0, -0.015]), jnp.array([0.5, 0.2, 0.1]), rot, half, touch)  # below the face


def test_shaped_distance_reaches_then_carries_and_is_continuous_at_the_grasp():
    half, piece, target = (0.1, 0.05, 0.01), jnp.array([0.5, 0.2, 0.1]), jnp.array([0.5, -0.3, 0.1])
    top = success.grasp_point(piece, IDENTITY, half)
    np.testing.assert_allclose(top, [0.5, 0.2, 0.11], atol=1e-7)
    cup = top + jnp.array([0.0, 0.0, 0.3])
    np.testing.assert_allclose(success.shaped_distance(cup, piece, IDENTITY, target, False, half), 0.3 + 0.5, atol=1e-6)
    held = success.shaped_distance(top, piece, IDENTITY, target, True, half)
    np.testing.assert_allclose(held, success.shaped_distance(top, piece, IDENTITY, target, False, half), atol=1e-7)
    # Batched rows (DQN recomputes it over every demonstrated step at once).
    rows = success.shaped_distance(jnp.stack([cup, top]), jnp.stack([piece, piece]), jnp.stack([IDENTITY, IDENTITY]),
                                   jnp.stack([target, target]), jnp.array([False, True]), half)
    np.testing.assert_allclose(rows, [0.8, 0.5], atol=1e-6)


def test_stages_latch():
    latched = success.Stages(jnp.asarray(True), jnp.asarray(True), jnp.asarray(False))
    now = success.stages(_piece((0, 0, 0.0)), jnp.array([1.0, 1, 1]), IDENTITY, latched, TOL, True)
    assert bool(now.pickup) and bool(now.place) and not bool(now.align)


# --- bad input -------------------------------------------------------------------------------------


def test_unknown_scene_names_the_value():
    with pytest.raises(ValueError, match="unknown scene 'roof'.*desk"):
        make("roof")


def test_bad_options_are_named():
    with pytest.raises(ValueError, match="action_space 'torque'"):
        make("desk", action_space="torque")
    with pytest.raises(ValueError, match="unknown perturbation 'huge'"):
        make("desk", perturbation="huge")
    with pytest.raises(ValueError, match="piece_yaw"):
        make("desk", perturbation={"piece_yaw": -1.0})
    with pytest.raises(ValueError, match=r"unknown task option\(s\) \['episode_len'\]"):
        make("desk", episode_len=3)
    with pytest.raises(ValueError, match="ctrl_dt=0.0123"):
        make("desk", ctrl_dt=0.0123)


def test_wrong_action_shape_and_dtype(driver):
    env = driver.env
    state = jax.tree_util.tree_map(lambda x: x[0], driver.reset(driver.keys(0)))
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        env.step(state, jnp.zeros(6))
    with pytest.raises(ValueError, match="dtype int32"):
        env.step(state, jnp.zeros(7, jnp.int32))
