"""Summary statistics shared by every layer: means with 95% intervals."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def mean_ci95(values) -> tuple[float, float, float]:
    """Mean of ``values`` and the 95% t-interval of the mean: ``(mean, lo, hi)``."""
    data = np.asarray(values, dtype=float).ravel()
    if data.size == 0:
        raise ValueError("mean_ci95 needs at least one value")
    mean = float(data.mean())
    if data.size == 1:
        return mean, mean, mean
    half_width = stats.t.ppf(0.975, data.size - 1) * data.std(ddof=1) / math.sqrt(data.size)
    return mean, float(mean - half_width), float(mean + half_width)


def welch_difference(a, b) -> tuple[float, float, float]:
    """(mean, lo, hi): ``mean(a) - mean(b)`` with its 95% Welch t-interval (a point when either
    side has one value or neither varies)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    diff = float(a.mean() - b.mean())
    if a.size < 2 or b.size < 2:
        return diff, diff, diff
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = math.sqrt(va + vb)
    if se == 0:
        return diff, diff, diff
    dof = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    half = float(stats.t.ppf(0.975, dof)) * se
    return diff, diff - half, diff + half
