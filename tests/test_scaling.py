"""Notebook 07's study functions (dronelib.study.scaling): the state-space rows, the training
costs, the fleet-size rows and continuous operation. The assignment jobs they call are tested in
test_assign_jobs.py."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from dronelib.assign.dispatch import FuelAwareDispatcher, simulate, tables_for
from dronelib.assign.ga import common_noise
from dronelib.assign.ga import simulate as ga_simulate
from dronelib.assign.scenario import Scenario, exact_policy_for
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import obs_size
from dronelib.env.spaces import states_per_agent
from dronelib.learn.dqn import DQNConfig, QNetwork
from dronelib.learn.policy import save_q_network
from dronelib.solve.exact import assignment_value, exact_value_matrix, optimal_assignment
from dronelib.solve.fuel_aware import least_risk, map_tasks, throughput_upper_bound
from dronelib.study import scaling

OBS = "relative"
BASE = DeliveryConfig("delivery_10x10")


@pytest.fixture(scope="module")
def model_path(net, tmp_path_factory):
    path = tmp_path_factory.mktemp("models") / "net.pt"
    save_q_network(path, net, BASE, DQNConfig(hidden=(16,)), OBS)
    return str(path)


@pytest.fixture(scope="module")
def critic_path(tmp_path_factory):
    """An untrained critic (one output) saved as ``study.drone_policy`` saves a fitted one."""
    torch.manual_seed(1)
    g = BASE.grid
    critic = QNetwork(obs_size(OBS, g.width, g.height, BASE.f_max), 1, (16,)).eval()
    path = tmp_path_factory.mktemp("models") / "critic.pt"
    save_q_network(path, critic, BASE, {"hidden": [16]}, OBS, learner="critic", outputs=1)
    return str(path)


def test_space_rows_count_from_the_definitions():
    rows = scaling.space_rows(agents=(1, 2, 10))
    one = states_per_agent(10, 10, 10)
    assert rows[0]["states"] == one and rows[1]["states"] == one**2
    assert rows[2]["state_actions"] == (5 * one) ** 10
    assert rows[1]["states_log10"] == pytest.approx(2 * math.log10(one))
    assert rows[0]["paper_states_log10"] == 7 and rows[2]["paper_state_actions_log10"] == 77
    assert rows[1]["paper_state_actions_log10"] is None


def test_training_costs_read_the_results_files_and_say_what_is_missing(tmp_path):
    assert {r["status"] for r in scaling.training_costs(tmp_path)} == {"not run yet"}
    payload = {
        "notebook": "04_correction",
        "profile": "full",
        "metrics": {"settings": {"10x10_n3": {"wall_s": {"mean": 12.5}}}},
    }
    (tmp_path / "04_correction.json").write_text(json.dumps(payload))
    five = {
        "notebook": "05_curriculum",
        "metrics": {"policy": {"train_wall_s": 3.0}, "dqn_policy": {"train_wall_s": 2.0}},
    }
    (tmp_path / "05_curriculum.json").write_text(json.dumps(five))
    rows = {r["key"]: r for r in scaling.training_costs(tmp_path)}
    assert rows["10x10_n3"]["wall_s"] == 12.5 and rows["10x10_n3"]["profile"] == "full"
    assert rows["10x10_n5"]["wall_s"] is None and rows["10x10_n5"]["status"] == "not run yet"
    assert rows["ppo_policy"]["wall_s"] == 3.0 and rows["dqn_policy"]["wall_s"] == 2.0


def test_fleet_run_rows_have_every_method_and_the_reference_is_the_best(model_path, critic_path):
    config = scaling.FleetConfig(6, model_path, critic_path, ga_generations=3)
    row = scaling.fleet_run(config, 0)
    for method in scaling.METHODS:
        assert row[f"{method}_s"] > 0
        assert row[f"{method}_return"] <= row["policy_optimal_return"] + 1e-9
        assert f"{method}_exact_return" in row
    # A fraction of a non-positive best (an untrained network) means nothing: None then.
    if row["policy_optimal_return"] > 0:
        assert row["policy_optimal_fraction"] == pytest.approx(1.0)
    else:
        assert row["policy_optimal_fraction"] is None
    assert row["shared_cells"] is False and row["n_agents"] == 6
    # Shared cells: every method runs, the paper's GA up to ga_max_agents.
    big = scaling.fleet_configs(
        (40,), model_path, ga_max_agents=30, ga_generations=2, critic=critic_path
    )[0]
    assert "ga" not in big.methods and "hungarian_value" in big.methods
    no_critic = scaling.fleet_configs((40,), model_path, ga_max_agents=30, ga_generations=2)[0]
    assert "hungarian_value" not in no_critic.methods
    assert scaling.fleet_run(big, 1)["shared_cells"] is True
    shared = scaling.fleet_run(
        scaling.FleetConfig(40, model_path, critic_path, ga_generations=2), 0
    )
    assert shared["shared_cells"] is True and shared["ga_generations_run"] <= 2
    assert shared["ga_return"] <= shared["policy_optimal_return"] + 1e-9
    with pytest.raises(ValueError, match="methods must be among"):
        scaling.FleetConfig(3, model_path, methods=("annealing",))
    # Without a network only greedy and the exact Hungarian run.
    cheap = scaling.FleetConfig(
        8, "", methods=("greedy_nearest", "hungarian_exact"), reference=False
    )
    row = scaling.fleet_run(cheap, 0)
    assert row["hungarian_exact_exact_return"] >= row["greedy_nearest_exact_return"] - 1e-9
    with pytest.raises(ValueError, match="model: "):
        scaling.fleet_run(scaling.FleetConfig(3, "", methods=("hungarian_value",)), 0)
    with pytest.raises(ValueError, match="critic: "):
        scaling.fleet_run(scaling.FleetConfig(3, model_path, methods=("hungarian_value",)), 0)


def test_fleet_table_groups_by_size_and_method():
    rows = [
        {"status": "ok", "n_agents": n, "greedy_nearest_s": 0.1 * s, "greedy_nearest_fraction": 0.5}
        for n in (2, 3)
        for s in (1, 2)
    ]
    table = scaling.fleet_table(rows)
    assert [(r["n_agents"], r["method"], r["runs"]) for r in table] == [
        (2, "greedy_nearest", 2),
        (3, "greedy_nearest", 2),
    ]
    assert table[0]["seconds"][0] == pytest.approx(0.15) and table[0]["fraction"][0] == 0.5
    with pytest.raises(RuntimeError, match="n_agents=4 failed"):
        scaling.fleet_table([{"status": "error", "n_agents": 4, "error": "boom"}])


def test_continuous_rows_run_each_rate_and_dispatcher():
    cfg = BASE.with_(n_agents=3)
    rows = scaling.continuous_rows(cfg, (0.1, 0.4), 3, 20, 0, {"greedy": ("greedy_nearest", None)})
    assert [(r["rate"], r["dispatcher"]) for r in rows] == [(0.1, "greedy"), (0.4, "greedy")]
    assert set(scaling.DISPATCH_METRICS) <= set(rows[0])
    assert rows[1]["waiting"]["episodes"] == 3


def test_continuous_rows_with_every_task_solved_up_front_match_simulate():
    cfg = DeliveryConfig("delivery_5x5", n_agents=3)
    # 1.0 x 40 x 4 expected arrivals exceed a quarter of the 552 tasks: all solved up front.
    rows = scaling.continuous_rows(cfg, (1.0,), 4, 40, 2, {"exact": ("hungarian_myopic", None)})
    direct = simulate(cfg, 4, 40, 1.0, dispatch="hungarian_myopic", seed=[2, 1000])
    for metric in ("deliveries_per_100", "waiting", "lost"):
        assert rows[0][metric]["mean"] == pytest.approx(getattr(direct, metric).mean())


def test_continuous_rows_report_the_bound_the_windows_and_the_second_half():
    cfg = DeliveryConfig(map="F.....\n..#...\n...#..\n.....F", n_agents=3, f_max=7)
    fuel_aware = FuelAwareDispatcher(-3.0)
    dispatchers = {"myopic": ("hungarian_myopic", None), "fuel_aware": (fuel_aware, None)}
    rows = scaling.continuous_rows(cfg, (0.2, 0.5), 3, 60, 1, dispatchers, window=20)
    direct = simulate(cfg, 3, 60, 0.5, dispatch=fuel_aware, seed=[1, 500])
    row = next(r for r in rows if r["dispatcher"] == "fuel_aware" and r["rate"] == 0.5)
    assert row["steps"] == 60 and len(row["windows"]) == 3
    bound = 100 * throughput_upper_bound(cfg.with_(shared_cells=True), 3, 0.5)
    assert row["upper_bound"] == pytest.approx(bound) and bound <= 50.0 + 1e-9
    fraction = direct.deliveries_per_100 / bound
    assert row["upper_bound_fraction"]["mean"] == pytest.approx(fraction.mean())
    assert row["sustained_per_100"]["mean"] == pytest.approx(
        direct.deliveries_per_100_after(30).mean()
    )
    assert row["refuels"]["mean"] == pytest.approx(direct.refuels.mean())
    windows = direct.deliveries_per_window(20).mean(axis=0)
    assert [w["mean"] for w in row["windows"]] == pytest.approx(windows)


@pytest.mark.parametrize("replan", [False, True])
def test_the_frontier_runs_the_fuel_aware_dispatcher_at_each_cost(replan):
    cfg = DeliveryConfig(map="F.....\n..#...\n...#..\n.....F", n_agents=3, f_max=7)
    rows = scaling.stranded_frontier(cfg, (0.5,), 3, 60, 1, costs=(-3, -30.0), replan=replan)
    assert [(r["stranded"], r["rate"]) for r in rows] == [(-3.0, 0.5), (-30.0, 0.5)]
    for row in rows:
        direct = simulate(
            cfg, 3, 60, 0.5, dispatch=FuelAwareDispatcher(row["stranded"], replan), seed=[1, 500]
        )
        for metric in ("deliveries_per_100", "lost", "refuels", "idle_share"):
            assert row[metric]["mean"] == pytest.approx(getattr(direct, metric).mean())
        dispatch = FuelAwareDispatcher(row["stranded"], replan)
        share = dispatch.takes_from_stations(tables_for(cfg, dispatch), *map_tasks(cfg)).mean()
        assert row["acceptance_share"] == pytest.approx(share)
        assert row["acceptance_per_100"] == pytest.approx(100 * 0.5 * share)
    assert rows[0]["acceptance_share"] > rows[1]["acceptance_share"]


def test_the_stranded_protocol_scores_every_cost_on_its_tuning_seeds():
    cfg = DeliveryConfig(map="F.....\n..#...\n...#..\n.....F", n_agents=3, f_max=7)
    protocol = scaling.stranded_protocol(0, 2, 30, rates=(0.3,))
    assert protocol.tuning_seeds == (10_000, 10_001) and protocol.seeds == (0,)
    record = scaling.tune_stranded(cfg, protocol, 2, 30, rates=(0.3,))
    assert [t["settings"]["stranded"] for t in record["trials"]] == list(scaling.STRANDED_SPACE)
    want = simulate(
        cfg, 2, 30, 0.3, dispatch=FuelAwareDispatcher(-3.0), seed=[10_001, 300]
    ).deliveries_per_100_after(15)
    assert record["trials"][1]["scores"][1] == pytest.approx(want.mean())
    best = max(record["trials"], key=lambda t: t["score"])
    assert record["chosen"] == best["settings"]


def test_risk_summary_counts_the_share_of_tasks_under_each_level():
    cfg = DeliveryConfig(map="F.....\n..#...\n...#..\n.....F", f_max=7)
    summary = scaling.risk_summary(cfg)
    risk = least_risk(cfg, *map_tasks(cfg))
    assert summary["tasks"] == summary["of"] == risk.size
    for level, share in summary["share_at_most"].items():
        assert share == pytest.approx((risk <= float(level)).mean())
    assert scaling.risk_summary(cfg, tasks=10)["tasks"] == 10


def test_shared_cell_assignments_fly_as_the_exact_model_values_them():
    # With shared cells a drone may be handed a packet lying on its own start cell (or a
    # delivery point there). The env picks up only on arrival after a step, as the exact model
    # backs it up: the mean rollout return of such an assignment under the exact policy must be
    # the exact value matrix's total for it.
    cfg = scaling.fleet_config(BASE.with_(horizon=30), 40)
    starts, packets, dests = scaling.draw_fleet(cfg, 3)
    values = exact_value_matrix(cfg, starts, packets, dests)[0]
    perm = optimal_assignment(values)[0]
    # Hand drone 0 a packet on its own cell: move its packet onto its start.
    assert dests[perm[0]] != starts[0]
    packets[perm[0]] = starts[0]
    values = exact_value_matrix(cfg, starts, packets, dests)[0]
    xy = [np.stack(np.divmod(a, cfg.grid.width)[::-1], axis=1) for a in (starts, packets, dests)]
    scenario = Scenario(*xy, shared_cells=True)
    with pytest.raises(ValueError, match="Scenario.shared_cells"):
        ga_simulate(scenario, perm[None], None, BASE, None)
    with pytest.raises(ValueError, match="coincides"):
        Scenario(*xy)
    noise = common_noise(cfg, 4000, 40, 0)
    returns = ga_simulate(scenario, perm[None], exact_policy_for(scenario, cfg), cfg, noise)[0]
    expected = assignment_value(values, perm)
    se = returns.std(ddof=1) / math.sqrt(returns.size)
    assert abs(returns.mean() - expected) < 4 * se + 1e-9, (returns.mean(), expected, se)
