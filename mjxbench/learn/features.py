"""The RL baselines' observation vector, built alike from a live env observation and a stored demonstration.

Observation (paper, Methodology): o_t = [f_t, q_t, s_t] — wrist force/torque (6), joint state
(arm q and qdot, 2n, plus the suction command the arm is holding, 1) and object state (panel
pose, 7). The suction command is part of the tool's joint state: without it the moment after
"suction on" looks exactly like the moment before, so no Markov policy could both switch the
cup on and then lift. The same vector is built from a live env observation (`obs_features`)
and from a stored demonstration (`episode_features`), so policies see at test time exactly what
they were trained on.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

SUCTION_COLUMN = 6  # of action/ee_delta: > 0 means the cup is commanded on after that step


def feature_size(n_joints: int) -> int:
    return 6 + 2 * n_joints + 1 + 7


def object_pose(features, n_joints: int):
    """(..., 7) the panel pose columns of observation vectors (with or without image features after them)."""
    end = feature_size(n_joints)
    return features[..., end - 7:end]


def obs_features(obs: dict, image: jax.Array | None = None) -> jax.Array:
    """(F,) observation vector of one env observation dict (env.reset/step `.obs`); ``image``: pooled
    backbone features of its agent view (D,), appended last (an agent trained with image features)."""
    parts = [obs["force"], obs["joints"], obs["suction"][:1], obs["object"]]
    return jnp.concatenate(parts + ([] if image is None else [image])).astype(jnp.float32)


def suction_command(episode) -> np.ndarray:
    """(T,) suction command in force at each stored observation (the episode's obs/suction)."""
    return np.asarray(episode["obs/suction"][:, 0], np.float32)


def episode_features(episode) -> np.ndarray:
    """(T, F) observation vectors of a stored demonstration (mjxbench.demos.dataset.Episode)."""
    return np.concatenate(
        [
            episode["obs/force"],
            episode["obs/joints"],
            suction_command(episode)[:, None],
            episode["obs/object"],
        ],
        axis=1,
    ).astype(np.float32)
