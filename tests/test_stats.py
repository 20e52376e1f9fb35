"""Confidence intervals against hand-computed values and brute-force references."""

import math

import numpy as np
import pytest

from foarjax.evaluation.stats import bootstrap_mean_interval, is_rate, summarize, summarize_metrics, wilson_interval


def _wilson_by_hand(k, n, z):
    # Wilson (1927): roots in p of (p_hat - p)^2 = z^2 p (1 - p) / n, solved as a quadratic
    p_hat = k / n
    a = 1 + z * z / n
    b = -(2 * p_hat + z * z / n)
    c = p_hat * p_hat
    disc = math.sqrt(b * b - 4 * a * c)
    return (-b - disc) / (2 * a), (-b + disc) / (2 * a)


@pytest.mark.parametrize("k,n", [(0, 10), (10, 10), (5, 10), (1, 20), (17, 20), (3, 7)])
def test_wilson_matches_quadratic_roots(k, n):
    low, high = wilson_interval(k, n)
    ref_low, ref_high = _wilson_by_hand(k, n, 1.959963984540054)
    assert low == pytest.approx(max(ref_low, 0.0), abs=1e-12)
    assert high == pytest.approx(min(ref_high, 1.0), abs=1e-12)


def test_wilson_published_values_and_edges():
    # 95 % Wilson intervals as tabulated (e.g. Newcombe 1998, Table I: 0/10 -> 0 to 0.2775)
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.27753, abs=1e-5))
    assert wilson_interval(10, 10) == (pytest.approx(0.72247, abs=1e-5), 1.0)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    # wider at higher confidence
    assert wilson_interval(5, 10, 0.99)[0] < wilson_interval(5, 10, 0.95)[0]
    for bad in [(1, 0), (-1, 5), (6, 5)]:
        with pytest.raises(ValueError):
            wilson_interval(*bad)
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 2, confidence=1.5)


def test_bootstrap_against_loop_reference_and_normal_theory():
    rng = np.random.default_rng(0)
    values = rng.uniform(size=13)
    low, high = bootstrap_mean_interval(values, resamples=2000, seed=5)
    # reference: the same draws, one resample at a time
    draws = np.random.default_rng(5).integers(0, 13, size=(2000, 13))
    means = np.array([values[row].mean() for row in draws])
    assert (low, high) == pytest.approx(tuple(np.quantile(means, [0.025, 0.975])), abs=1e-12)
    assert bootstrap_mean_interval(values, resamples=2000, seed=5) == (low, high)  # seeded
    # large n: close to mean +- 1.96 sd / sqrt(n)
    big = np.random.default_rng(1).binomial(1, 0.3, size=2000).astype(float)
    low, high = bootstrap_mean_interval(big, resamples=4000, seed=0)
    half = 1.959964 * big.std() / math.sqrt(big.size)
    assert low == pytest.approx(big.mean() - half, abs=3e-3) and high == pytest.approx(big.mean() + half, abs=3e-3)


def test_bootstrap_degenerate_and_errors():
    assert bootstrap_mean_interval([0.5]) == (0.5, 0.5)
    assert bootstrap_mean_interval([1.0, 1.0, 1.0]) == (1.0, 1.0)
    with pytest.raises(ValueError, match="no values"):
        bootstrap_mean_interval([])
    with pytest.raises(ValueError, match="non-finite"):
        bootstrap_mean_interval([1.0, np.nan])


def test_summarize_picks_the_method():
    assert is_rate("asr_grasp", [0, 1, 1]) and is_rate("success", [1.0, 0.0])
    assert not is_rate("score", [0, 1]) and not is_rate("asr_grasp", [0.5, 1])
    summary = summarize_metrics({"asr_grasp": np.array([1, 0, 1, 1]), "score": np.array([0, 0.5, 1, 1])})
    assert summary["asr_grasp"]["method"] == "wilson"
    assert (summary["asr_grasp"]["ci_low"], summary["asr_grasp"]["ci_high"]) == pytest.approx(wilson_interval(3, 4))
    assert summary["score"]["method"] == "bootstrap" and summary["score"]["mean"] == pytest.approx(0.625)
    assert 0.0 <= summary["score"]["ci_low"] <= 0.625 <= summary["score"]["ci_high"] <= 1.0
    with pytest.raises(ValueError, match="score"):
        summarize("score", [np.inf])
