"""Success predicates and the task's contact and reward rules: pure functions of poses, in one place.

pickup: the piece is held by suction and lifted at least `lift_height` above where it started.
place:  the piece has been picked up, is released, rests (speed below `rest_speed`) and its centre is
        within `place_pos` of the target pose's centre (on the stand / seated in the frame).
align:  place, and its orientation is within `align_angle` of the target orientation (up to the
        rectangle's 180-degree symmetry about its normal when the task says so).

touching:        the suction cup's tip lies on the piece's +z face (suction can grip it).
shaped_distance: the shaped reward's D (reward = -D): cup to grasp point plus piece to target until
                 the piece is held, piece to target after. The env computes it from its state and DQN
                 from recorded observations, with this one function.
"""

from typing import NamedTuple

import jax.numpy as jnp

from mjxbench.envs.rotations import quat_angle, quat_mul, quat_to_mat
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


def touching(cup_pos, piece_pos, piece_rot, half_size, touch_distance) -> jnp.ndarray:
    """The cup's tip lies on the piece's +z face, within touch_distance of it (one pose; vmap for batches)."""
    half = jnp.asarray(half_size)
    local = piece_rot.T @ (cup_pos - piece_pos)
    gap = local[2] - half[2]
    inside = (jnp.abs(local[0]) <= half[0]) & (jnp.abs(local[1]) <= half[1])
    return inside & (gap > -half[2]) & (gap < touch_distance)


def grasp_point(piece_pos, piece_quat, half_size) -> jnp.ndarray:
    """(..., 3) centre of the piece's +z face, where the cup grips it."""
    return piece_pos + quat_to_mat(piece_quat)[..., :, 2] * jnp.asarray(half_size)[2]


def shaped_distance(cup_pos, piece_pos, piece_quat, target_pos, attached, half_size) -> jnp.ndarray:
    """(...,) the shaped reward's D: cup to grasp point plus piece to target, then piece to target once
    the piece is held (continuous at the grasp, where the cup is at the grasp point)."""
    to_target = jnp.linalg.norm(piece_pos - target_pos, axis=-1)
    reach = jnp.linalg.norm(cup_pos - grasp_point(piece_pos, piece_quat, half_size), axis=-1)
    return jnp.where(attached, to_target, reach + to_target)
