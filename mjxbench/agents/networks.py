"""The RL baselines' networks: three fully connected layers with ReLU between them, as in the paper
(two hidden layers and the output layer); the Q-network can be dueling. Their inputs are
mjxbench.learn.features; their normalisers mjxbench.learn.normalize.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn


def _check_hidden(hidden: Sequence[int]) -> tuple[int, ...]:
    hidden = tuple(hidden)
    if not hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in hidden):
        raise ValueError(f"hidden={hidden!r} must be a non-empty tuple of positive ints, e.g. (256, 256)")
    return hidden


class MLP(nn.Module):
    """len(hidden) + 1 Dense layers, ReLU between them; the paper's 3 layers is hidden=(h, h)."""

    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x):
        for width in _check_hidden(self.hidden):
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class QNetwork(nn.Module):
    """Q(o, .) over the discrete actions; `dueling` splits the last layer into V and A heads."""

    num_actions: int
    hidden: Sequence[int] = (256, 256)
    dueling: bool = False

    @nn.compact
    def __call__(self, x):
        if not self.dueling:
            return MLP(self.hidden, self.num_actions)(x)
        for width in _check_hidden(self.hidden):
            x = nn.relu(nn.Dense(width)(x))
        value = nn.Dense(1, name="value")(x)
        advantage = nn.Dense(self.num_actions, name="advantage")(x)
        # Subtracting the mean advantage makes V and A identifiable (Wang et al. 2016).
        return value + advantage - advantage.mean(axis=-1, keepdims=True)
