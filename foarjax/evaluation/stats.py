"""95 % confidence intervals for evaluation results (numpy only, host side).

Rates (ASR grasp / wipe / peel / place, success): the Wilson score interval, which stays inside [0, 1]
and behaves at 0 % and 100 % where the normal approximation collapses to a point. Mean scores (the
wipe score in {0, 0.5, 1}, the peeled fraction, segment statistics): the percentile bootstrap of the
mean, seeded and vectorized, which needs no normality and never leaves the observed range. Choice and
reasons: docs/decisions/evaluation.md.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

RATE_NAMES = ("success", "placed", "protective_stop", "ft_fault", "action_fault")


def _z(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return NormalDist().inv_cdf(0.5 + confidence / 2.0)


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval (low, high) for a binomial rate ``successes / trials``."""
    if trials < 1:
        raise ValueError(f"wilson_interval: need at least one trial, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: successes must be in [0, {trials}], got {successes}")
    z = _z(confidence)
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials))
    # At 0 and n successes the bounds are exactly 0 and 1; the formula leaves a rounding residue there.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def bootstrap_mean_interval(values, confidence: float = 0.95, *, resamples: int = 10_000,
                            seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval (low, high) of the mean of ``values`` (n,), ``resamples`` draws
    with replacement from ``numpy.random.default_rng(seed)``; a single value gives (value, value)."""
    x = _values("bootstrap_mean_interval", values)
    _z(confidence)
    if resamples < 1:
        raise ValueError(f"bootstrap_mean_interval: resamples must be >= 1, got {resamples}")
    index = np.random.default_rng(seed).integers(0, x.size, size=(resamples, x.size))
    means = x[index].mean(axis=1)
    low, high = np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(low), float(high)


def _values(where: str, values) -> np.ndarray:
    x = np.asarray(values, np.float64).reshape(-1)
    if x.size == 0:
        raise ValueError(f"{where}: no values")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{where}: {int(np.sum(~np.isfinite(x)))} non-finite value(s)")
    return x


def is_rate(name: str, values) -> bool:
    """A success-rate metric: named asr_* or in ``RATE_NAMES``, with every value 0 or 1."""
    x = np.asarray(values, np.float64)
    return (name.startswith("asr_") or name in RATE_NAMES) and bool(np.all((x == 0) | (x == 1)))


def summarize(name: str, values, confidence: float = 0.95, *, seed: int = 0) -> dict:
    """{"mean", "std", "ci_low", "ci_high", "n", "method"} of one per-episode metric (n,)."""
    x = _values(name, values)
    if is_rate(name, x):
        low, high = wilson_interval(int(x.sum()), x.size, confidence)
        method = "wilson"
    else:
        low, high = bootstrap_mean_interval(x, confidence, seed=seed)
        method = "bootstrap"
    return {"mean": float(x.mean()), "std": float(x.std()), "ci_low": low, "ci_high": high, "n": int(x.size),
            "confidence": confidence, "method": method}


def summarize_metrics(metrics: dict, confidence: float = 0.95, *, seed: int = 0) -> dict:
    """``summarize`` for every metric of a dict of per-episode arrays (n,) each."""
    return {name: summarize(name, values, confidence, seed=seed) for name, values in sorted(metrics.items())}
