"""The two action spaces, both ending in joint position targets for the arm's servos.

joint_delta (discrete, the paper's slider precision): 0 = no-op, 1 + 2j = joint j +step,
2 + 2j = joint j -step, then suction on, suction off.

ee_delta (continuous, robosuite OSC_POSE input conventions): [dx, dy, dz, drx, dry, drz, suction]
in [-1, 1], scaled to `max_translation` m and `max_rotation` rad (axis-angle, world frame) per
control step; suction > 0 means on. The Cartesian command is realised by damped-least-squares
differential IK on the site Jacobian feeding the same position servos: the servos already give
stiff, gravity-compensated tracking, and a torque-level OSC would need a mass-matrix solve every
physics substep for no gain in the kinematic behaviour the learners see.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np

JOINT_DELTA = "joint_delta"
EE_DELTA = "ee_delta"
ACTION_SPACES = (JOINT_DELTA, EE_DELTA)


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    joint_step: float = 0.1  # rad per discrete action (the paper's slider precision)
    max_translation: float = 0.05  # m per control step at |action| = 1 (robosuite OSC_POSE)
    max_rotation: float = 0.5  # rad per control step at |action| = 1 (robosuite OSC_POSE)
    ik_damping: float = 0.05
    # how far a servo target may lead the measured joint angle; stops wind-up against contact
    max_target_lead: float = 0.3

    def __post_init__(self):
        for name in ("joint_step", "max_translation", "max_rotation", "ik_damping", "max_target_lead"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"ControllerConfig.{name}={value} must be > 0.")


def num_discrete_actions(n_joints: int) -> int:
    return 1 + 2 * n_joints + 2


def suction_on_action(n_joints: int) -> int:
    return 1 + 2 * n_joints


def suction_off_action(n_joints: int) -> int:
    return 2 + 2 * n_joints


def joint_delta_table(n_joints: int, step: float) -> np.ndarray:
    """(num_actions, n_joints) joint increments of each discrete action."""
    table = np.zeros((num_discrete_actions(n_joints), n_joints), np.float32)
    for j in range(n_joints):
        table[1 + 2 * j, j] = step
        table[2 + 2 * j, j] = -step
    return table


def joint_action_index(joint: int, sign: int) -> int:
    """The discrete action moving `joint` by +step (sign > 0) or -step."""
    return 1 + 2 * joint + (0 if sign > 0 else 1)


def decode_joint_delta(action, table: jnp.ndarray, suction_prev):
    """-> (joint increment (n,), suction command bool)."""
    n = table.shape[1]
    delta = jnp.asarray(table)[action]
    suction = jnp.where(
        action == suction_on_action(n), True, jnp.where(action == suction_off_action(n), False, suction_prev)
    )
    return delta, suction


def dls_joint_step(jac: jnp.ndarray, twist: jnp.ndarray, damping: float) -> jnp.ndarray:
    """Joint increment that moves the site by `twist` = [dpos, drot] (J: 6 x n), damped least squares."""
    jjt = jac @ jac.T + (damping**2) * jnp.eye(6)
    return jac.T @ jnp.linalg.solve(jjt, twist)


def decode_ee_delta(action, cfg: ControllerConfig):
    """-> (twist (6,) in world frame, suction command bool)."""
    a = jnp.clip(action, -1.0, 1.0)
    twist = jnp.concatenate([a[:3] * cfg.max_translation, a[3:6] * cfg.max_rotation])
    return twist, a[6] > 0


def servo_target(q, q_target_prev, dq, limits: jnp.ndarray, max_lead: float):
    target = q_target_prev + dq
    target = jnp.clip(target, q - max_lead, q + max_lead)
    return jnp.clip(target, limits[:, 0], limits[:, 1])
