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
