import math

import numpy as np
import pytest
from scipy import optimize

from mjxbench.eval.stats import aggregate_seeds, beta_posterior_interval, paired_test, rate_with_ci, wilson_interval

Z95 = 1.959963984540054  # standard normal 97.5% quantile


def wilson_by_score_test(s, n, z=Z95):
    """Wilson interval as the set of p the score test does not reject: |s/n - p| <= z sqrt(p(1-p)/n).

    Found by root finding, so it shares no algebra with the closed form under test.
    """
    phat = s / n
    # g < 0 strictly inside the interval; keep the bracket's inner end off p = 0 and p = 1,
    # which are roots of g too when s = 0 or s = n.
    mid = min(max(phat, 1e-9), 1 - 1e-9)

    def g(p):
        return (phat - p) ** 2 - z * z * p * (1 - p) / n

    lo = 0.0 if s == 0 else optimize.brentq(g, 1e-15, mid, xtol=1e-14)
    hi = 1.0 if s == n else optimize.brentq(g, mid, 1 - 1e-15, xtol=1e-14)
    return lo, hi


@pytest.mark.parametrize(
    "s, n, published",
    [
        # 4-decimal values as tabulated for the Wilson score interval (e.g. Newcombe 1998,
        # Brown, Cai & DasGupta 2001): 0/50 upper bound z^2/(n+z^2), 50/50 lower n/(n+z^2).
        (0, 50, (0.0, 0.0713)),
        (25, 50, (0.3664, 0.6336)),
        (50, 50, (0.9287, 1.0)),
        (81, 263, (0.2553, 0.3662)),  # Newcombe (1998) example 81/263
    ],
)
def test_wilson_matches_score_test_and_published(s, n, published):
    lo, hi = wilson_interval(s, n)
    ref_lo, ref_hi = wilson_by_score_test(s, n)
    assert lo == pytest.approx(ref_lo, abs=1e-10)
    assert hi == pytest.approx(ref_hi, abs=1e-10)
    assert (round(lo, 4), round(hi, 4)) == pytest.approx(published, abs=1.5e-4)


def test_wilson_edges_exact_and_other_confidence():
    lo, hi = wilson_interval(0, 50)
    assert lo == 0.0 and hi == pytest.approx(Z95**2 / (50 + Z95**2), rel=1e-12)
    lo, hi = wilson_interval(50, 50)
    assert hi == 1.0 and lo == pytest.approx(50 / (50 + Z95**2), rel=1e-12)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    z90 = 1.6448536269514722
    lo90, hi90 = wilson_interval(7, 20, confidence=0.90)
    assert (lo90, hi90) == pytest.approx(wilson_by_score_test(7, 20, z90), abs=1e-10)
    lo95, hi95 = wilson_interval(7, 20)
    assert lo95 < lo90 < 7 / 20 < hi90 < hi95


def test_wilson_vectorised_matches_scalar():
    s = np.array([0, 3, 10, 20])
    lo, hi = wilson_interval(s, 20)
    assert lo.shape == hi.shape == (4,)
    for i, k in enumerate(s):
        assert (lo[i], hi[i]) == pytest.approx(wilson_interval(int(k), 20), abs=1e-15)


def test_wilson_coverage_is_near_nominal():
    # Wilson's exact coverage at n = 50 oscillates between about 0.935 (p = 0.5) and 0.97
    # (p = 0.1); a Wald interval would fall to ~0.88 at p = 0.1.
    rng = np.random.default_rng(0)
    n, draws = 50, 4000
    for p in (0.1, 0.3, 0.5, 0.8):
        k = rng.binomial(n, p, size=draws)
        lo, hi = wilson_interval(k, n)
        coverage = np.mean((lo <= p) & (p <= hi))
        assert abs(coverage - 0.95) < 0.025, (p, coverage)


def test_beta_posterior_closed_forms():
    # Uniform prior: 0/50 -> Beta(1, 51), CDF 1 - (1-x)^51; 50/50 -> Beta(51, 1), CDF x^51.
    lo, hi = beta_posterior_interval(0, 50)
    assert lo == pytest.approx(1 - 0.975 ** (1 / 51), rel=1e-9)
    assert hi == pytest.approx(1 - 0.025 ** (1 / 51), rel=1e-9)
    lo, hi = beta_posterior_interval(50, 50)
    assert lo == pytest.approx(0.025 ** (1 / 51), rel=1e-9)
    assert hi == pytest.approx(0.975 ** (1 / 51), rel=1e-9)
    lo, hi = beta_posterior_interval(25, 50)
    assert lo + hi == pytest.approx(1.0, abs=1e-12) and 0.36 < lo < 0.37
    # n = 0 returns the prior's own interval: uniform -> [0.025, 0.975].
    assert beta_posterior_interval(0, 0) == pytest.approx((0.025, 0.975), abs=1e-12)
    # Jeffreys prior Beta(0.5, 0.5) with 1/1: posterior Beta(1.5, 0.5), differs from uniform.
    assert beta_posterior_interval(1, 1, prior=(0.5, 0.5)) != pytest.approx(beta_posterior_interval(1, 1))


def test_rate_with_ci():
    out = rate_with_ci(np.array([True, False, True, True]))
    assert out["rate"] == 0.75 and out["n"] == 4 and out["successes"] == 3
    assert out["ci"] == pytest.approx(list(wilson_interval(3, 4)))
    assert isinstance(out["ci"][0], float) and out["confidence"] == 0.95
    assert rate_with_ci([0, 1, 1, 0, 0])["successes"] == 2


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: wilson_interval(5, 3), "successes must be <= n"),
        (lambda: wilson_interval(-1, 3), "successes must be >= 0"),
        (lambda: wilson_interval(1, -3), "n must be >= 0"),
        (lambda: wilson_interval(1.5, 3), "whole number"),
        (lambda: wilson_interval(1, 3, confidence=95), r"confidence must be a number in \(0, 1\)"),
        (lambda: wilson_interval(1, 3, confidence=1.0), "confidence"),
        (lambda: beta_posterior_interval(1, 3, prior=(0, 1)), "prior must be a pair"),
        (lambda: beta_posterior_interval(4, 3), "successes must be <= n"),
        (lambda: rate_with_ci([]), "empty"),
        (lambda: rate_with_ci(np.zeros((2, 3), bool)), "1-D"),
        (lambda: rate_with_ci([0.2, 0.9]), "booleans"),
        (lambda: aggregate_seeds([50.0, 80.0]), "percentages"),
        (lambda: aggregate_seeds([0.5, float("nan")]), "NaN"),
        (lambda: aggregate_seeds(np.zeros((2, 2, 2))), "shape"),
        (lambda: aggregate_seeds([]), "shape"),
        (lambda: aggregate_seeds([0.5], n_boot=0), "n_boot"),
    ],
)
def test_bad_inputs_raise_clear_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_iqm_hand_computed():
    # 8 scores; trim 2 from each end of the sorted list
    # [0.1, 0.2, | 0.3, 0.4, 0.5, 0.6, | 0.9, 1.0] -> mean of the middle four = 0.45.
    x = np.array([0.9, 0.1, 0.5, 1.0, 0.3, 0.6, 0.2, 0.4])
    out = aggregate_seeds(x, n_boot=200)
    assert out["iqm"] == pytest.approx(0.45, abs=1e-12)
    assert out["mean"] == pytest.approx(0.5, abs=1e-12)
    assert out["median"] == pytest.approx(0.45, abs=1e-12)
    assert (out["n_seeds"], out["n_tasks"]) == (8, 1)
    # The same 8 scores as 4 seeds x 2 tasks give the same point estimates.
    out2 = aggregate_seeds(x.reshape(4, 2), n_boot=200)
    assert out2["iqm"] == pytest.approx(0.45) and (out2["n_seeds"], out2["n_tasks"]) == (4, 2)


def test_bootstrap_deterministic_with_seed():
    x = np.random.default_rng(3).uniform(size=(10, 3))
    a = aggregate_seeds(x, seed=7)
    b = aggregate_seeds(x, seed=7)
    c = aggregate_seeds(x, seed=8)
    assert a == b
    assert a["mean_ci"] != c["mean_ci"]
    assert a["mean_ci"][0] <= a["mean"] <= a["mean_ci"][1]
    assert a["iqm_ci"][0] <= a["iqm"] <= a["iqm_ci"][1]
    assert all(isinstance(v, float) for v in (*a["mean_ci"], *a["iqm_ci"]))


def test_bootstrap_is_stratified_by_task():
    # Each task is constant across seeds, so resampling seeds within a task never changes the
    # scores: a stratified bootstrap has zero width, an unstratified one would not.
    x = np.column_stack([np.zeros(6), np.ones(6)])
    out = aggregate_seeds(x, n_boot=500)
    assert out["mean_ci"] == [0.5, 0.5]
    assert out["iqm_ci"] == [0.5, 0.5]


def test_bootstrap_interval_width_shrinks_with_seeds():
    rng = np.random.default_rng(1)
    few = aggregate_seeds(rng.uniform(0.4, 0.8, size=5))
    many = aggregate_seeds(rng.uniform(0.4, 0.8, size=80))
    width = lambda o: o["mean_ci"][1] - o["mean_ci"][0]
    assert width(many) < width(few)
    assert not math.isclose(width(few), 0.0)


def test_paired_test_counts_only_the_discordant_placements():
    a = np.array([1, 1, 1, 0, 0, 1], bool)
    b = np.array([1, 0, 0, 0, 1, 1], bool)
    out = paired_test(a, b)
    assert (out["only_a"], out["only_b"]) == (2, 1)
    assert out["p"] == pytest.approx(1.0)  # 2 of 3 discordant pairs: no evidence
    # Ten placements only A succeeds on and none only B: p = 2 * 0.5**10, whatever the agreeing ones.
    lopsided = paired_test(np.r_[np.ones(10), np.ones(40)], np.r_[np.zeros(10), np.ones(40)])
    assert lopsided == {"only_a": 10, "only_b": 0, "p": pytest.approx(2 * 0.5**10)}
    assert paired_test(a, a) == {"only_a": 0, "only_b": 0, "p": 1.0}
    with pytest.raises(ValueError, match="same placements"):
        paired_test(a, b[:-1])


def test_modality_table_pairs_each_arm_with_the_first():
    from mjxbench.bench.modality import arm_row, table

    def result(place):
        n = len(place)
        rates = {s: {"rate": float(np.mean(place)), "ci": [0.0, 1.0], "n": n} for s in ("pickup", "place", "align")}
        return {**rates, "final_train_loss": 0.1, "final_val_loss": 0.2,
                "per_rollout": {s: list(place) for s in ("pickup", "place", "align")}}

    rows = [arm_row("default", 10, result([True] * 2 + [False] * 8)), arm_row("object+target", 28, result([True] * 10))]
    md = table({"learner": "pi0", "scene": "desk", "n_demos": 30, "rows": rows})
    assert md.splitlines()[2].endswith("| - |")
    assert "place 0 / 8 (p=0.01), align 0 / 8 (p=0.01)" in md.splitlines()[3]
