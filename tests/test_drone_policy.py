"""The study's PPO runs: exact scores in the log, saved networks reused, never replaced blindly."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from dronelib.common.io import CorruptFileError
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import obs_size
from dronelib.env.rollout import RandomPolicy, rollout
from dronelib.learn.bench import BenchConfig
from dronelib.learn.diagnostics import exact_scorer
from dronelib.learn.dqn import QNetwork
from dronelib.solve.exact import task_values
from dronelib.solve.single_drone import SingleDroneModel
from dronelib.study.drone_policy import (
    BenchRun,
    bench_cost,
    bench_path,
    bench_runs,
    bench_table,
    critic_model_path,
    final_scores,
    load_or_train_ppo,
    policy_report,
    ppo_model_path,
    read_drone_policy,
    run_bench,
    seed_summary,
    study_policy,
)
from dronelib.study.profiles import bench_configs, ppo_config
from dronelib.study.sweeps import run_sweep

CFG5 = DeliveryConfig(map="delivery_5x5")


def test_ppo_runs_are_saved_reused_and_retrained_only_for_another_config(tmp_path, caplog):
    config = dataclasses.replace(ppo_config("smoke", 0), total_env_steps=4_096, eval_every=2_048)
    scorer = exact_scorer(CFG5, 20, seed=1)
    path = tmp_path / "ppo.pt"
    first = load_or_train_ppo(config, path, CFG5, scorer)
    assert not first.loaded and path.exists()
    assert [row["env_steps"] for row in first.log] == [0, 2048, 4096]
    assert all("ratio_to_optimum" in row and "regret_mean" in row for row in first.log)
    again = load_or_train_ppo(config, path, CFG5, scorer)
    assert again.loaded and again.wall_s == first.wall_s
    np.testing.assert_equal(again.log, first.log)  # NaN-aware: step 0 has no losses yet
    for a, b in zip(first.actor.parameters(), again.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    assert final_scores(again)["env_steps"] == 4096
    other = dataclasses.replace(config, seed=1)
    with caplog.at_level(logging.WARNING):
        retrained = load_or_train_ppo(other, path, CFG5, scorer)
    assert not retrained.loaded and str(path) in caplog.text


def test_a_corrupt_saved_run_stops_with_its_path(tmp_path):
    path = tmp_path / "ppo.pt"
    path.write_bytes(b"not a torch file")
    with pytest.raises(CorruptFileError, match="ppo.pt"):
        load_or_train_ppo(ppo_config("smoke", 0), path, CFG5)
    assert path.read_bytes() == b"not a torch file"


def _network(delivery: DeliveryConfig, seed: int = 0) -> torch.nn.Module:
    g = delivery.grid
    torch.manual_seed(seed)
    return QNetwork(obs_size("relative", g.width, g.height, delivery.f_max), 5, (16,)).eval()


def test_the_uniformly_random_policy_s_exact_value_matches_its_rollouts():
    """Backward induction with the mean over the four moves against 20,000 random episodes of
    one task: within four standard errors."""
    cfg = CFG5.with_(n_agents=1)
    env = DeliveryEnv(cfg, 20_000, seed=3)
    env.cell[:] = env.cell[0]
    env.task_packet[:] = env.task_packet[0]
    env.task_dest[:] = env.task_dest[0]
    start = env.cell[0, 0]
    exact = SingleDroneModel.of(cfg).uniform_random(env.task_packet[:1, 0], env.task_dest[:1, 0])
    value = exact.start_value(np.array([start]))[0]
    returns = rollout(env, RandomPolicy(4), cfg.gamma).returns
    assert abs(returns.mean() - value) < 4 * returns.std() / np.sqrt(len(returns))


def test_policy_report_agrees_with_the_exact_scorer_and_its_own_definitions():
    net = _network(CFG5)
    report = policy_report(net, CFG5, 25, seed=2)
    scores = exact_scorer(CFG5, 25, seed=2)(net)
    assert report["ratio_to_optimum"] == pytest.approx(scores["ratio_to_optimum"])
    assert report["regret_mean"] == pytest.approx(scores["regret_mean"])
    env = DeliveryEnv(CFG5, 25, 2)
    optimum = task_values(CFG5, env.cell[:, 0], env.task_packet[:, 0], env.task_dest[:, 0])
    assert report["optimum_mean"] == pytest.approx(optimum.mean())
    v, v_star, v_rand = report["return_mean"], report["optimum_mean"], report["random_mean"]
    assert report["normalized_score"] == pytest.approx((v - v_rand) / (v_star - v_rand))
    assert report["regret"].shape == (25,) and (report["regret"] >= -1e-9).all()
    assert 0 <= report["success_rate"] <= 1 and 0 <= report["optimal_success_rate"] <= 1
    assert report["diagnostics"]["regret_mean"] == pytest.approx(report["regret_mean"])


def test_seed_summary_and_the_bench_table(tmp_path):
    assert seed_summary([1.0, 1.0])["ci95"] == [1.0, 1.0]
    config = BenchConfig(train_tasks=5, eval_tasks=5, gradient_steps=4, batch_size=8, eval_every=2)
    sweep = [BenchRun(config, str(tmp_path))]
    rows = run_sweep(sweep, [0, 1], run_bench, progress=False)
    assert all(r["status"] == "ok" for r in rows), rows[0]["error"]
    (line,) = bench_table(rows)
    assert line["gradient_steps"] == 4 and line["seeds"] == [0, 1] and not line["loaded"]
    finals = [r["final"]["ratio_to_optimum"] for r in rows]
    assert line["ratio_to_optimum"]["mean"] == pytest.approx(np.mean(finals))
    # Each fit is kept with its log, and read back as it was.
    for seed in (0, 1):
        assert bench_path(tmp_path, dataclasses.replace(config, seed=seed)).exists()
    again = run_sweep(sweep, [0, 1], run_bench, progress=False)
    assert all(r["loaded"] for r in again)
    assert [r["log"] for r in again] == [r["log"] for r in rows]
    assert bench_table(again)[0]["loaded"]
    # Without a folder nothing is kept: the same fit again.
    (fresh,) = run_sweep([BenchRun(config)], [0], run_bench, progress=False)
    ratios = lambda log: [row["ratio_to_optimum"] for row in log]  # noqa: E731 (wall_s differs)
    assert not fresh["loaded"] and ratios(fresh["log"]) == ratios(rows[0]["log"])


def test_bench_configs_of_each_profile_include_the_long_classification_fit():
    for profile in ("smoke", "full"):
        runs = bench_runs(profile, "out")
        configs = [r.bench for r in runs]
        assert configs == bench_configs(profile)
        longest = max(runs, key=lambda r: r.bench.gradient_steps)
        assert longest.bench.loss == "classification"
        # The sweep starts it first (run_sweep's cost), so it runs beside the short fits.
        assert max(runs, key=bench_cost) is longest
        assert {c.loss for c in configs} == {"regression", "advantage", "classification"}


def test_the_study_policy_is_trained_once_then_read_from_its_file(tmp_path):
    first = study_policy("smoke", tmp_path, 0)
    assert not first.loaded and ppo_model_path(tmp_path, 0).exists()
    assert "ratio_to_optimum" in first.log[-1]
    again = study_policy("smoke", tmp_path, 0)
    assert again.loaded
    np.testing.assert_equal(again.log, first.log)


def test_the_committed_drone_policy_and_critic_are_read_and_a_missing_file_is_named(tmp_path):
    root = Path(__file__).resolve().parents[1]
    actor, meta, critic = read_drone_policy(ppo_model_path(root, 0), critic_model_path(root, 0))
    assert meta["obs"] == "relative"
    obs = torch.zeros(1, actor.net[0].in_features)
    assert actor(obs).shape == (1, 5) and critic(obs).shape == (1, 1)
    for model, critic_file, named in (
        (tmp_path / "none.pt", critic_model_path(root, 0), "none.pt"),
        (ppo_model_path(root, 0), tmp_path / "no_critic.pt", "no_critic.pt"),
    ):
        with pytest.raises(FileNotFoundError, match=named):
            read_drone_policy(model, critic_file)
