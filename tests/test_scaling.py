"""Notebook 07's study functions (dronelib.study.scaling): value matrices against loops and the
solvers they stand for, the cell-level greedy against the baseline, the noise-free GA, the
fleet-size rows and continuous operation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from dronelib.assign.baselines import greedy_nearest, grid_distances, hungarian_on_values
from dronelib.assign.dispatch import ExactTables, simulate
from dronelib.assign.ga import GAConfig, common_noise
from dronelib.assign.ga import simulate as ga_simulate
from dronelib.assign.scenario import Scenario, exact_policy_for, random_scenarios
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import drone_states, obs_size
from dronelib.env.spaces import states_per_agent
from dronelib.learn.dqn import DQNConfig, QNetwork
from dronelib.learn.policy import QPolicy, save_q_network
from dronelib.solve.exact import exact_value_matrix
from dronelib.study import scaling
from dronelib.study.assignment import policy_value_matrices, q_estimate_matrices

OBS = "relative"
BASE = DeliveryConfig("delivery_10x10")


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    g = BASE.grid
    return QNetwork(obs_size(OBS, g.width, g.height, BASE.f_max), 5, (16,)).eval()


@pytest.fixture(scope="module")
def model_path(net, tmp_path_factory):
    path = tmp_path_factory.mktemp("models") / "net.pt"
    save_q_network(path, net, BASE, DQNConfig(hidden=(16,)), OBS)
    return str(path)


def flat_scenario(n: int, seed: int):
    scenario = random_scenarios(BASE.with_(n_agents=n), 1, seed)[0]
    return scenario, scenario.flat(BASE.grid.width)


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


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_greedy_nearest_cells_is_the_baselines_greedy(seed):
    scenario, (starts, packets, _) = flat_scenario(12, seed)
    ours = scaling.greedy_nearest_cells(BASE.grid, starts, packets)
    assert np.array_equal(ours, greedy_nearest(scenario, BASE.with_(n_agents=12)))


def brute_greedy(grid, starts, packets):
    """The baseline's rule as a plain O(n^3) loop, for shared cells."""
    dist = grid_distances(grid, packets)[:, starts].T
    dist[np.isinf(dist)] = grid.n_cells
    perm = np.full(len(starts), -1)
    for _ in range(len(starts)):
        i, j = np.unravel_index(np.argmin(dist), dist.shape)
        perm[i] = j
        dist[i, :] = np.inf
        dist[:, j] = np.inf
    return perm


def test_greedy_nearest_cells_with_shared_cells_matches_a_loop():
    cfg = scaling.fleet_config(BASE, 60)
    assert cfg.shared_cells
    starts, packets, _ = scaling.draw_fleet(cfg, 3)
    assert len(np.unique(starts)) < 60  # some drones share a cell
    ours = scaling.greedy_nearest_cells(cfg.grid, starts, packets)
    assert np.array_equal(ours, brute_greedy(cfg.grid, starts, packets))
    assert np.array_equal(np.sort(ours), np.arange(60))


def test_q_value_matrix_equals_a_loop_over_pairs_and_the_scenario_version(net):
    cfg = scaling.fleet_config(BASE, 40)
    starts, packets, dests = scaling.draw_fleet(cfg, 1)
    q = scaling.q_value_matrix(net, cfg, starts, packets, dests, OBS, chunk=97)
    policy = QPolicy(net, cfg.with_(n_agents=1), OBS)
    for i, j in [(0, 0), (3, 17), (39, 2), (12, 12)]:
        state = drone_states(10, starts[i], cfg.f_max, packets[j], dests[j], False)[None]
        assert q[i, j] == pytest.approx(float(policy.q_of_states(state)[0, 1:].max()), abs=1e-6)
    scenario, flat = flat_scenario(6, 4)
    ours = scaling.q_value_matrix(net, BASE, *flat, OBS)
    assert np.allclose(ours, q_estimate_matrices(net, BASE, [scenario], OBS)[0], atol=1e-6)


def test_exact_and_policy_matrices_match_the_solvers(net):
    scenario, flat = flat_scenario(5, 7)
    assert np.allclose(scaling.exact_matrix(BASE, *flat), exact_value_matrix(BASE, *flat)[0])
    ours = scaling.policy_matrix(net, BASE, *flat, OBS)
    assert np.allclose(ours, policy_value_matrices(net, BASE, [scenario], OBS)[0])


def test_noise_free_ga_fitness_is_the_sum_of_the_matrix_entries():
    values = np.random.default_rng(0).normal(size=(7, 7))
    result = scaling.evolve_on_values(values, GAConfig(seed=3, generations=15))
    assert result.fitness == pytest.approx(values[np.arange(7), result.perm].sum())
    assert np.all(np.diff(result.history) >= 0) and result.n_rollouts == 0
    best = scaling.assignment_total(values, hungarian_on_values(values))
    assert result.fitness <= best + 1e-12
    # Same seed, same search.
    again = scaling.evolve_on_values(values, GAConfig(seed=3, generations=15))
    assert np.array_equal(again.perm, result.perm)
    one = scaling.evolve_on_values(np.array([[2.0]]))
    assert one.perm.tolist() == [0] and one.fitness == 2.0
    with pytest.raises(ValueError, match="values must be an"):
        scaling.evolve_on_values(np.zeros((2, 3)))


def test_fleet_run_rows_have_every_method_and_the_reference_is_the_best(model_path):
    config = scaling.FleetConfig(6, model_path, ga_generations=3)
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
    big = scaling.fleet_configs((40,), model_path, ga_max_agents=30, ga_generations=2)[0]
    assert "ga" not in big.methods
    assert scaling.fleet_run(big, 1)["shared_cells"] is True
    shared = scaling.fleet_run(scaling.FleetConfig(40, model_path, ga_generations=2), 0)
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
        scaling.fleet_run(scaling.FleetConfig(3, "", methods=("hungarian_q",)), 0)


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


def test_q_dispatcher_and_continuous_rows(net):
    cfg = BASE.with_(n_agents=3)
    dispatch = scaling.QDispatcher(net, OBS)
    result = simulate(cfg, 2, 30, 0.3, dispatch=dispatch, policy=QPolicy(net, cfg, OBS), seed=0)
    taken = result.packet_drone >= 0
    assert result.arrived.sum() > 0 and taken.any()
    tables = ExactTables(cfg.with_(shared_cells=True))
    drones, packets = dispatch(
        np.array([5, 6]), np.array([10, 10]), np.array([5, 7]), np.array([8, 9]), tables
    )
    assert not any(np.array([5, 6])[drones] == np.array([5, 7])[packets])  # never its own cell
    rows = scaling.continuous_rows(cfg, (0.1, 0.4), 3, 20, 0, {"greedy": ("greedy_nearest", None)})
    assert [(r["rate"], r["dispatcher"]) for r in rows] == [(0.1, "greedy"), (0.4, "greedy")]
    assert set(scaling.DISPATCH_METRICS) <= set(rows[0])
    assert rows[1]["waiting"]["episodes"] == 3


def test_continuous_rows_with_every_task_solved_up_front_match_simulate():
    cfg = DeliveryConfig("delivery_5x5", n_agents=3)
    # 1.0 x 40 x 4 expected arrivals exceed a quarter of the 552 tasks: all solved up front.
    rows = scaling.continuous_rows(cfg, (1.0,), 4, 40, 2, {"exact": ("hungarian_exact", None)})
    direct = simulate(cfg, 4, 40, 1.0, dispatch="hungarian_exact", seed=[2, 1000])
    for metric in ("deliveries_per_100", "waiting", "lost"):
        assert rows[0][metric]["mean"] == pytest.approx(getattr(direct, metric).mean())


def test_ga_dispatcher_hands_out_only_worthwhile_pairs_and_matches_hungarian_on_small_cases():
    from dronelib.assign.dispatch import ExactTables, hungarian_exact, simulate

    cfg = DeliveryConfig("delivery_5x5", n_agents=3, shared_cells=True)
    tables = ExactTables(cfg)
    rng = np.random.default_rng(0)
    free = cfg.grid.free_cells[:, 1] * cfg.grid.width + cfg.grid.free_cells[:, 0]
    ga = scaling.GADispatcher()
    for k, m in ((3, 2), (2, 3), (3, 3), (1, 4)):
        idle = rng.choice(free, k)
        fuel = rng.integers(1, cfg.f_max + 1, k)
        packets = rng.choice(free, m, replace=False)
        dests = np.array([rng.choice(free[free != p]) for p in packets])
        drone, packet = ga(idle, fuel, packets, dests, tables)
        assert np.unique(drone).size == drone.size and np.unique(packet).size == packet.size
        rows = tables.rows(packets, dests)
        values = tables.values[rows[packet], 0, fuel[drone], idle[drone]]
        assert (values > 0).all() and (idle[drone] != packets[packet]).all()
        # With at most 4 x 4 pairs the GA finds the optimum the Hungarian method finds.
        hd, hp = hungarian_exact(idle, fuel, packets, dests, tables)
        best = tables.values[rows[hp], 0, fuel[hd], idle[hd]].sum()
        assert values.sum() == pytest.approx(best)
    result = simulate(cfg, 2, 30, 0.3, dispatch=ga, seed=1, tables=tables)
    assert result.delivered.sum() > 0


def test_shared_cell_assignments_fly_as_the_exact_model_values_them():
    # With shared cells a drone may be handed a packet lying on its own start cell (or a
    # delivery point there). The env picks up only on arrival after a step, as the exact model
    # backs it up: the mean rollout return of such an assignment under the exact policy must be
    # the exact value matrix's total for it.
    cfg = scaling.fleet_config(BASE.with_(horizon=30), 40)
    starts, packets, dests = scaling.draw_fleet(cfg, 3)
    values = scaling.exact_matrix(cfg, starts, packets, dests)
    perm = hungarian_on_values(values)
    # Hand drone 0 a packet on its own cell: move its packet onto its start.
    assert dests[perm[0]] != starts[0]
    packets[perm[0]] = starts[0]
    values = scaling.exact_matrix(cfg, starts, packets, dests)
    xy = [np.stack(np.divmod(a, cfg.grid.width)[::-1], axis=1) for a in (starts, packets, dests)]
    scenario = Scenario(*xy, shared_cells=True)
    with pytest.raises(ValueError, match="Scenario.shared_cells"):
        ga_simulate(scenario, perm[None], None, BASE, None)
    with pytest.raises(ValueError, match="coincides"):
        Scenario(*xy)
    noise = common_noise(cfg, 4000, 40, 0)
    returns = ga_simulate(scenario, perm[None], exact_policy_for(scenario, cfg), cfg, noise)[0]
    expected = scaling.assignment_total(values, perm)
    se = returns.std(ddof=1) / math.sqrt(returns.size)
    assert abs(returns.mean() - expected) < 4 * se + 1e-9, (returns.mean(), expected, se)
