"""Tests of the confidence intervals against hand-computed and published values.

Published values: Newcombe (1998), "Two-sided confidence intervals for the
single proportion" (Stat. Med. 17:857-872, Table II, Wilson score column) and
"Interval estimation for the difference between independent proportions"
(Stat. Med. 17:873-890, Table II, method 10), both to 4 decimals.
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from kdiff.analysis import stats

Z95 = 1.959963984540054


def test_z_value_is_the_two_sided_normal_quantile():
    assert stats.z_value(0.95) == pytest.approx(Z95, abs=1e-12)
    assert stats.z_value(0.90) == pytest.approx(1.6448536269514722, abs=1e-12)


def test_wilson_interval_of_8_in_10_matches_the_formula_worked_by_hand():
    # p = 0.8, z^2 = 3.841459; denominator 1 + z^2/10 = 1.3841459;
    # centre (0.8 + 0.1920729) / 1.3841459 = 0.7167402;
    # half z sqrt(0.016 + 0.0096036) / 1.3841459 = 0.2265777,
    # i.e. [0.4901625, 0.9433178].
    iv = stats.wilson_interval(8, 10)
    assert iv.estimate == 0.8 and iv.n == 10
    assert iv.lo == pytest.approx(0.4901625, abs=2e-7)
    assert iv.hi == pytest.approx(0.9433178, abs=2e-7)


@pytest.mark.parametrize(
    "k, n, lo, hi",
    [
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (1, 29, 0.0061, 0.1718),
        (29, 29, 0.8830, 1.0),
    ],
)
def test_wilson_interval_matches_newcombe_1998(k, n, lo, hi):
    iv = stats.wilson_interval(k, n)
    assert iv.lo == pytest.approx(lo, abs=6e-5)
    assert iv.hi == pytest.approx(hi, abs=6e-5)
    assert iv.contains(k / n)


def test_wilson_interval_at_zero_successes_has_the_closed_form_upper_end():
    # k = 0: upper end is z^2 / (n + z^2), lower end exactly 0.
    iv = stats.wilson_interval(0, 10_000)
    assert iv.lo == 0.0
    assert iv.hi == pytest.approx(Z95**2 / (10_000 + Z95**2), rel=1e-12)


@pytest.mark.parametrize(
    "a, b, lo, hi",
    [
        ((56, 70), (48, 80), 0.0524, 0.3339),
        ((9, 10), (3, 10), 0.1705, 0.8090),
        ((6, 7), (2, 7), 0.0582, 0.8062),
        ((5, 56), (0, 29), -0.0381, 0.1926),
        ((0, 10), (0, 20), -0.1611, 0.2775),
        ((0, 10), (0, 10), -0.2775, 0.2775),
        ((10, 10), (0, 20), 0.6791, 1.0),
    ],
)
def test_rate_difference_interval_matches_newcombe_1998_method_10(a, b, lo, hi):
    iv = stats.rate_difference_interval(*a, *b)
    assert iv.estimate == pytest.approx(a[0] / a[1] - b[0] / b[1])
    assert iv.lo == pytest.approx(lo, abs=6e-5)
    assert iv.hi == pytest.approx(hi, abs=6e-5)


def test_rate_interval_counts_true_flags():
    flags = np.array([True] * 8 + [False] * 2)
    assert stats.rate_interval(flags) == stats.wilson_interval(8, 10)


def test_mean_interval_of_one_to_five_is_worked_by_hand():
    # mean 3, s = sqrt(2.5), half-width z * sqrt(2.5 / 5) = z / sqrt(2).
    iv = stats.mean_interval([1, 2, 3, 4, 5])
    half = Z95 / math.sqrt(2.0)
    assert iv.estimate == 3.0 and iv.n == 5
    assert iv.lo == pytest.approx(3.0 - half, abs=1e-12)
    assert iv.hi == pytest.approx(3.0 + half, abs=1e-12)


def test_mean_difference_interval_is_welch_worked_by_hand():
    # means 2 and 5; variances 1 and 1; se = sqrt(1/3 + 1/3).
    iv = stats.mean_difference_interval([1, 2, 3], [4, 5, 6])
    half = Z95 * math.sqrt(2.0 / 3.0)
    assert iv.estimate == -3.0
    assert iv.lo == pytest.approx(-3.0 - half, abs=1e-12)
    assert iv.hi == pytest.approx(-3.0 + half, abs=1e-12)


def test_bootstrap_of_two_points_spans_both_points(key):
    # Resampled means of {0, 1} are 0, 1/2, 1 with probabilities 1/4, 1/2,
    # 1/4: both 2.5 % tails fall on the extreme atoms, so the interval is [0, 1].
    iv = stats.bootstrap_mean_interval(key, [0.0, 1.0], num_resamples=4000)
    assert (iv.estimate, iv.lo, iv.hi) == (0.5, 0.0, 1.0)


def test_bootstrap_is_deterministic_in_the_key_and_close_to_normal_for_large_n(key):
    x = np.random.default_rng(1).normal(10.0, 2.0, size=4000)
    a = stats.bootstrap_mean_interval(key, x)
    b = stats.bootstrap_mean_interval(key, x)
    c = stats.bootstrap_mean_interval(jax.random.key(1), x)
    assert a == b and a != c
    normal = stats.mean_interval(x)
    assert a.lo < a.estimate < a.hi
    half = normal.hi - normal.estimate
    assert a.lo == pytest.approx(normal.lo, abs=0.1 * half)
    assert a.hi == pytest.approx(normal.hi, abs=0.1 * half)


def test_bootstrap_of_a_constant_sample_is_a_point(key):
    iv = stats.bootstrap_mean_interval(key, np.full(50, 0.1))
    assert iv.lo == iv.estimate == iv.hi == pytest.approx(0.1)


@pytest.mark.parametrize(
    "call, pattern",
    [
        (lambda: stats.wilson_interval(3, 0), "n must be >= 1"),
        (lambda: stats.wilson_interval(11, 10), r"successes must be in \[0, n=10\]"),
        (lambda: stats.wilson_interval(2.5, 10), "successes must be a whole number"),
        (lambda: stats.wilson_interval(1, 10, confidence=1.0), "confidence"),
        (lambda: stats.rate_interval(np.array([1, 0])), "must be boolean"),
        (lambda: stats.mean_interval([1.0]), "at least 2 values"),
        (lambda: stats.mean_interval([1.0, np.nan]), "must be finite"),
        (
            lambda: stats.bootstrap_mean_interval(
                jax.random.key(0), [1.0, 2.0], num_resamples=10
            ),
            "num_resamples",
        ),
    ],
)
def test_bad_arguments_raise_errors_naming_them(call, pattern):
    with pytest.raises(ValueError, match=pattern):
        call()
