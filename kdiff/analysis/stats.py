"""Confidence intervals for the Monte-Carlo estimates (success rates, speeds).

The abstract of the paper claims "a good average speed and a satisfactory
target-reaching success rate" without a number or an error bar. To quantify
such claims from random scenarios we need intervals that stay honest at the
edges: a success rate of 9 990 / 10 000 or a collision rate of 0 / 10 000.

- :func:`wilson_interval`: the Wilson score interval for a binomial rate
  (Wilson 1927). Unlike the normal ("Wald") interval it never leaves [0, 1]
  and does not collapse to a point at 0 or n successes.
- :func:`rate_difference_interval`: Newcombe's hybrid score interval for the
  difference of two independent rates (Newcombe 1998, method 10), built from
  the two Wilson intervals; used to check that an independent re-run agrees.
- :func:`mean_interval`: the normal-approximation interval for a mean
  (sample standard deviation, ``ddof=1``); adequate for the large samples of
  :mod:`experiments.montecarlo`. :func:`mean_difference_interval` is its
  two-sample (Welch) counterpart.
- :func:`bootstrap_mean_interval`: the percentile bootstrap for a mean, for
  skewed samples (path excess); its resampling is driven by an explicit JAX
  PRNG key, so the interval is reproducible.

All functions are pure; they take plain numbers or arrays, return an
:class:`Interval` of Python floats and raise ``ValueError`` naming the
argument on bad input. Statistics, not simulation: nothing here is traced.
"""

from __future__ import annotations

import math
import statistics
from typing import NamedTuple

import jax
import numpy as np

from kdiff import validate


class Interval(NamedTuple):
    """A point estimate with a two-sided confidence interval.

    Attributes:
        estimate: the point estimate (a rate, a mean or a difference).
        lo: lower end of the interval.
        hi: upper end of the interval.
        n: the sample size the estimate is based on (for a difference, the
            sum of both).
    """

    estimate: float
    lo: float
    hi: float
    n: int

    def contains(self, value: float) -> bool:
        """Whether ``value`` lies in the closed interval ``[lo, hi]``."""
        return self.lo <= value <= self.hi


def z_value(confidence: float = 0.95) -> float:
    """The two-sided standard normal quantile, e.g. 1.959964 for 0.95."""
    level = validate.number("confidence", confidence, 0.0, 1.0, low_open=True)
    if level == 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    return statistics.NormalDist().inv_cdf(0.5 + 0.5 * level)


def _count(name: str, value) -> int:
    """A count given as an int or a whole float (a NumPy sum): 8 or 8.0."""
    if not validate.number(name, value).is_integer():
        raise ValueError(f"{name} must be a whole number, got {value!r}")
    return int(value)


def wilson_interval(successes, n, confidence: float = 0.95) -> Interval:
    """Wilson score interval for a binomial proportion ``successes / n``.

    With ``p = k / n`` and ``z`` the normal quantile, the interval is

        (p + z^2 / 2n  +-  z sqrt(p (1 - p) / n + z^2 / 4n^2)) / (1 + z^2 / n),

    the set of true rates whose score test does not reject ``p``.

    Args:
        successes: number of successes ``k``, an integer in ``[0, n]``.
        n: number of trials, an integer >= 1.
        confidence: two-sided level, default 0.95.

    Raises:
        ValueError: if ``n < 1``, ``k`` is outside ``[0, n]`` or not whole.
    """
    k, n = _count("successes", successes), _count("n", n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {k}")
    z = z_value(confidence)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    # Clamp the rounding at the ends (k = 0 or n gives exactly 0 or 1).
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return Interval(p, lo, hi, n)


def rate_interval(flags, confidence: float = 0.95) -> Interval:
    """Wilson interval of the fraction of True entries of a boolean array."""
    flags = np.asarray(flags)
    if flags.ndim != 1 or flags.size == 0:
        raise ValueError(f"flags must be a non-empty 1-D array, got {flags.shape}")
    if flags.dtype != bool:
        raise ValueError(f"flags must be boolean, got dtype {flags.dtype}")
    return wilson_interval(int(flags.sum()), flags.size, confidence)


def rate_difference_interval(
    successes_a, n_a, successes_b, n_b, confidence: float = 0.95
) -> Interval:
    """Newcombe's hybrid score interval for ``p_a - p_b`` (independent samples).

    With Wilson intervals ``[l_a, u_a]`` and ``[l_b, u_b]`` of the two rates
    (Newcombe 1998, method 10):

        lo = d - sqrt((p_a - l_a)^2 + (u_b - p_b)^2),
        hi = d + sqrt((u_a - p_a)^2 + (p_b - l_b)^2),    d = p_a - p_b.
    """
    a = wilson_interval(successes_a, n_a, confidence)
    b = wilson_interval(successes_b, n_b, confidence)
    d = a.estimate - b.estimate
    lo = d - math.hypot(a.estimate - a.lo, b.hi - b.estimate)
    hi = d + math.hypot(a.hi - a.estimate, b.estimate - b.lo)
    return Interval(d, lo, hi, a.n + b.n)


def _sample(name: str, values, minimum: int = 2) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {x.shape}")
    if x.size < minimum:
        raise ValueError(f"{name} needs at least {minimum} values, got {x.size}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be finite; drop NaN/inf before estimating")
    return x


def mean_interval(values, confidence: float = 0.95) -> Interval:
    """Normal-approximation interval ``mean +- z s / sqrt(n)`` (``s``: ddof=1)."""
    x = _sample("values", values)
    mean = float(x.mean())
    half = z_value(confidence) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return Interval(mean, mean - half, mean + half, int(x.size))


def mean_difference_interval(values_a, values_b, confidence: float = 0.95):
    """Normal (Welch) interval for ``mean(a) - mean(b)``, independent samples."""
    a, b = _sample("values_a", values_a), _sample("values_b", values_b)
    d = float(a.mean() - b.mean())
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    half = z_value(confidence) * se
    return Interval(d, d - half, d + half, int(a.size + b.size))


def bootstrap_mean_interval(
    key: jax.Array,
    values,
    confidence: float = 0.95,
    num_resamples: int = 2000,
) -> Interval:
    """Percentile-bootstrap interval for a mean.

    Draws ``num_resamples`` resamples of size ``n`` with replacement (indices
    from ``key``), and returns the ``(1 - confidence) / 2`` and
    ``(1 + confidence) / 2`` quantiles of their means ("lower" and "higher"
    order statistics, so the ends are resampled means). The estimate is the
    sample mean. Deterministic in ``key``.

    Args:
        key: a JAX PRNG key (``jax.random.key(seed)``).
        values: the sample, shape (n,), n >= 2, finite.
        confidence: two-sided level, default 0.95.
        num_resamples: bootstrap resamples, >= 100.
    """
    x = _sample("values", values)
    z_value(confidence)  # validates the level
    if not isinstance(num_resamples, int) or num_resamples < 100:
        raise ValueError(f"num_resamples must be an int >= 100, got {num_resamples}")
    # Indices come from the key; the means are taken in float64 on the host.
    # Resample in blocks so memory stays O(block * n) for large samples.
    block = max(1, min(num_resamples, 1_000_000 // x.size))
    keys = jax.random.split(key, -(-num_resamples // block))
    means = np.concatenate(
        [
            x[np.asarray(jax.random.randint(k, (block, x.size), 0, x.size))].mean(1)
            for k in keys
        ]
    )
    means = np.sort(means[:num_resamples])
    alpha = 0.5 * (1.0 - confidence)
    lo = float(np.quantile(means, alpha, method="lower"))
    hi = float(np.quantile(means, 1.0 - alpha, method="higher"))
    return Interval(float(x.mean()), lo, hi, int(x.size))
