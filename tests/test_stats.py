"""Intervals, paired tests and power of analysis/stats.py against independent references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lerobot_dsvla.analysis import stats
from lerobot_dsvla.analysis.stats import EpisodeOutcome, PairingError


@pytest.mark.parametrize(
    ("k", "n", "expected"),
    [(0, 5, (0.0, 0.4345)), (4, 5, (0.3755, 0.9638)), (20, 20, (0.8389, 1.0))],  # published values
)
def test_wilson_known_values(k, n, expected):
    low, high = stats.wilson_interval(k, n)
    assert (round(low, 4), round(high, 4)) == expected


def test_wilson_against_its_defining_equation():
    # The Wilson bounds are the two roots p of (p_hat - p)^2 = z^2 p (1 - p) / n.
    z = 1.959963984540054
    for k, n in [(1, 5), (3, 7), (13, 50)]:
        p_hat = k / n
        for p in stats.wilson_interval(k, n):
            assert (p_hat - p) ** 2 == pytest.approx(z * z * p * (1 - p) / n, abs=1e-12)
    assert all(math.isnan(x) for x in stats.wilson_interval(0, 0))
    with pytest.raises(ValueError, match="0 <= successes <= n"):
        stats.wilson_interval(6, 5)


@pytest.mark.parametrize(
    ("b", "c", "expected"),
    [
        (0, 0, 1.0),
        (0, 5, 2 * 1 / 32),  # 2 * C(5, 0) / 2^5
        (1, 6, 2 * (1 + 7) / 128),  # 2 * (C(7,0) + C(7,1)) / 2^7
        (8, 2, 2 * (1 + 10 + 45) / 1024),  # 2 * (C(10,0) + C(10,1) + C(10,2)) / 2^10
        (3, 3, 1.0),  # 2 * (1 + 6 + 15 + 20) / 64 > 1, capped
        (0, 1, 1.0),
    ],
)
def test_mcnemar_exact_p_by_hand(b, c, expected):
    assert stats.mcnemar_exact_p(b, c) == pytest.approx(expected, rel=1e-12)
    assert stats.mcnemar_exact_p(c, b) == pytest.approx(expected, rel=1e-12)


def test_macro_average_interval_reproducible_and_special_cases():
    counts = [(3, 5), (4, 5), (1, 5)]
    first = stats.macro_average_interval(counts, seed=3)
    assert stats.macro_average_interval(counts, seed=3) == first
    assert first[0] < 8 / 15 < first[1]
    # On a finer support the resamples, hence the percentiles, depend on the seed.
    fine = [(37, 61), (12, 47), (55, 90)]
    assert stats.macro_average_interval(fine, seed=3) != stats.macro_average_interval(fine, seed=4)
    # One suite: its Wilson interval. No spread in any resample: the stratified Wilson interval,
    # which for equal suite sizes is the pooled Wilson interval (0 of 10).
    assert stats.macro_average_interval([(4, 5)]) == pytest.approx(stats.wilson_interval(4, 5))
    assert stats.macro_average_interval([(0, 5), (0, 5)]) == pytest.approx(stats.wilson_interval(0, 10))
    assert stats.macro_average_interval([(0, 5), (5, 5)]) == pytest.approx(stats.wilson_interval(5, 10))


def _outcomes(results, seed=1000, run_seed=0):
    return [
        EpisodeOutcome(("libero_goal", 0, i), {"reset_seed": seed + i, "perturbation_seed": run_seed}, ok)
        for i, ok in enumerate(results)
    ]


def test_pairing_joins_identical_episodes_and_refuses_others():
    a = _outcomes([True, True, False])
    b = _outcomes([True, False, True])
    joined = stats.pair_outcomes(a, b, ["reset_seed", "perturbation_seed"])
    assert [(ka[2], x, y) for ka, x, y in joined] == [(0, True, True), (1, True, False), (2, False, True)]
    with pytest.raises(PairingError, match=r"perturbation_seed differs \(0 in A, 5 in B\)"):
        stats.pair_outcomes(a, _outcomes([True] * 3, run_seed=5), ["reset_seed", "perturbation_seed"])
    with pytest.raises(PairingError, match=r"reset_seed differs \(1000 in A, 2000 in B\)"):
        stats.pair_outcomes(a, _outcomes([True] * 3, seed=2000), ["reset_seed"])
    with pytest.raises(PairingError, match=r"different episodes: 1 only in A"):
        stats.pair_outcomes(a, b[:2], ["reset_seed"])
    with pytest.raises(PairingError, match="init_state is not recorded for A"):
        stats.pair_outcomes(a, b, ["init_state"])
    with pytest.raises(PairingError, match="twice"):
        stats.pair_outcomes(a + a[:1], b, ["reset_seed"])


def test_paired_bootstrap_counts_and_reproducibility():
    pairs = [(True, True)] * 5 + [(True, False)] * 3 + [(False, True)] * 1 + [(False, False)] * 1
    res = stats.paired_bootstrap([pairs], seed=1)
    assert (res.n_pairs, res.discordant) == (10, (3, 1))
    assert (res.rate_a, res.rate_b, res.difference) == pytest.approx((0.8, 0.6, 0.2))
    assert res.p_value == pytest.approx(2 * (1 + 4) / 16)
    assert res.ratio == pytest.approx(0.75)
    assert res.difference_ci[0] < 0.2 < res.difference_ci[1]
    assert stats.paired_bootstrap([pairs], seed=1) == res
    many = [pairs * 7, pairs[:7] * 9]
    assert (
        stats.paired_bootstrap(many, seed=1).difference_ci
        != stats.paired_bootstrap(many, seed=2).difference_ci
    )
    # Two strata: the macro difference, with the discordant pairs pooled for the test.
    two = stats.paired_bootstrap([pairs, [(True, False)] * 2])
    assert two.difference == pytest.approx((0.2 + 1.0) / 2) and two.discordant == (5, 1)


def _simulated_power(n, p10, p01, reps=20_000, seed=0):
    rng = np.random.default_rng(seed)
    draws = rng.multinomial(n, [p10, p01, 1 - p10 - p01], size=reps)
    return np.mean([stats.mcnemar_exact_p(int(b), int(c)) <= 0.05 for b, c, _ in draws])


@pytest.mark.parametrize(("n", "p10", "p01"), [(20, 0.3, 0.05), (300, 0.1, 0.05), (3000, 0.03, 0.02)])
def test_mcnemar_power_against_simulation(n, p10, p01):
    # Monte Carlo of the exact test, independent of the closed form (3 standard errors).
    power = stats.mcnemar_power(n, p10, p01)
    sim = _simulated_power(n, p10, p01)
    tol = 3 * math.sqrt(sim * (1 - sim) / 20_000) + (0.03 if n > stats.EXACT_POWER_MAX_PAIRS else 0.0)
    assert abs(power - sim) <= tol


def test_min_detectable_difference():
    # 5 pairs: the smallest exact p is 2 / 32 > 0.05, nothing is detectable.
    assert stats.min_detectable_difference(5, 0.0) is None
    # 6 pairs: only 6 discordant pairs all one way reject (p = 2 / 64); with psi = d, power = d^6.
    assert stats.min_detectable_difference(6, 0.0) == pytest.approx(0.8 ** (1 / 6), abs=2e-4)
    # More pairs, smaller detectable differences; more discordance (noise), larger ones.
    mdd = [stats.min_detectable_difference(n, 0.2) for n in (20, 80, 320)]
    assert mdd[0] > mdd[1] > mdd[2]
    assert stats.min_detectable_difference(80, 0.4) > stats.min_detectable_difference(80, 0.1)
    d = stats.min_detectable_difference(50, 0.3)
    assert stats.mcnemar_power(50, (0.3 + d) / 2, (0.3 - d) / 2) >= 0.8
    assert stats.mcnemar_power(50, (0.3 + d - 0.01) / 2, (0.3 - d + 0.01) / 2) < 0.8
