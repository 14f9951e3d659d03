"""Confidence intervals of success rates and accuracies, and of paired differences; rank correlation."""

from __future__ import annotations

import itertools
import math

import numpy as np


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference(correct: np.ndarray, base: np.ndarray) -> tuple[float, float, float]:
    """Accuracy difference to the baseline on the same questions, with a 95% normal interval."""
    d = (correct.astype(np.float64) - base.astype(np.float64)).ravel()
    half = 1.96 * d.std(ddof=1) / math.sqrt(d.size) if d.size > 1 else float("inf")
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)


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
