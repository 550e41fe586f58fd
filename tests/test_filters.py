import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxbench  # noqa: F401  (sets XLA flags before JAX starts)
from mjxbench.demos.filters import SmoothingConfig, moving_average, smooth

W = 25
HALF = W // 2


def test_constant_unchanged_everywhere_including_edges():
    x = np.full((60, 3), 2.5)
    np.testing.assert_allclose(smooth(x), x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(moving_average(x, W), x, rtol=0, atol=1e-12)


def test_length_and_dtype_kept():
    x = np.random.default_rng(0).normal(size=(40, 4)).astype(np.float32)
    y = smooth(x)
    assert y.shape == x.shape and y.dtype == np.float32
    assert moving_average(np.arange(30), 5).dtype == np.float64  # ints become floats


def test_linear_ramp_unchanged_in_interior():
    t = np.arange(100, dtype=np.float64)
    x = np.stack([0.3 * t - 4.0, -2.0 * t], axis=1)
    y = smooth(x)
    # Each pass is exact where its window is whole, so after two passes: [2*HALF, T-2*HALF).
    interior = slice(2 * HALF, 100 - 2 * HALF)
    np.testing.assert_allclose(y[interior], x[interior], atol=1e-9)
    # At the edges the shrunk window biases a slope inward, never toward zero.
    assert y[0, 0] > x[0, 0] and y[-1, 0] < x[-1, 0]
    slopes = np.array([0.3, 2.0])
    assert np.all(np.abs(y[0] - x[0]) <= slopes * HALF)  # less than one half-window of slope


def test_ends_not_biased_toward_zero():
    x = np.full((50, 1), 10.0)
    x[:, 0] += np.linspace(0, 1, 50)
    y = smooth(x)
    assert y[0, 0] > 9.9 and y[-1, 0] > 10.5  # 'same' zero-padded convolution would give ~5


def test_sine_noise_variance_drops_by_triangle_kernel_factor():
    rng = np.random.default_rng(1)
    t = np.arange(4000)
    clean = np.sin(2 * np.pi * t / 2000.0)[:, None] * np.ones((1, 8))
    sigma = 0.1
    noisy = clean + sigma * rng.normal(size=clean.shape)
    y = smooth(noisy)
    interior = slice(2 * HALF, len(t) - 2 * HALF)
    residual = (y - clean)[interior]
    expected = (2 * W**2 + 1) / (3 * W**3)  # sum of squared weights of the 2W-1 triangle
    ratio = residual.var() / sigma**2
    assert ratio == pytest.approx(expected, rel=0.15), (ratio, expected)
    # One pass alone is the box kernel: 1/W.
    one = (moving_average(noisy, W) - clean)[interior].var() / sigma**2
    assert one == pytest.approx(1 / W, rel=0.15)


def test_step_smoothed_symmetrically():
    t, c = 200, 100
    x = np.zeros((t, 1))
    x[c:] = 1.0
    y = smooth(x)[:, 0]
    ks = np.arange(0, 60)
    np.testing.assert_allclose(y[c + ks] + y[c - 1 - ks], 1.0, atol=1e-12)
    assert np.all(np.diff(y) >= -1e-12)  # monotone
    reach = 2 * HALF  # two passes of half-width HALF
    np.testing.assert_allclose(y[: c - reach], 0.0, atol=1e-12)
    np.testing.assert_allclose(y[c + reach :], 1.0, atol=1e-12)
    assert 0.0 < y[c - reach] < 0.01 and 0.4 < y[c - 1] < 0.5


def test_jax_matches_numpy_under_jit_and_vmap():
    x = np.random.default_rng(2).normal(size=(3, 50, 5)).astype(np.float32)
    want = np.stack([smooth(xi) for xi in x])
    f = jax.jit(jax.vmap(smooth))
    got = f(jnp.asarray(x))
    assert isinstance(got, jax.Array) and got.shape == x.shape
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)


def test_float32_long_sequence_stays_accurate():
    x = np.full((20000, 2), 3.0, dtype=np.float32)
    np.testing.assert_allclose(np.asarray(smooth(jnp.asarray(x))), x, atol=1e-5)


@pytest.mark.parametrize(
    "window, match",
    [
        (0, "window must be >= 1"),
        (-3, "window must be >= 1"),
        (24, "odd window, got 24; use 23 or 25"),
    ],
)
def test_bad_window_raises(window, match):
    with pytest.raises(ValueError, match=match):
        moving_average(np.zeros((50, 2)), window)


def test_window_longer_than_sequence_raises():
    with pytest.raises(ValueError, match=r"window 25 is longer than the sequence \(T=10\)"):
        smooth(np.zeros((10, 2)))
    with pytest.raises(TypeError, match="window must be an int"):
        moving_average(np.zeros((50, 2)), 2.5)


def test_config_validates():
    with pytest.raises(ValueError, match="passes must be an int >= 1"):
        SmoothingConfig(passes=0)
    with pytest.raises(ValueError, match="odd window"):
        SmoothingConfig(window=10)
    y = smooth(np.arange(12.0)[:, None], SmoothingConfig(window=3, passes=1))
    np.testing.assert_allclose(y[:3, 0], [0.5, 1.0, 2.0])
