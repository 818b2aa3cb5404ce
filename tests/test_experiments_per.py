"""Notebook 03's library side: curve aggregation, steps to a threshold, the C3 rule, the ratio
interval, a tiny rendezvous run through run_sweep, and saved single-drone networks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import onehot_size
from dronelib.learn.dqn import DQNConfig, QNetwork
from dronelib.learn.policy import QPolicy, load_q_network, save_q_network
from dronelib.solve.taskset import TaskSet
from dronelib.study import per
from dronelib.study.sweeps import run_sweep


def log_of(xs, ys, y="greedy_return"):
    return [{"env_steps": x, "bellman_updates": 10 * x, y: v} for x, v in zip(xs, ys, strict=True)]


def test_curve_band_mean_and_interval():
    logs = [log_of([0, 10, 20], [0.0, 1.0, 2.0]), log_of([0, 10, 20], [2.0, 3.0, 4.0])]
    band = per.curve_band(logs, "env_steps", "greedy_return")
    np.testing.assert_array_equal(band["x"], [0, 10, 20])
    np.testing.assert_allclose(band["mean"], [1.0, 2.0, 3.0])
    half = 12.706204736 * np.sqrt(2.0) / np.sqrt(2)  # t(0.975, 1) * sd / sqrt(n)
    np.testing.assert_allclose(band["hi"] - band["mean"], half, rtol=1e-6)
    # Another grid: interpolated, and clipped to what every run covers.
    short = log_of([0, 10], [0.0, 1.0])
    band = per.curve_band([logs[0], short], "env_steps", "greedy_return")
    np.testing.assert_array_equal(band["x"], [0, 10])
    band = per.curve_band(logs, "env_steps", "greedy_return", grid=[5])
    np.testing.assert_allclose(band["mean"], [1.5])
    one = per.curve_band(logs[:1], "env_steps", "greedy_return")
    np.testing.assert_array_equal(one["lo"], one["hi"])


def test_steps_to_threshold_and_summary():
    log = log_of([0, 10, 20, 30], [-1.0, 0.5, float("nan"), 0.9])
    assert per.steps_to_threshold(log, 0.5) == {"env_steps": 10}
    assert per.steps_to_threshold(log, 0.8, keys=("bellman_updates",)) == {"bellman_updates": 300}
    assert per.steps_to_threshold(log, 2.0) is None
    logs = {0.0: [log, log_of([0, 10], [0.0, 0.1])], 1.0: [log, log]}
    out = per.summarize_steps(logs, 0.5)
    assert out[0.0]["env_steps"] == {
        "values": [10, None],
        "n_reached": 1,
        "n_seeds": 2,
        "mean": 10.0,
        "ci95": [10.0, 10.0],
    }
    assert out[1.0]["bellman_updates"]["mean"] == 100.0
    none = per.summarize_steps({0.0: [log]}, 5.0)[0.0]["env_steps"]
    assert none["mean"] is None and none["n_reached"] == 0


def summary_of(values_by_alpha):
    return {a: {"bellman_updates": {"values": v}} for a, v in values_by_alpha.items()}


def test_trend_verdict_rule():
    rng = np.random.default_rng(0)
    alphas = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    falling = summary_of({a: list(1000 - 500 * a + rng.normal(0, 20, 5)) for a in alphas})
    out = per.trend_verdict(falling, "bellman_updates", budget=2000)
    assert out["verdict"] == "reproduced" and out["slope_ci95"][1] < 0 and out["ends_separated"]
    flat = summary_of({a: list(1000 + rng.normal(0, 50, 5)) for a in alphas})
    assert per.trend_verdict(flat, "bellman_updates", 2000)["verdict"] == "not reproduced"
    # Only the middle alphas are faster: not a trend, but better than uniform.
    bump = summary_of(
        {a: list(1000 - (400 if 0.2 < a < 0.8 else 0) + rng.normal(0, 10, 5)) for a in alphas}
    )
    out = per.trend_verdict(bump, "bellman_updates", 2000)
    assert out["verdict"] == "partly" and out["faster_than_uniform"] == [0.4, 0.6]
    # Never reached anywhere: all at the budget, no spread, no trend.
    none = summary_of({a: [None, None] for a in alphas})
    out = per.trend_verdict(none, "bellman_updates", 2000)
    assert out["verdict"] == "not reproduced" and out["slope_ci95"] == [0.0, 0.0]
    # Runs that never reach count as the budget.
    censored = summary_of({0.0: [None, None, None], 1.0: [100.0, 110.0, 120.0]})
    out = per.trend_verdict(censored, "bellman_updates", budget=5000)
    assert out["mean_censored"][0.0] == 5000 and out["verdict"] == "reproduced"


def test_ratio_ci95_is_paired_and_reproducible():
    rng = np.random.default_rng(1)
    optimum = rng.uniform(0, 1, 500)
    values = 0.8 * optimum
    ratio, lo, hi = per.ratio_ci95(values, optimum)
    assert ratio == pytest.approx(0.8) and lo == pytest.approx(0.8) and hi == pytest.approx(0.8)
    noisy = values + rng.normal(0, 0.1, 500)
    a, b = per.ratio_ci95(noisy, optimum, seed=3), per.ratio_ci95(noisy, optimum, seed=3)
    assert a == b and a[1] < a[0] < a[2]
    with pytest.raises(ValueError):
        per.ratio_ci95(values[:3], optimum)


def test_run_rendezvous_dqn_through_run_sweep():
    config = dict(
        total_env_steps=320,
        num_envs=16,
        hidden=(16,),
        batch_size=16,
        buffer_size=500,
        learning_starts=64,
        train_every=8,
        prioritized=True,
        per_alpha=0.5,
        eval_every=160,
        eval_episodes=0,
        eval_tasks=20,
    )
    rows = run_sweep([config], [0, 1], per.run_rendezvous_dqn, executor=_Inline(), progress=False)
    assert [r["status"] for r in rows] == ["ok", "ok"], rows[0]["error"]
    log = rows[0]["log"]
    assert [r["env_steps"] for r in log] == [0, 160, 320]
    assert all(np.isfinite(r["greedy_return"]) for r in log)
    assert rows[0]["optimum"] == pytest.approx(per.rendezvous_optimum(20))
    assert rows[0]["log"] != rows[1]["log"]
    assert 0 < rows[0]["optimum"] < 1


class _Inline:
    """A minimal in-process Executor (submit -> finished future) for a fast test."""

    def submit(self, fn, *args):
        from concurrent.futures import Future

        future = Future()
        future.set_result(fn(*args))
        return future

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def test_train_single_agent_logs_scores_against_the_optimum():
    delivery = DeliveryConfig("delivery_5x5")
    tasks = TaskSet(delivery, n_tasks=30, seed=0)
    config = DQNConfig(
        total_env_steps=512,
        num_envs=64,
        hidden=(16,),
        batch_size=32,
        buffer_size=1000,
        learning_starts=128,
        train_every=64,
        prioritized=True,
        eval_every=256,
        eval_episodes=0,
    )
    result = per.train_single_agent(config, delivery, tasks)
    assert [r["env_steps"] for r in result.log] == [0, 256, 512]
    for row in result.log:
        assert row["ratio_to_optimum"] == pytest.approx(row["return_mean"] / tasks.values.mean())
    with pytest.raises(ValueError, match="one drone"):
        per.train_single_agent(config, delivery.with_(n_agents=2), tasks)


def test_save_and_load_q_network(tmp_path):
    delivery = DeliveryConfig("delivery_5x5")
    config = DQNConfig(hidden=(8, 8))
    torch.manual_seed(0)
    net = QNetwork(onehot_size(5, 5, delivery.f_max), 5, (8, 8))
    meta = save_q_network(tmp_path / "m" / "net.pt", net, delivery, config, note="test")
    loaded, loaded_delivery, loaded_meta = load_q_network(tmp_path / "m" / "net.pt")
    assert loaded_meta == meta and meta["note"] == "test" and len(meta["config_hash"]) == 16
    assert loaded_delivery == delivery.with_(map=delivery.grid.text())
    assert loaded_delivery.grid.text() == delivery.grid.text()
    tasks = TaskSet(delivery, 16, seed=1)
    a = tasks.rollout(QPolicy(net, delivery)).returns
    b = tasks.rollout(QPolicy(loaded, loaded_delivery)).returns
    np.testing.assert_array_equal(a, b)
    # The hash follows the configs.
    other = save_q_network(tmp_path / "o.pt", net, delivery, DQNConfig(hidden=(8, 8), lr=0.1))
    assert other["config_hash"] != meta["config_hash"]
