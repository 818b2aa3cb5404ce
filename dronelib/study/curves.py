"""Learning curves over seeds, as notebooks 02, 03 and 05 show them.

A run's curve is its training log: a list of rows (dicts) with counters such as ``env_steps``
and ``bellman_updates`` and the scores logged at each row.

- ``curve_band``: the mean curve of several runs and its 95% band, on a common x grid.
- ``steps_to_threshold``: the counters of the first row where a score reaches a threshold.
- ``summarize_steps``: those counters per config (e.g. per PER alpha or network size) over
  seeds: per-seed values, how many seeds got there, and the mean with its 95% interval.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from dronelib.common.stats import mean_ci95


def curve_band(logs: list[list[dict]], x: str, y: str, grid=None, log: bool = False) -> dict:
    """Mean of ``y`` over runs, with its 95% t-interval, on a common grid of ``x``.

    Each run's curve is interpolated linearly onto ``grid`` (default: the x values of the
    first run, clipped to the range every run covers). Returns ``x``, ``mean``, ``lo``, ``hi``
    (arrays) and ``n`` (runs). Rows without ``y`` are left out (a sparse column, such as the
    exact scores that only every few log rows carry). With ``log`` (for a log axis; ``y`` must
    be > 0) the mean and interval are those of log10(y), back-transformed: a geometric mean with
    a band that stays positive.
    """
    if not logs:
        raise ValueError("curve_band needs at least one run")
    logs = [[row for row in log if y in row] for log in logs]
    if not all(logs):
        raise ValueError(f"curve_band: some run has no row with {y!r}")
    xs = [np.array([row[x] for row in log], np.float64) for log in logs]
    ys = [np.array([row[y] for row in log], np.float64) for log in logs]
    if grid is None:
        lo, hi = max(v[0] for v in xs), min(v[-1] for v in xs)
        grid = xs[0][(xs[0] >= lo) & (xs[0] <= hi)]
    grid = np.asarray(grid, np.float64)
    if log:
        bad = [float(v.min()) for v in ys if v.size and not (v > 0).all()]
        if bad:
            raise ValueError(f"curve_band(log=True) needs {y!r} > 0, got a value {min(bad)!r}")
        ys = [np.log10(v) for v in ys]
    values = np.stack([np.interp(grid, xv, yv) for xv, yv in zip(xs, ys, strict=True)])
    mean = values.mean(axis=0)
    n = len(logs)
    if n > 1:
        half = stats.t.ppf(0.975, n - 1) * values.std(axis=0, ddof=1) / math.sqrt(n)
    else:
        half = np.zeros_like(mean)
    lo, hi = mean - half, mean + half
    if log:
        mean, lo, hi = 10.0**mean, 10.0**lo, 10.0**hi
    return {"x": grid, "mean": mean, "lo": lo, "hi": hi, "n": n}


def settle_point(x, y, rel_tol: float = 0.1) -> float:
    """Where a curve settles: the first ``x`` from which every later ``y`` stays within
    ``rel_tol`` (relative) of the last one; for an MSE curve on a log axis, where it plateaus.
    The last x when it never settles earlier."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 1 or x.size == 0:
        raise ValueError("x and y must be 1-D arrays of the same, non-zero length")
    inside = np.abs(y - y[-1]) <= rel_tol * abs(y[-1])
    outside = np.flatnonzero(~inside)
    return float(x[outside[-1] + 1] if outside.size else x[0])


def common_grid(logs: list[list[dict]], x: str, n: int = 60, log: bool = False) -> np.ndarray:
    """``n`` points of ``x`` over the range every run covers, evenly spaced, or with ``log``
    geometrically from the smallest positive x that every run has reached (for a log axis)."""
    if not logs or not all(logs):
        raise ValueError("common_grid needs at least one run, each with rows")
    xs = [np.array([row[x] for row in run], np.float64) for run in logs]
    hi = min(v[-1] for v in xs)
    if not log:
        return np.linspace(max(v[0] for v in xs), hi, n)
    positive = [v[v > 0] for v in xs]
    lo = max(p[0] for p in positive) if all(p.size for p in positive) else hi
    if lo >= hi:
        raise ValueError(f"common_grid(log=True): the runs share no positive range of {x!r}")
    return np.geomspace(lo, hi, n)


def steps_to_threshold(
    log: list[dict], threshold: float, y: str, keys=("env_steps",)
) -> dict | None:
    """The ``keys`` counters of the first log row whose ``y`` is >= ``threshold`` (a missing or
    non-finite ``y`` never is); None if no row reaches it."""
    for row in log:
        value = row.get(y)
        if value is not None and np.isfinite(value) and value >= threshold:
            return {k: row[k] for k in keys}
    return None


def _stats(values: list) -> dict:
    reached = [v for v in values if v is not None]
    out = {"values": values, "n_reached": len(reached), "n_seeds": len(values)}
    if reached:
        mean, lo, hi = mean_ci95(reached)
        out.update(mean=mean, ci95=[lo, hi])
    else:
        out.update(mean=None, ci95=None)
    return out


def summarize_steps(
    logs_by_key: dict, threshold, y: str, keys=("env_steps", "bellman_updates")
) -> dict:
    """Per config key (e.g. alpha): for each counter in ``keys``, the per-seed steps until ``y``
    reaches ``threshold`` (None where a run never did), their mean and 95% interval over the
    runs that did, ``n_reached`` and ``n_seeds``. ``threshold`` is a number or a dict of numbers
    by config key."""
    out = {}
    for key, logs in logs_by_key.items():
        level = threshold[key] if isinstance(threshold, dict) else threshold
        hits = [steps_to_threshold(log, level, y, keys) for log in logs]
        out[key] = {k: _stats([None if h is None else h[k] for h in hits]) for k in keys}
    return out
