"""Confidence intervals of success rates and accuracies, of paired differences and of medians; rank correlation."""

from __future__ import annotations

import itertools
import math

import numpy as np


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate. It always holds the rate itself; the bounds are held to it so
    that rounding cannot put the rate outside (at 0 of 270 the lower bound came out 8.7e-19)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


def paired_difference(correct: np.ndarray, base: np.ndarray) -> tuple[float, float, float]:
    """Accuracy difference to the baseline on the same questions, with a 95% normal interval."""
    d = (correct.astype(np.float64) - base.astype(np.float64)).ravel()
    half = 1.96 * d.std(ddof=1) / math.sqrt(d.size) if d.size > 1 else float("inf")
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)


def median_interval(x, level: float = 0.95) -> tuple[float, float, float, float]:
    """The median of a sample with a distribution-free interval (order statistics: the median lies between the
    j-th smallest and the j-th largest values with binomial(n, 1/2) probability), the narrowest whose coverage is
    at least `level`: (median, low, high, coverage). Where n is too small for `level` (n < 6 at 95%), the whole range
    and its own coverage, 1 - 2^(1-n) (0 for one value)."""
    x = np.sort(np.asarray(x, np.float64).ravel())
    n = x.size
    if n == 0 or not 0 < level < 1:
        raise ValueError(f"need a non-empty sample and level in (0, 1), got {n} values and level {level}")
    cdf = np.cumsum([math.comb(n, k) for k in range(n + 1)]) / 2.0 ** n  # cdf[j] = P(Binomial(n, 1/2) <= j)
    j = 0  # 0-based: the interval is [x[j], x[n-1-j]], its coverage 1 - 2 cdf[j]
    while j + 1 <= (n - 1) // 2 and 1 - 2 * cdf[j + 1] >= level:
        j += 1
    coverage = 1.0 - 2 * cdf[j]
    return float(np.median(x)), float(x[j]), float(x[n - 1 - j]), float(coverage)


def ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks, ties sharing their average rank."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        r[x == v] = r[x == v].mean()
    return r


def spearman(a, b) -> tuple[float, float]:
    """Spearman's rank correlation of two paired samples (ties averaged) and its one-sided permutation p-value:
    the share of the orderings of `b` that correlate with `a` at least as much (all of them up to 8 pairs, else
    20000 drawn with a fixed seed). rho is NaN when either sample is constant."""
    ra, rb = ranks(a), ranks(b)
    if len(ra) != len(rb) or len(ra) < 3:
        raise ValueError(f"need two samples of the same length >= 3, got {len(ra)} and {len(rb)}")

    def rho(x, y):
        x, y = x - x.mean(), y - y.mean()
        den = math.sqrt((x * x).sum() * (y * y).sum())
        return float((x * y).sum() / den) if den else float("nan")

    observed = rho(ra, rb)
    if math.isnan(observed):
        return observed, float("nan")
    if len(rb) <= 8:
        orders = (np.asarray(p) for p in itertools.permutations(rb))
    else:
        rng = np.random.default_rng(0)
        orders = (rng.permutation(rb) for _ in range(20000))
    values = np.array([rho(ra, o) for o in orders])
    return observed, float(np.mean(values >= observed - 1e-12))
