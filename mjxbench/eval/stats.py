"""Confidence intervals for success rates, and rliable-style aggregates across training seeds.

Host-side numpy: these run once per evaluation on at most a few thousand booleans that have
already left the device, so jit would only add compile time.

Two sources of uncertainty, two tools:
- within one trained policy, the rollouts are Bernoulli draws: `wilson_interval` /
  `beta_posterior_interval` / `rate_with_ci` (Wilson keeps ~nominal coverage at the 0/n and
  n/n rates that small robot evaluations often hit, where the normal approximation collapses);
- across training seeds, the policies themselves vary: `aggregate_seeds` (mean, IQM, median
  with stratified bootstrap intervals, after Agarwal et al. 2021, "Deep RL at the Edge of the
  Statistical Precipice").
"""

from __future__ import annotations

import numbers

import numpy as np
from scipy import stats as sps


def wilson_interval(successes, n, confidence: float = 0.95):
    """Wilson score interval for a binomial proportion.

    `successes` and `n` are integers or broadcastable integer arrays; returns `(lo, hi)` as
    floats (or arrays). n = 0 gives (0, 1): no rollouts, no information.
    """
    z = _z(confidence)
    s, n = _check_counts(successes, n)
    z2 = z * z
    with np.errstate(divide="ignore", invalid="ignore"):
        p = s / n
        denom = 1.0 + z2 / n
        centre = (p + z2 / (2.0 * n)) / denom
        half = z / denom * np.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n))
    # At s = 0 (s = n) the bound is exactly 0 (1) in closed form; set it so rounding can't
    # produce -1e-17 or a bound that excludes the observed rate.
    lo = np.where((n == 0) | (s == 0), 0.0, np.clip(centre - half, 0.0, 1.0))
    hi = np.where((n == 0) | (s == n), 1.0, np.clip(centre + half, 0.0, 1.0))
    return _scalar_or_array(lo), _scalar_or_array(hi)


def beta_posterior_interval(successes, n, confidence: float = 0.95, prior=(1.0, 1.0)):
    """Equal-tailed credible interval of the Beta(prior[0] + s, prior[1] + n - s) posterior.

    The default uniform prior gives a lower bound above 0 even at 0 successes (it is an
    equal-tailed interval); pass prior=(0.5, 0.5) for Jeffreys.
    """
    _check_confidence(confidence)
    s, n = _check_counts(successes, n)
    a0, b0 = _check_prior(prior)
    tail = (1.0 - confidence) / 2.0
    a, b = a0 + s, b0 + n - s
    lo = sps.beta.ppf(tail, a, b)
    hi = sps.beta.ppf(1.0 - tail, a, b)
    return _scalar_or_array(lo), _scalar_or_array(hi)


def rate_with_ci(outcomes, confidence: float = 0.95) -> dict:
    """Success rate of one stage from per-rollout outcomes, with its Wilson interval.

    Returns {"rate", "ci": [lo, hi], "n", "successes", "confidence"}; this is the per-stage
    block of the evaluator's result JSON.
    """
    x = np.asarray(outcomes)
    if x.ndim != 1:
        raise ValueError(
            f"outcomes must be a 1-D array of per-rollout booleans; got shape {x.shape}. "
            "Flatten the batch axes, or call rate_with_ci once per stage."
        )
    if x.size == 0:
        raise ValueError("outcomes is empty: a success rate needs at least one rollout")
    if x.dtype != np.bool_ and not np.isin(x, (0, 1)).all():
        bad = x[~np.isin(x, (0, 1))][:5]
        raise ValueError(
            f"outcomes must be booleans (or 0/1); got values such as {bad.tolist()}. "
            "Threshold your metric into success flags first."
        )
    successes = int(np.count_nonzero(x))
    n = int(x.size)
    lo, hi = wilson_interval(successes, n, confidence)
    return {
        "rate": successes / n,
        "ci": [lo, hi],
        "n": n,
        "successes": successes,
        "confidence": float(confidence),
    }


def paired_test(a, b) -> dict:
    """Two policies' per-rollout outcomes on the same placements: {"only_a", "only_b", "p"}.

    Rollouts of two policies on one placement are not independent draws, so the comparison is on
    the discordant placements (one succeeded, the other failed): the exact two-sided McNemar test,
    a binomial test of only_a against only_a + only_b. The rates' intervals can overlap while the
    pairs still separate the policies.
    """
    x, y = np.asarray(a), np.asarray(b)
    if x.ndim != 1 or x.shape != y.shape:
        raise ValueError(f"paired outcomes need two 1-D arrays over the same placements; got shapes {x.shape} and {y.shape}")
    x, y = x.astype(bool), y.astype(bool)
    only_a, only_b = int((x & ~y).sum()), int((~x & y).sum())
    p = float(sps.binomtest(only_a, only_a + only_b).pvalue) if only_a + only_b else 1.0
    return {"only_a": only_a, "only_b": only_b, "p": p}


def aggregate_seeds(per_seed_rates, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0) -> dict:
    """Aggregate success rates over training seeds (and tasks), rliable style.

    `per_seed_rates` has shape (n_seeds,) or (n_seeds, n_tasks), values in [0, 1]. Returns
    {"mean", "iqm", "median", "mean_ci", "iqm_ci", "n_seeds", "n_tasks"}. IQM is the mean of
    the middle 50% of all seed x task scores (scipy trim_mean(., 0.25); with fewer than 4
    scores nothing is trimmed, so it equals the mean). The median is also taken over all
    scores (rliable's median is over per-task means, which is just the mean for one task).
    Intervals are percentile intervals of a stratified bootstrap: seeds are resampled with
    replacement independently within each task, `n_boot` times, from
    `np.random.default_rng(seed)`, so the same call gives the same interval.
    """
    _check_confidence(confidence)
    x = _check_scores(per_seed_rates)
    if isinstance(n_boot, bool) or not isinstance(n_boot, numbers.Integral) or n_boot < 1:
        raise ValueError(f"n_boot must be a positive integer (e.g. 2000); got {n_boot!r}")
    n_seeds, n_tasks = x.shape
    rng = np.random.default_rng(seed)
    runs = rng.integers(0, n_seeds, size=(int(n_boot), n_seeds, n_tasks))
    # Pairing each resampled run index with its own task column is what makes it stratified.
    boot = x[runs, np.arange(n_tasks)].reshape(int(n_boot), -1)
    q = 100.0 * np.array([(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0])
    mean_ci = np.percentile(boot.mean(axis=1), q)
    iqm_ci = np.percentile(sps.trim_mean(boot, 0.25, axis=1), q)
    flat = x.ravel()
    return {
        "mean": float(flat.mean()),
        "iqm": float(sps.trim_mean(flat, 0.25)),
        "median": float(np.median(flat)),
        "mean_ci": [float(v) for v in mean_ci],
        "iqm_ci": [float(v) for v in iqm_ci],
        "n_seeds": n_seeds,
        "n_tasks": n_tasks,
    }


def _z(confidence: float) -> float:
    _check_confidence(confidence)
    return float(sps.norm.ppf(0.5 + confidence / 2.0))


def _check_confidence(confidence) -> None:
    if isinstance(confidence, bool) or not isinstance(confidence, numbers.Real) or not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence must be a number in (0, 1), e.g. 0.95; got {confidence!r}")


def _check_counts(successes, n) -> tuple[np.ndarray, np.ndarray]:
    s_arr = _as_counts(successes, "successes")
    n_arr = _as_counts(n, "n")
    s_arr, n_arr = np.broadcast_arrays(s_arr, n_arr)
    if (n_arr < 0).any():
        raise ValueError(f"n must be >= 0 (number of rollouts); got {n_arr[n_arr < 0].ravel()[0]}")
    if (s_arr < 0).any():
        raise ValueError(f"successes must be >= 0; got {s_arr[s_arr < 0].ravel()[0]}")
    over = s_arr > n_arr
    if over.any():
        raise ValueError(
            f"successes must be <= n; got successes={s_arr[over].ravel()[0]} with "
            f"n={n_arr[over].ravel()[0]} (swapped arguments?)"
        )
    return s_arr.astype(np.float64), n_arr.astype(np.float64)


def _as_counts(value, name: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype == np.bool_ or arr.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be an integer count; got {value!r} (dtype {arr.dtype})")
    if arr.dtype.kind == "f" and not (np.isfinite(arr) & (arr == np.round(arr))).all():
        raise ValueError(f"{name} must be a whole number of rollouts; got {value!r}")
    return arr


def _check_prior(prior) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in prior)
    except (TypeError, ValueError):
        raise ValueError(
            f"prior must be a pair (alpha, beta) of positive numbers, e.g. (1, 1); got {prior!r}"
        ) from None
    if not (np.isfinite([a, b]).all() and a > 0 and b > 0):
        raise ValueError(f"prior must be a pair (alpha, beta) of positive numbers, e.g. (1, 1); got {prior!r}")
    return a, b


def _check_scores(per_seed_rates) -> np.ndarray:
    try:
        x = np.asarray(per_seed_rates, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"per_seed_rates must be a numeric array of shape (n_seeds,) or (n_seeds, n_tasks); got {per_seed_rates!r}"
        ) from None
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.size == 0:
        raise ValueError(
            "per_seed_rates must have shape (n_seeds,) or (n_seeds, n_tasks) with at least one "
            f"entry; got shape {np.shape(per_seed_rates)}"
        )
    if not np.isfinite(x).all():
        raise ValueError("per_seed_rates contains NaN or inf; drop the failed seeds explicitly instead")
    if x.min() < 0.0 or x.max() > 1.0:
        raise ValueError(
            f"per_seed_rates must be success rates in [0, 1]; got values in [{x.min()}, {x.max()}] "
            "(percentages? divide by 100)"
        )
    return x


def _scalar_or_array(x: np.ndarray):
    return float(x) if np.ndim(x) == 0 else np.asarray(x, dtype=np.float64)
