"""Trajectory smoothing for demonstrations: the paper's centred moving average, applied twice.

Edge handling is a *shrinking* window: near the ends each output sample is the mean of the
samples that exist within +/- window//2 of it (pandas' ``rolling(window, center=True,
min_periods=1)``). So the output has the input's length T, a constant is returned unchanged
everywhere, and the ends are never pulled toward zero as zero-padding ('same' convolution)
would. The price is that the window is lopsided within window//2 (per pass) of each end, so a
sloped signal is biased inward there; demonstrations start and end at rest, where the slope,
and so the bias, is ~0. Two passes equal one pass of a triangular kernel of length
2*window - 1 in the interior, which is why white-noise variance drops by (2W^2 + 1) / (3W^3)
(0.0267 for W = 25) rather than 1/W.

The functions take numpy or JAX arrays and return the same kind, and are jit-, vmap- and
grad-compatible with JAX (the window is a static Python int).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class SmoothingConfig:
    """The paper's setting: a centred 25-sample moving average applied twice."""

    window: int = 25
    passes: int = 2

    def __post_init__(self):
        _check_window(self.window)
        if not isinstance(self.passes, int) or isinstance(self.passes, bool) or self.passes < 1:
            raise ValueError(f"passes must be an int >= 1, got {self.passes!r}")


def _check_window(window) -> None:
    if not isinstance(window, (int, np.integer)) or isinstance(window, bool):
        raise TypeError(f"window must be an int, got {window!r} ({type(window).__name__})")
    if window < 1:
        raise ValueError(f"window must be >= 1 sample, got {window}")
    if window % 2 == 0:
        raise ValueError(
            f"a centred moving average needs an odd window, got {window}; "
            f"use {window - 1} or {window + 1}"
        )


def moving_average(x, window: int = 25):
    """One centred moving-average pass along axis 0 of a (T, ...) array, shrinking at the edges.

    Returns a float array of the same shape (numpy in -> numpy out, JAX in -> JAX out).
    Raises ValueError if window is even, < 1, or longer than T.
    """
    _check_window(window)
    xp = jnp if isinstance(x, jax.Array) else np
    x = xp.asarray(x)
    if x.ndim == 0:
        raise ValueError("moving_average needs a (T, ...) array with a time axis, got a scalar")
    if not xp.issubdtype(x.dtype, xp.floating):
        x = x.astype(jnp.result_type(float) if xp is jnp else np.float64)
    t = x.shape[0]
    if window > t:
        raise ValueError(
            f"window {window} is longer than the sequence (T={t}); use a window <= {t} "
            "(odd), or smooth longer episodes"
        )
    half = window // 2
    pad = [(half, half)] + [(0, 0)] * (x.ndim - 1)
    padded = xp.pad(x, pad)
    # Summing `window` shifted slices (not a cumsum difference) keeps float32 exact enough
    # on long episodes: the cumsum's running total would dominate the rounding error.
    total = padded[0:t]
    for k in range(1, window):
        total = total + padded[k : k + t]
    idx = np.arange(t)
    counts = (np.minimum(idx + half, t - 1) - np.maximum(idx - half, 0) + 1).astype(x.dtype)
    return total / counts.reshape((t,) + (1,) * (x.ndim - 1))


def smooth(x, config: SmoothingConfig = SmoothingConfig()):
    """The paper's smoothing: ``config.passes`` moving-average passes of ``config.window``."""
    for _ in range(config.passes):
        x = moving_average(x, config.window)
    return x
