"""Notebook 03's library side: the C3 rule, the ratio interval, single-drone training and saved
single-drone networks (its rendezvous runs and curves: test_rendezvous.py, test_curves.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dronelib.common.io import CorruptFileError
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import onehot_size
from dronelib.learn.dqn import DQNConfig, QNetwork
from dronelib.learn.policy import QPolicy, load_q_network, save_q_network
from dronelib.solve.taskset import TaskSet
from dronelib.study import per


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


def test_the_single_drone_run_is_kept_and_read_back(tmp_path, caplog):
    delivery = DeliveryConfig("delivery_5x5")
    tasks = TaskSet(delivery, n_tasks=10, seed=0)
    config = DQNConfig(
        total_env_steps=256,
        num_envs=64,
        hidden=(8,),
        batch_size=16,
        buffer_size=500,
        learning_starts=64,
        train_every=64,
        eval_every=128,
        eval_episodes=0,
    )
    path = tmp_path / "models" / "run.pt"
    first, loaded = per.load_or_train_single_agent(config, delivery, tasks, path)
    assert not loaded and path.is_file()
    again, loaded = per.load_or_train_single_agent(config, delivery, tasks, path)
    assert loaded and again.wall_s == first.wall_s
    assert [r["return_mean"] for r in again.log] == [r["return_mean"] for r in first.log]
    for a, b in zip(first.q_network.parameters(), again.q_network.parameters(), strict=True):
        assert torch.equal(a, b)
    other_tasks = TaskSet(delivery, n_tasks=10, seed=1)  # another evaluation: trained again
    with caplog.at_level("WARNING"):
        _, loaded = per.load_or_train_single_agent(config, delivery, other_tasks, path)
    assert not loaded and str(path) in caplog.text
    path.write_bytes(b"garbage")
    with pytest.raises(CorruptFileError, match="run.pt"):
        per.load_or_train_single_agent(config, delivery, tasks, path)
    assert path.read_bytes() == b"garbage"


# ---------------------------------------------------------------- C5's tuning and seeds
def test_d10_config_is_the_hand_set_run_at_the_first_trial():
    dqn = per.d10_config(per.C5_HAND_SET, 5_632_000, 512_000)
    assert (dqn.lr, dqn.target_update_every, dqn.train_every, dqn.batch_size) == (
        5e-4,
        1000,
        64,
        256,
    )
    assert per.d10_config({"lr": 1.5e-3}, 1000, 500).lr == 1.5e-3
    with pytest.raises(ValueError, match=r"unknown knob\(s\) \['batch_size'\]"):
        per.d10_config({"batch_size": 32}, 1000, 500)
    name = per.model_name(per.C5_HAND_SET, 0)
    assert name == "03_per_c5_lr0.0005_target_update_every1000_seed0.pt"
    from dronelib.study.pipeline import REPO_ROOT

    assert (REPO_ROOT / "models" / name).is_file()  # the committed hand-set run, seed 0


def _row(ratio, values=(0.1, 0.2), optimum=(0.3, 0.3), seed=0):
    return {
        "values": list(values),
        "optimum": list(optimum),
        "exact_ratio": ratio,
        "optimum_mean": float(np.mean(optimum)),
        "rollout": {
            "return_mean": 0.1,
            "return_ci95": [0.05, 0.15],
            "success_rate": 0.5,
            "optimal_success_rate": 0.7,
        },
        "bellman_updates": 100,
        "wall_s": 2.0,
        "seed": seed,
    }


def test_pool_seeds_takes_the_interval_over_seeds_and_over_tasks_for_one():
    rows = [_row(0.3, (0.1, 0.1)), _row(0.5, (0.2, 0.2)), _row(0.4, (0.15, 0.15))]
    pooled = per.pool_seeds(rows)
    assert pooled["ratio"][0] == pytest.approx(0.4) and pooled["n_seeds"] == 3
    assert pooled["ratio"][1] < 0.4 < pooled["ratio"][2]
    assert pooled["value"][0] == pytest.approx(0.15)
    one = per.pool_seeds([_row(0.5, (0.1, 0.2))])
    assert one["ratio"] == list(per.ratio_ci95([0.1, 0.2], [0.3, 0.3]))
    assert one["rollout_return"] == [0.1, 0.05, 0.15]


def test_the_c5_tuning_record_is_kept_and_read_back(tmp_path, caplog):
    from dronelib.study.tuning import TuningProtocol

    delivery = DeliveryConfig("delivery_5x5", n_agents=1)
    calls = []

    def fake_sweep(runs, seeds, fn):
        calls.append(len(runs))
        return [
            {"status": "ok", "error": None, "exact_ratio": r.dqn.lr * 1000 + s / 100}
            for r in runs
            for s in seeds
        ]

    def make_run(settings):
        return per.SingleAgentRun(per.d10_config(settings, 1000, 500), delivery, 10, 3)

    protocol = TuningProtocol("C5", per.C5_SPACE, "b", "m", (10_000, 10_001), (0,))
    path = tmp_path / "tuning.json"
    record, loaded = per.load_or_tune_single_agent(protocol, make_run, path, fake_sweep)
    assert not loaded and record["chosen"]["lr"] == 1.5e-3 and calls == [4]
    assert record["trials"][0]["scores"] == pytest.approx([0.5 + 100, 0.5 + 100.01])
    again, loaded = per.load_or_tune_single_agent(protocol, make_run, path, fake_sweep)
    assert loaded and again == record and calls == [4]
    other = TuningProtocol("C5", per.C5_SPACE, "b", "m", (10_002, 10_003), (0,))
    with caplog.at_level("WARNING"):
        per.load_or_tune_single_agent(other, make_run, path, fake_sweep)
    assert calls == [4, 4] and "another protocol's record" in caplog.text
    path.write_text('{"key": "x", "record": {"claim": "C5"}}')
    with pytest.raises(CorruptFileError, match="tuning.json"):
        per.load_or_tune_single_agent(protocol, make_run, path, fake_sweep)
    assert path.read_text() == '{"key": "x", "record": {"claim": "C5"}}'  # left as it is
