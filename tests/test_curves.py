"""Learning curves over seeds (notebooks 02, 03, 05): the mean band, steps to a threshold."""

from __future__ import annotations

import numpy as np
import pytest

from dronelib.common.stats import mean_ci95
from dronelib.study.curves import (
    common_grid,
    curve_band,
    settle_point,
    steps_to_threshold,
    summarize_steps,
)


def log_of(xs, ys, y="greedy_return"):
    return [{"env_steps": x, "bellman_updates": 10 * x, y: v} for x, v in zip(xs, ys, strict=True)]


def test_curve_band_mean_and_interval():
    logs = [log_of([0, 10, 20], [0.0, 1.0, 2.0]), log_of([0, 10, 20], [2.0, 3.0, 4.0])]
    band = curve_band(logs, "env_steps", "greedy_return")
    np.testing.assert_array_equal(band["x"], [0, 10, 20])
    np.testing.assert_allclose(band["mean"], [1.0, 2.0, 3.0])
    half = 12.706204736 * np.sqrt(2.0) / np.sqrt(2)  # t(0.975, 1) * sd / sqrt(n)
    np.testing.assert_allclose(band["hi"] - band["mean"], half, rtol=1e-6)
    # Another grid: interpolated, and clipped to what every run covers.
    short = log_of([0, 10], [0.0, 1.0])
    band = curve_band([logs[0], short], "env_steps", "greedy_return")
    np.testing.assert_array_equal(band["x"], [0, 10])
    band = curve_band(logs, "env_steps", "greedy_return", grid=[5])
    np.testing.assert_allclose(band["mean"], [1.5])
    one = curve_band(logs[:1], "env_steps", "greedy_return")
    np.testing.assert_array_equal(one["lo"], one["hi"])


def test_curve_band_of_runs_logged_alike_is_the_mean_interval_of_each_row():
    """Seeds of one config log at the same counters (notebook 02): each point of the band is
    then ``mean_ci95`` of that row over the seeds, nothing interpolated."""
    rng = np.random.default_rng(0)
    xs = [0, 64, 192, 320]
    logs = [log_of(xs, rng.normal(size=4), y="mse") for _ in range(3)]
    band = curve_band(logs, "bellman_updates", "mse")
    np.testing.assert_array_equal(band["x"], [10 * x for x in xs])
    for i in range(len(xs)):
        mean, lo, hi = mean_ci95([log[i]["mse"] for log in logs])
        np.testing.assert_allclose([band["mean"][i], band["lo"][i], band["hi"][i]], [mean, lo, hi])


def test_steps_to_threshold_and_summary():
    log = log_of([0, 10, 20, 30], [-1.0, 0.5, float("nan"), 0.9])
    assert steps_to_threshold(log, 0.5, "greedy_return") == {"env_steps": 10}
    assert steps_to_threshold(log, 0.8, "greedy_return", keys=("bellman_updates",)) == {
        "bellman_updates": 300
    }
    assert steps_to_threshold(log, 2.0, "greedy_return") is None
    assert steps_to_threshold(log, 0.5, "eval_return") is None  # a column the log lacks
    logs = {0.0: [log, log_of([0, 10], [0.0, 0.1])], 1.0: [log, log]}
    out = summarize_steps(logs, 0.5, "greedy_return")
    assert out[0.0]["env_steps"] == {
        "values": [10, None],
        "n_reached": 1,
        "n_seeds": 2,
        "mean": 10.0,
        "ci95": [10.0, 10.0],
    }
    assert out[1.0]["bellman_updates"]["mean"] == 100.0
    none = summarize_steps({0.0: [log]}, 5.0, "greedy_return")[0.0]["env_steps"]
    assert none["mean"] is None and none["n_reached"] == 0
    # A threshold per config key, and one counter only.
    out = summarize_steps(logs, {0.0: 0.05, 1.0: 0.9}, "greedy_return", keys=("env_steps",))
    assert out[0.0]["env_steps"]["values"] == [10, 10] and set(out[0.0]) == {"env_steps"}
    assert out[1.0]["env_steps"]["values"] == [30, 30]


def test_curve_band_leaves_out_rows_without_the_column():
    """A sparse column (the exact scores every few rows) is interpolated over the rows that
    have it; a run with none of it is an error that names the column."""
    logs = [
        [{"x": 0, "y": 0.0}, {"x": 1}, {"x": 2, "y": 2.0}],
        [{"x": 0, "y": 0.0}, {"x": 2, "y": 2.0}],
    ]
    band = curve_band(logs, "x", "y", grid=[0, 1, 2])
    np.testing.assert_allclose(band["mean"], [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="'z'"):
        curve_band(logs, "x", "z")


def test_common_grid_covers_the_range_every_run_has():
    logs = [[{"t": 0}, {"t": 2}, {"t": 10}], [{"t": 0}, {"t": 1}, {"t": 8}]]
    np.testing.assert_allclose(common_grid(logs, "t", n=3), [0, 4, 8])
    np.testing.assert_allclose(common_grid(logs, "t", n=3, log=True), [2, 4, 8])
    with pytest.raises(ValueError, match="positive"):
        common_grid([[{"t": 0}, {"t": 0}]], "t", log=True)


def test_log_bands_are_geometric_and_stay_positive():
    logs = [log_of([0, 1], [1e-2, 1e-4]), log_of([0, 1], [1e-2, 1e-2])]
    band = curve_band(logs, "env_steps", "greedy_return", log=True)
    np.testing.assert_allclose(band["mean"], [1e-2, 1e-3])  # geometric mean
    assert (band["lo"] > 0).all() and (band["lo"] <= band["mean"]).all()
    plain = curve_band(logs, "env_steps", "greedy_return")
    assert plain["lo"][1] < 0  # the arithmetic band dips below zero, as Fig. 8's did
    with pytest.raises(ValueError, match="> 0"):
        curve_band([log_of([0, 1], [1.0, 0.0])], "env_steps", "greedy_return", log=True)


def test_settle_point_is_where_the_curve_stays_near_its_end():
    assert settle_point([0, 1, 2, 3], [10.0, 2.0, 1.05, 1.0]) == 2.0
    assert settle_point([0, 1], [1.0, 1.0]) == 0.0
    assert settle_point([0, 1, 2], [1.0, 5.0, 1.0]) == 2.0
