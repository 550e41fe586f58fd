"""A third installation task, defined entirely from user code, works with make() and the expert."""

import dataclasses
import math
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjxbench.envs import make
from mjxbench.scenes import UR5E, Box, Camera, Fixture, InstallationTask, Piece, register_task
from mjxbench.scenes.registry import registered_tasks

# A ceiling tile lifted off a cart and pushed up into a grid opening overhead: the tile turns over
# so the face the cup holds points down, and it is installed from below along +z.
CEILING = InstallationTask(
    name="ceiling_tile_test",
    arm=UR5E,
    base_pos=(0.0, 0.0, 0.0),
    base_yaw=math.pi,
    piece=Piece(size=(0.15, 0.15, 0.01), mass=0.6),
    source=Fixture(
        name="cart",
        pos=(0.45, -0.3, 0.0),
        boxes=(Box("deck", pos=(0.0, 0.0, 0.2), size=(0.2, 0.2, 0.02)),),
        piece_pos=(0.0, 0.0, 0.23),
    ),
    target=Fixture(
        name="grid",
        pos=(0.45, 0.3, 0.75),
        boxes=(
            Box("runner_front", pos=(-0.17, 0.0, 0.0), size=(0.01, 0.2, 0.02)),
            Box("runner_back", pos=(0.17, 0.0, 0.0), size=(0.01, 0.2, 0.02)),
            Box("cross_left", pos=(0.0, -0.17, 0.0), size=(0.2, 0.01, 0.02)),
            Box("cross_right", pos=(0.0, 0.17, 0.0), size=(0.2, 0.01, 0.02)),
        ),
        piece_pos=(0.0, 0.0, 0.0),
        piece_euler=(math.pi, 0.0, 0.0),
    ),
    cameras=(Camera("agentview", pos=(1.5, 0.0, 1.2), lookat=(0.45, 0.0, 0.4)),),
    instruction="push the ceiling tile up into the grid opening",
    home_qpos=(0.0, -1.9, 1.9, -1.571, -1.571, 0.0),
    episode_steps=40,
)


@pytest.fixture(scope="module")
def ceiling_env():
    register_task(CEILING, overwrite=True)
    return make("ceiling_tile_test", action_space="joint_delta")


def test_registered_and_built_from_user_code(ceiling_env):
    assert "ceiling_tile_test" in registered_tasks()
    model = ceiling_env.mj_model
    assert model.body("grid").mocapid >= 0
    assert model.geom("grid_runner_front").size[0] == pytest.approx(0.01)
    with pytest.raises(ValueError, match="already registered"):
        register_task(CEILING)
    with pytest.raises(ValueError, match="home_qpos has 3 entries"):
        dataclasses.replace(CEILING, home_qpos=(0.0, 0.0, 0.0))


def test_third_task_steps_with_discrete_actions(ceiling_env):
    env = ceiling_env
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    state = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    q0 = np.asarray(state.obs["joints"][:, : env.n_joints])
    plus_joint0 = jnp.full((2,), 1, jnp.int32)  # action 1: joint 0 by +0.1 rad
    for _ in range(5):
        state = step(state, plus_joint0)
    for _ in range(3):  # let the servos settle
        state = step(state, jnp.zeros((2,), jnp.int32))
    q = np.asarray(state.obs["joints"][:, : env.n_joints])
    np.testing.assert_allclose(q[:, 0] - q0[:, 0], 0.5, atol=0.05)
    np.testing.assert_allclose(q[:, 1:], q0[:, 1:], atol=0.02)
    assert state.obs["object"].shape == (2, 7) and np.all(np.isfinite(np.asarray(state.obs["object"])))
    target = np.asarray(state.obs["target"][0])
    np.testing.assert_allclose(target[:3], [0.45, 0.3, 0.75], atol=1e-5)
    assert env.num_actions == 1 + 2 * 6 + 2
    assert np.all(np.asarray(state.metrics["pickup"]) == 0)


def test_user_registration_of_a_builtin_name_before_first_use_stays():
    # A fresh interpreter, where nothing has looked a task up yet.
    code = (
        "import dataclasses, sys\n"
        f"sys.path.insert(0, {str(pathlib.Path(__file__).parent)!r})\n"
        "from test_template import CEILING\n"
        "from mjxbench.envs import make\n"
        "from mjxbench.scenes import register_task, registered_tasks\n"
        "register_task(dataclasses.replace(CEILING, name='desk'), overwrite=True)\n"
        "env = make('desk', action_space='joint_delta')\n"
        "assert env.task.instruction == CEILING.instruction, env.task.instruction\n"
        "assert {'desk', 'ground'} <= set(registered_tasks())\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)


def test_physics_option_sets_mujoco_and_refuses_bad_values():
    from mjxbench.scenes import PHYSICS, PhysicsConfig

    default = make("desk")
    assert default.task.physics == PHYSICS["reference"] == PhysicsConfig()
    assert default.mj_model.opt.timestep == 0.005 and default.task.n_substeps == 10
    env = make("desk", physics={"sim_dt": 0.01, "iterations": 3, "ls_iterations": 4, "cone": "elliptic", "solver": "CG",
                                "disable": ("warmstart",), "max_contact_points": 8})
    opt = env.mj_model.opt
    assert opt.timestep == 0.01 and env.task.n_substeps == 5 and env.task.sim_dt == 0.01
    assert (opt.iterations, opt.ls_iterations) == (3, 4)
    assert opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and opt.solver == mujoco.mjtSolver.mjSOL_CG
    assert opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert opt.disableflags == mujoco.mjtDisableBit.mjDSBL_WARMSTART
    assert env.mj_model.numeric("max_contact_points").data[0] == 8
    for name, preset in PHYSICS.items():
        assert make("ground", physics=name).task.physics == preset
    with pytest.raises(ValueError, match="unknown physics preset 'quick'"):
        make("desk", physics="quick")
    with pytest.raises(ValueError, match="integrator='Implicit'"):
        PhysicsConfig(integrator="Implicit")
    with pytest.raises(ValueError, match=r"unknown flag\(s\) \['gravity_off'\]"):
        PhysicsConfig(disable=("gravity_off",))
    with pytest.raises(ValueError, match="ctrl_dt=0.05 must be a whole multiple of sim_dt=0.03"):
        make("desk", physics={"sim_dt": 0.03})
