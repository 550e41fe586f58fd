"""Quaternion helpers in jnp (MuJoCo's w, x, y, z order), usable under jit and vmap."""

import jax.numpy as jnp


def quat_mul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: jnp.ndarray) -> jnp.ndarray:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def quat_from_axis_angle(axis_angle: jnp.ndarray) -> jnp.ndarray:
    angle = jnp.linalg.norm(axis_angle, axis=-1, keepdims=True)
    safe = jnp.where(angle > 1e-9, angle, 1.0)
    axis = jnp.where(angle > 1e-9, axis_angle / safe, 0.0)
    return jnp.concatenate([jnp.cos(angle / 2), axis * jnp.sin(angle / 2)], axis=-1)


def quat_to_axis_angle(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation vector of q, taking the short way round (w >= 0)."""
    q = jnp.where(q[..., :1] < 0, -q, q)
    sin_half = jnp.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * jnp.arctan2(sin_half, q[..., :1])
    scale = jnp.where(sin_half > 1e-9, angle / jnp.where(sin_half > 1e-9, sin_half, 1.0), 2.0)
    return q[..., 1:] * scale


def quat_angle(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Angle (rad) of the rotation taking a to b."""
    dot = jnp.abs(jnp.sum(a * b, axis=-1))
    return 2 * jnp.arccos(jnp.clip(dot, 0.0, 1.0))


def yaw_quat(yaw: jnp.ndarray) -> jnp.ndarray:
    zeros = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), zeros, zeros, jnp.sin(yaw / 2)], axis=-1)


def quat_to_mat(q: jnp.ndarray) -> jnp.ndarray:
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def mat_to_quat(m: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix to a unit quaternion with w >= 0 (branch-free, safe under jit)."""
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    candidates = jnp.stack(
        [
            jnp.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            jnp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            jnp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
            jnp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
        ],
        axis=-2,
    )
    # The candidate with the largest diagonal term is numerically best conditioned.
    diag = jnp.stack(
        [trace, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], axis=-1
    )
    best = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)
