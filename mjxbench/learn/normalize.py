"""The one normaliser of learned inputs and outputs, for the RL agents and the VLA heads alike.

`Normalizer(center, scale)` maps x to (x - center) / scale per dimension; a pytree stored with a
policy's params (artifacts name its leaves `.center` / `.scale`). `fit` takes either statistic:

- "mean_std" (the RL agents): center = mean, scale = std;
- "quantile" (openpi's choice for the VLA heads): the 1st/99th percentiles map to -1/+1.

Either way each scale has a floor, `min_scale`: a dimension that barely moves in the training
data (a fixed quaternion component, an unused rotation axis) would otherwise blow small
deviations up without bound at test time.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

STATISTICS = ("mean_std", "quantile")


class Normalizer(NamedTuple):
    center: jax.Array
    scale: jax.Array

    @classmethod
    def identity(cls, dim: int) -> Normalizer:
        return cls(center=jnp.zeros((dim,), jnp.float32), scale=jnp.ones((dim,), jnp.float32))

    @classmethod
    def fit(cls, data, stat: Literal["mean_std", "quantile"] = "mean_std", min_scale: float = 1e-3) -> Normalizer:
        """Statistics over every axis but the last of `data` (e.g. all steps of all episodes)."""
        if stat not in STATISTICS:
            raise ValueError(f"Normalizer.fit: stat={stat!r}; use one of {STATISTICS}")
        if not min_scale > 0:
            raise ValueError(f"Normalizer.fit: min_scale={min_scale} must be > 0")
        x = np.asarray(data, np.float64).reshape(-1, np.shape(data)[-1])
        if x.shape[0] < 2:
            raise ValueError(f"need at least 2 samples to fit a normaliser, got {x.shape[0]}")
        if stat == "mean_std":
            center, scale = x.mean(0), x.std(0)
        else:
            q01, q99 = np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0)
            center, scale = (q01 + q99) / 2, (q99 - q01) / 2
        return cls(jnp.asarray(center, jnp.float32), jnp.asarray(np.maximum(scale, min_scale), jnp.float32))

    def normalize(self, x):
        return (x - self.center) / self.scale

    def unnormalize(self, z):
        return z * self.scale + self.center
