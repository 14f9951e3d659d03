"""Confidence intervals of success rates and accuracies, and of paired differences."""

from __future__ import annotations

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
