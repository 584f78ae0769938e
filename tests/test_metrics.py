"""Tests for lgssm_ppl.metrics: statistics against independent references."""
from __future__ import annotations

import numpy as np
import pytest

from lgssm_ppl.metrics import mean_ci, roc_auc


@pytest.mark.parametrize("seed", range(5))
def test_roc_auc_matches_pairwise_count_with_ties(seed, brute_force_auc):
    rng = np.random.default_rng(seed)
    # small integer scores force many ties, the case a rank formula most easily gets wrong
    pos = rng.integers(0, 6, size=rng.integers(1, 40))
    neg = rng.integers(-1, 4, size=rng.integers(1, 40))
    assert roc_auc(pos, neg) == pytest.approx(brute_force_auc(pos, neg), abs=1e-12)


def test_roc_auc_extremes_and_symmetry():
    assert roc_auc([3, 4], [1, 2]) == 1.0
    assert roc_auc([1, 2], [3, 4]) == 0.0
    assert roc_auc([1, 1], [1, 1, 1]) == 0.5
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=50), rng.normal(0.5, 1, size=70)
    assert roc_auc(a, b) + roc_auc(b, a) == pytest.approx(1.0)


def test_roc_auc_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one negative"):
        roc_auc([1.0], [])
    with pytest.raises(ValueError, match="non-finite"):
        roc_auc([np.nan], [1.0])


def test_t_interval_known_case():
    # x = 1..5: mean 3, s = sqrt(2.5), t_{0.975, 4} = 2.776 (printed t tables)
    ci = mean_ci(np.arange(1.0, 6.0), level=0.95, method="t")
    half = 2.776 * np.sqrt(2.5) / np.sqrt(5)
    assert ci.mean == pytest.approx(3.0)
    assert ci.low == pytest.approx(3.0 - half, abs=1e-3)
    assert ci.high == pytest.approx(3.0 + half, abs=1e-3)


@pytest.mark.parametrize("shape", [(), (4,), (3, 2)], ids=str)
def test_interval_shapes_follow_trailing_axes(shape):
    x = np.random.default_rng(1).normal(size=(12, *shape))
    for method in ("t", "bootstrap"):
        ci = mean_ci(x, method=method, n_boot=200)
        assert ci.mean.shape == ci.low.shape == ci.high.shape == shape
        assert np.all(ci.low <= ci.mean) and np.all(ci.mean <= ci.high)


@pytest.mark.parametrize("method", ["t", "bootstrap"])
def test_interval_coverage_monte_carlo(method):
    # intervals for the mean of N(2, 1) samples, each one 30 draws: ~95 % must cover 2
    rng = np.random.default_rng(2)
    x = rng.normal(2.0, 1.0, size=(30, 400))
    ci = mean_ci(x, level=0.95, method=method, n_boot=1000)
    coverage = np.mean((ci.low <= 2.0) & (2.0 <= ci.high))
    # percentile bootstrap undercovers slightly at n = 30; both stay well inside this band
    assert 0.90 <= coverage <= 0.985


def test_bootstrap_is_seeded_and_degenerate_for_constant_samples():
    x = np.random.default_rng(3).exponential(size=25)
    assert mean_ci(x, method="bootstrap", seed=5) == mean_ci(x, method="bootstrap", seed=5)
    ci = mean_ci(np.full(10, 7.0), method="bootstrap")
    assert ci.low == ci.high == 7.0


def test_mean_ci_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 2 samples"):
        mean_ci([1.0])
    with pytest.raises(ValueError, match="unknown confidence-interval method"):
        mean_ci([1.0, 2.0], method="wald")


def test_proportion_ci_is_the_wilson_interval_of_scipy():
    """Against scipy's own Wilson interval (``binomtest(...).proportion_ci``), at 0, some and
    all successes, and for two levels."""
    from scipy.stats import binomtest

    from lgssm_ppl.metrics import proportion_ci

    for k, n in [(0, 50), (5, 50), (16, 100), (50, 50), (1, 1)]:
        for level in (0.95, 0.8):
            ours = proportion_ci(k, n, level)
            ref = binomtest(k, n).proportion_ci(confidence_level=level, method="wilson")
            assert ours.mean == pytest.approx(k / n)
            assert ours.low == pytest.approx(ref.low, abs=1e-12)
            assert ours.high == pytest.approx(ref.high, abs=1e-12)
    assert proportion_ci(0, 50).high > 0.05  # no falls in 50 still allows ~7 %
    for bad in [(6, 5), (-1, 5), (1, 0), (1.5, 5)]:
        with pytest.raises(ValueError, match="proportion_ci needs"):
            proportion_ci(*bad)
    with pytest.raises(ValueError, match="level"):
        proportion_ci(1, 5, level=1.0)
