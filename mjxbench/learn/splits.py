"""The one train/validation split of demonstrations: by whole episodes, so no validation step has a
neighbour in training. The RL learners (`mjxbench.learn.demos.DemoSteps.split`) and the VLA heads
(`mjxbench.vla.data.Frames.split`) both call it, so one seed holds out the same episodes for both.
"""

from __future__ import annotations

import numpy as np


def episode_split(n_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(training, validation) episode indices, each sorted; round(val_fraction * n) held out, at least
    one and never all of them. Validation is empty when val_fraction is 0 or there is one episode."""
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction={val_fraction} must be in [0, 1)")
    if n_episodes < 1:
        raise ValueError(f"a train/validation split needs >= 1 episode, got {n_episodes}; collect demonstrations")
    n_val = 0 if val_fraction == 0 or n_episodes < 2 else min(n_episodes - 1, max(1, round(val_fraction * n_episodes)))
    order = np.random.default_rng(seed).permutation(n_episodes)
    return np.sort(order[n_val:]), np.sort(order[:n_val])
