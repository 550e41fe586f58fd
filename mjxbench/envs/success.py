"""Success predicates: pure functions of the piece's state, in one place.

pickup: the piece is held by suction and lifted at least `lift_height` above where it started.
place:  the piece has been picked up, is released, rests (speed below `rest_speed`) and its centre is
        within `place_pos` of the target pose's centre (on the stand / seated in the frame).
align:  place, and its orientation is within `align_angle` of the target orientation (up to the
        rectangle's 180-degree symmetry about its normal when the task says so).
"""

from typing import NamedTuple

import jax.numpy as jnp

from mjxbench.envs.rotations import quat_angle, quat_mul
from mjxbench.scenes.template import Tolerances

# 180 degrees about the piece's own z (its face normal).
_FLIP_Z = jnp.array([0.0, 0.0, 0.0, 1.0])


class PieceState(NamedTuple):
    pos: jnp.ndarray  # (3,)
    quat: jnp.ndarray  # (4,) wxyz
    linvel: jnp.ndarray  # (3,)
    attached: jnp.ndarray  # () bool
    start_z: jnp.ndarray  # () height of the piece's centre at reset


class Stages(NamedTuple):
    pickup: jnp.ndarray
    place: jnp.ndarray
    align: jnp.ndarray


def orientation_error(quat, target_quat, symmetric_yaw: bool) -> jnp.ndarray:
    err = quat_angle(quat, target_quat)
    if symmetric_yaw:
        err = jnp.minimum(err, quat_angle(quat_mul(quat, _FLIP_Z), target_quat))
    return err


def pickup(piece: PieceState, tol: Tolerances) -> jnp.ndarray:
    return piece.attached & (piece.pos[2] - piece.start_z > tol.lift_height)


def place(piece: PieceState, target_pos, picked_up, tol: Tolerances) -> jnp.ndarray:
    at_target = jnp.linalg.norm(piece.pos - target_pos) < tol.place_pos
    resting = jnp.linalg.norm(piece.linvel) < tol.rest_speed
    return picked_up & ~piece.attached & at_target & resting


def align(piece: PieceState, target_quat, placed, tol: Tolerances, symmetric_yaw: bool) -> jnp.ndarray:
    return placed & (orientation_error(piece.quat, target_quat, symmetric_yaw) < tol.align_angle)


def stages(
    piece: PieceState,
    target_pos,
    target_quat,
    latched: Stages,
    tol: Tolerances,
    symmetric_yaw: bool,
) -> Stages:
    """This step's stages, latched: once achieved, a stage stays achieved for the episode."""
    picked = latched.pickup | pickup(piece, tol)
    placed_now = place(piece, target_pos, picked, tol)
    aligned_now = align(piece, target_quat, placed_now, tol, symmetric_yaw)
    return Stages(picked, latched.place | placed_now, latched.align | aligned_now)
