"""95 % intervals that hold: score intervals for rates, the bootstrap for continuous scores.

A percentile bootstrap of a rate with no events in the sample resamples only zeros and gives
``0.000 [0.000, 0.000]``: no 95 % interval, since 0 of 50 episodes is compatible with a true
rate up to ≈ 7 %. Rates (per-episode values that are all 0 or 1) therefore get

- the Wilson score interval (scipy's ``binomtest(...).proportion_ci(method="wilson")``), and
- for paired rate differences (the same episodes under two variants) Newcombe's hybrid score
  interval for paired proportions (Newcombe 1998, *Stat. Med.* 17:2635, method 10), which
  has non-zero width when every pair ties;

continuous scores keep the percentile bootstrap of the mean. `n_for_half_width` says how many
paired episodes a contrast needs for a given half-width; for rates it uses the upper Wilson
bound of the discordance rate when no pair disagreed, so it exists at 0 events too.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import binomtest, norm

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 2000
_Z = float(norm.ppf(0.5 + CONFIDENCE / 2))


def is_rate(values: np.ndarray) -> bool:
    """Whether `values` (n,) are the outcomes of a rate: non-empty and every value 0 or 1."""
    values = np.asarray(values, np.float64)
    return len(values) > 0 and bool(np.all((values == 0.0) | (values == 1.0)))


def wilson_interval(events: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion `events` / `n`; (nan, nan) for n = 0."""
    if n == 0:
        return float("nan"), float("nan")
    ci = binomtest(int(events), int(n)).proportion_ci(CONFIDENCE, method="wilson")
    return float(ci.low), float(ci.high)


def newcombe_paired_interval(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """95 % interval of the paired difference of proportions mean(a) − mean(b).

    a, b: (n,) 0/1 outcomes of the same n units under two conditions. Newcombe's method 10:
    Wilson intervals of both proportions combined with the (continuity-corrected) phi
    correlation of the pairs.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    n = len(a)
    if n == 0:
        return float("nan"), float("nan")
    both = float(np.sum((a == 1) & (b == 1)))
    only_a = float(np.sum((a == 1) & (b == 0)))
    only_b = float(np.sum((a == 0) & (b == 1)))
    neither = n - both - only_a - only_b
    p1, p2 = (both + only_a) / n, (both + only_b) / n
    l1, u1 = wilson_interval(int(both + only_a), n)
    l2, u2 = wilson_interval(int(both + only_b), n)
    denom = (both + only_a) * (neither + only_b) * (both + only_b) * (neither + only_a)
    # Newcombe's phi with his continuity correction: a positive cross-product difference
    # counts only beyond n/2, so that ties (no discordant pairs) do not shrink the interval
    cross = both * neither - only_a * only_b
    cross = cross - n / 2 if cross > n / 2 else min(cross, 0.0)
    phi = cross / math.sqrt(denom) if denom > 0 else 0.0
    lower = (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2
    upper = (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2
    diff = p1 - p2
    return diff - math.sqrt(max(lower, 0.0)), diff + math.sqrt(max(upper, 0.0))


def bootstrap_ci(
    values: np.ndarray, rng: np.random.Generator, resamples: int = BOOTSTRAP_RESAMPLES
) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the mean of `values` (n,); (nan, nan) if empty."""
    values = np.asarray(values, np.float64)
    if len(values) == 0:
        return float("nan"), float("nan")
    idx = rng.integers(0, len(values), (resamples, len(values)))
    means = values[idx].mean(1)
    lo, hi = np.percentile(means, [100 * (1 - CONFIDENCE) / 2, 100 * (1 + CONFIDENCE) / 2])
    return float(lo), float(hi)


def mean_interval(values: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """95 % interval of the mean of `values` (n,): Wilson for a rate, else the bootstrap."""
    values = np.asarray(values, np.float64)
    if is_rate(values):
        return wilson_interval(int(values.sum()), len(values))
    return bootstrap_ci(values, rng)


def paired_interval(a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """95 % interval of mean(a − b) over pairs (n,): Newcombe for two rates, else the
    bootstrap of the differences."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if is_rate(a) and is_rate(b):
        return newcombe_paired_interval(a, b)
    return bootstrap_ci(a - b, rng)


def n_for_half_width(a: np.ndarray, b: np.ndarray, half_width: float) -> int | None:
    """Paired n for a 95 % interval of mean(a − b) of half-width `half_width` (normal
    approximation, z²·var / h²). For rates the per-pair variance is p₊ + p₋ − (p₊ − p₋)² with
    p₊ / p₋ the discordant shares; with no discordant pair it is bounded by the upper Wilson
    bound of the discordance rate. None for continuous scores with no spread (every pair tied
    exactly) or no pairs."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    n = len(a)
    if n == 0:
        return None
    if is_rate(a) and is_rate(b):
        plus = float(np.mean((a == 1) & (b == 0)))
        minus = float(np.mean((a == 0) & (b == 1)))
        var = plus + minus - (plus - minus) ** 2
        if plus + minus == 0.0:
            var = wilson_interval(0, n)[1]
    else:
        d = a - b
        var = float(d.var(ddof=1)) if n > 1 else float("nan")
        if not np.isfinite(var) or var == 0.0:
            return None
    return math.ceil(_Z**2 * var / half_width**2)


__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "CONFIDENCE",
    "bootstrap_ci",
    "is_rate",
    "mean_interval",
    "n_for_half_width",
    "newcombe_paired_interval",
    "paired_interval",
    "wilson_interval",
]
