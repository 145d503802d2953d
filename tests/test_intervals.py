"""Intervals that hold at rates of 0 and 1: Wilson, Newcombe's paired interval, coverage."""

from __future__ import annotations

import numpy as np
import pytest

from simbench.metrics.intervals import (
    bootstrap_ci,
    is_rate,
    mean_interval,
    n_for_half_width,
    newcombe_paired_interval,
    paired_interval,
    wilson_interval,
)


def test_wilson_matches_the_published_example_and_holds_at_zero():
    # Newcombe (1998, Stat. Med. 17:857) example: 81 of 263 -> 0.2553 to 0.3662
    lo, hi = wilson_interval(81, 263)
    assert lo == pytest.approx(0.2553, abs=1e-4) and hi == pytest.approx(0.3662, abs=1e-4)
    lo, hi = wilson_interval(0, 50)
    assert lo == 0.0 and hi == pytest.approx(3.8415 / (50 + 3.8415), rel=1e-3)
    lo, hi = wilson_interval(50, 50)
    assert hi == 1.0 and lo < 1.0


def _pairs(both: int, only_a: int, only_b: int, neither: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.r_[np.ones(both + only_a), np.zeros(only_b + neither)]
    b = np.r_[np.ones(both), np.zeros(only_a), np.ones(only_b), np.zeros(neither)]
    return a, b


def test_newcombe_paired_has_width_when_every_pair_ties():
    for counts in [(0, 0, 0, 50), (50, 0, 0, 0), (10, 0, 0, 40)]:
        lo, hi = newcombe_paired_interval(*_pairs(*counts))
        assert lo < 0.0 < hi, counts
    lo, hi = newcombe_paired_interval(*_pairs(36, 12, 2, 0))
    assert lo < 0.2 < hi and lo > 0.0  # 10 more discordant pairs one way: excludes 0


def test_newcombe_paired_coverage_at_rare_rates():
    rng = np.random.default_rng(0)
    # joint law of (a, b): P(1,1), P(1,0), P(0,1), P(0,0); rare events, positively correlated
    probs = np.array([0.02, 0.03, 0.01, 0.94])
    truth = (probs[0] + probs[1]) - (probs[0] + probs[2])
    hits, trials = 0, 2000
    for _ in range(trials):
        cell = rng.choice(4, size=60, p=probs)
        a = np.isin(cell, [0, 1]).astype(float)
        b = np.isin(cell, [0, 2]).astype(float)
        lo, hi = newcombe_paired_interval(a, b)
        hits += lo <= truth <= hi
    assert hits / trials >= 0.93  # a percentile bootstrap covers far less at these rates


def test_wilson_coverage_at_a_rare_rate():
    rng = np.random.default_rng(1)
    p, n = 0.03, 50
    events = rng.binomial(n, p, 4000)
    cover = np.mean([lo <= p <= hi for lo, hi in (wilson_interval(k, n) for k in events)])
    assert cover >= 0.93


def test_dispatch_rates_to_score_intervals_and_scores_to_the_bootstrap():
    rng = np.random.default_rng(2)
    zeros = np.zeros(40)
    assert is_rate(zeros) and not is_rate(np.array([0.0, 0.5]))
    lo, hi = mean_interval(zeros, rng)
    assert lo == 0.0 and hi > 0.05
    scores = rng.normal(0.7, 0.1, 40)
    assert mean_interval(scores, np.random.default_rng(3)) == bootstrap_ci(
        scores, np.random.default_rng(3)
    )
    lo, hi = paired_interval(zeros, zeros, rng)
    assert lo < 0.0 < hi
    d_lo, d_hi = paired_interval(scores, scores - 0.1, rng)
    assert d_lo == pytest.approx(0.1) and d_hi == pytest.approx(0.1)


def test_n_for_half_width():
    a, b = _pairs(0, 8, 2, 90)  # discordance 10 %, difference +0.06
    var = 0.08 + 0.02 - 0.06**2
    assert n_for_half_width(a, b, 0.02) == int(np.ceil(1.959964**2 * var / 0.02**2))
    zeros = np.zeros(50)
    need = n_for_half_width(zeros, zeros, 0.02)
    assert need is not None and need > 50  # 0 of 50 discordant still bounds the variance
    scores = np.linspace(0.0, 1.0, 20)
    assert n_for_half_width(scores, scores, 0.02) is None
    assert n_for_half_width(np.zeros(0), np.zeros(0), 0.02) is None
