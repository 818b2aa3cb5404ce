"""The study's one place for each assignment job: the Hungarian solver (``solve.exact.best_pairs``
and ``optimal_assignment``) against brute force, the one greedy nearest
(``assign.baselines.greedy_nearest_pairs``) against plain loops for both metrics, the value
matrices (``assign.values``) against loops and the solvers they stand for, the noise-free GA, and
the dispatchers built on them (``assign.dispatch``)."""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dronelib.assign.baselines import (
    greedy_nearest,
    greedy_nearest_assignment,
    greedy_nearest_pairs,
    grid_distances,
)
from dronelib.assign.dispatch import (
    ExactTables,
    GADispatcher,
    ValueDispatcher,
    hungarian_myopic,
    simulate,
)
from dronelib.assign.dispatch import greedy_nearest as greedy_dispatch
from dronelib.assign.ga import GAConfig, evolve_on_values
from dronelib.assign.scenario import flat_cells, random_scenarios
from dronelib.assign.values import critic_value_matrix, policy_value_matrix
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import drone_states, encode, obs_size
from dronelib.learn.dqn import QNetwork
from dronelib.learn.exact_q import TabularV
from dronelib.learn.policy import QPolicy, greedy_start_values
from dronelib.solve.exact import (
    assignment_value,
    best_pairs,
    exact_start_values,
    exact_value_matrix,
    optimal_assignment,
)
from dronelib.study import scaling

OBS = "relative"
BASE = DeliveryConfig("delivery_10x10")


@pytest.fixture(scope="module")
def critic():
    """An untrained critic (one output) on 10x10, relative observation."""
    torch.manual_seed(1)
    g = BASE.grid
    return QNetwork(obs_size(OBS, g.width, g.height, BASE.f_max), 1, (16,)).eval()


def flat_scenario(n: int, seed: int):
    scenario = random_scenarios(BASE.with_(n_agents=n), 1, seed)[0]
    return scenario, scenario.flat(BASE.grid.width)


# ------------------------------------------------------------------------------ Hungarian
def brute_pairs(values, allowed, idle):
    """The best total over every way to pair rows with distinct columns (all min(k, m) rows
    paired unless ``idle``), by enumeration."""
    k, m = values.shape
    best = -np.inf
    sizes = range(min(k, m) + 1) if idle else [min(k, m)]
    for size in sizes:
        for rows in itertools.combinations(range(k), size):
            for cols in itertools.permutations(range(m), size):
                pairs = list(zip(rows, cols, strict=True))
                if all(allowed[r, c] for r, c in pairs):
                    best = max(best, sum(values[r, c] for r, c in pairs))
    return best


@settings(max_examples=80, deadline=None)
@given(
    st.integers(1, 4), st.integers(1, 4), st.booleans(), st.booleans(), st.integers(0, 2**32 - 1)
)
def test_best_pairs_is_the_brute_force_optimum(k, m, idle, restrict, seed):
    rng = np.random.default_rng(seed)
    values = rng.normal(size=(k, m))
    allowed = rng.random((k, m)) < 0.7 if restrict else np.ones((k, m), bool)
    rows, cols = best_pairs(values, allowed, idle=idle)
    assert np.unique(rows).size == rows.size and np.unique(cols).size == cols.size
    assert allowed[rows, cols].all()
    if idle:
        assert (values[rows, cols] > 0).all()
    brute = brute_pairs(values, allowed, idle)  # with idle, the empty pairing (0) counts
    if np.isfinite(brute):  # without idle, brute is -inf when no full pairing is allowed
        assert values[rows, cols].sum() == pytest.approx(brute)
        assert idle or rows.size == min(k, m)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 7), st.integers(0, 2**32 - 1))
def test_optimal_assignment_of_one_matrix_is_the_brute_force_optimum(n, seed):
    values = np.random.default_rng(seed).normal(size=(n, n))
    perm, total = optimal_assignment(values)
    best = max(values[np.arange(n), list(p)].sum() for p in itertools.permutations(range(n)))
    assert sorted(perm.tolist()) == list(range(n))
    assert total == pytest.approx(best) and assignment_value(values, perm) == pytest.approx(best)


def test_best_pairs_names_bad_matrices():
    with pytest.raises(ValueError, match="values must be a"):
        best_pairs(np.ones(3))
    with pytest.raises(ValueError, match="allowed must have"):
        best_pairs(np.ones((2, 2)), np.ones((2, 3), bool))
    with pytest.raises(ValueError, match="values must be finite"):
        best_pairs(np.array([[np.nan, 1.0]]))


# ------------------------------------------------------------------------- greedy nearest
def loop_greedy(dist, barred):
    """The greedy rule as a plain loop over a (k, m) distance matrix."""
    dist = np.where(barred, np.inf, dist).astype(np.float64)
    pairs = []
    for _ in range(min(dist.shape)):
        i, j = np.unravel_index(np.argmin(dist), dist.shape)
        if not np.isfinite(dist[i, j]):
            break
        pairs.append((i, j))
        dist[i, :] = np.inf
        dist[:, j] = np.inf
    return pairs


def free_flat(config):
    g = config.grid
    return g.free_cells[:, 1] * g.width + g.free_cells[:, 0]


@pytest.mark.parametrize("metric", ["path", "manhattan"])
@pytest.mark.parametrize("own_cell", [True, False])
@pytest.mark.parametrize("k,m", [(12, 12), (7, 15), (15, 4), (60, 60)])
def test_greedy_nearest_pairs_match_a_loop_over_every_pair(metric, own_cell, k, m):
    rng = np.random.default_rng(k * 100 + m)
    free = free_flat(BASE)
    drones, packets = rng.choice(free, k), rng.choice(free, m)  # cells shared at random
    if metric == "path":
        dist = grid_distances(BASE.grid, packets)[:, drones].T
        dist[np.isinf(dist)] = BASE.grid.n_cells
    else:
        dy, dx = np.divmod(drones[:, None], 10)
        py, px = np.divmod(packets[None, :], 10)
        dist = np.abs(dx - px) + np.abs(dy - py)
    barred = np.zeros((k, m), bool) if own_cell else drones[:, None] == packets[None, :]
    got = greedy_nearest_pairs(BASE.grid, drones, packets, metric, own_cell=own_cell)
    assert list(zip(*got, strict=True)) == loop_greedy(dist, barred)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_greedy_nearest_of_a_scenario_is_a_permutation_of_the_cell_rule(seed):
    scenario, (starts, packets, _) = flat_scenario(12, seed)
    perm = greedy_nearest(scenario, BASE.with_(n_agents=12))
    assert sorted(perm.tolist()) == list(range(12))
    assert np.array_equal(perm, greedy_nearest_assignment(BASE.grid, starts, packets))
    with pytest.raises(ValueError, match="one length"):
        greedy_nearest_assignment(BASE.grid, starts, packets[:-1])
    with pytest.raises(ValueError, match="metric"):
        greedy_nearest_pairs(BASE.grid, starts, packets, "euclid")


def test_the_greedy_dispatcher_pairs_by_manhattan_distance_never_on_its_own_cell():
    tables = ExactTables(BASE.with_(n_agents=3, shared_cells=True))
    rng = np.random.default_rng(5)
    free = free_flat(BASE)
    idle, packets = rng.choice(free, 6), rng.choice(free, 4)
    packets[0] = idle[2]  # a packet on an idle drone's own cell
    dests = rng.choice(free, 4)
    got = greedy_dispatch(idle, np.full(6, 10), packets, dests, tables)
    dy, dx = np.divmod(idle[:, None], 10)
    py, px = np.divmod(packets[None, :], 10)
    expected = loop_greedy(np.abs(dx - px) + np.abs(dy - py), idle[:, None] == packets[None, :])
    assert list(zip(*got, strict=True)) == expected and (idle[got[0]] != packets[got[1]]).all()


# ------------------------------------------------------------------------- value matrices
def test_exact_value_matrix_of_distinct_tasks_is_the_per_packet_solve():
    cfg = scaling.fleet_config(BASE, 40)
    starts, packets, dests = scaling.draw_fleet(cfg, 2)
    packets[5], dests[5] = packets[9], dests[9]  # a repeated task
    m = exact_value_matrix(cfg, starts, packets, dests)[0]
    per_packet = exact_start_values(cfg, packets, dests)  # (n, C), no dedup
    assert np.array_equal(m, per_packet[:, starts].T)


def test_critic_value_matrix_equals_a_loop_over_pairs(critic):
    cfg = scaling.fleet_config(BASE, 40)
    starts, packets, dests = scaling.draw_fleet(cfg, 1)
    values = critic_value_matrix(critic, cfg, starts, packets, dests, OBS)
    g = cfg.grid
    for i, j in [(0, 0), (3, 17), (39, 2), (12, 12)]:
        state = drone_states(10, starts[i], cfg.f_max, packets[j], dests[j], False)
        x = torch.from_numpy(encode(state, OBS, g.width, g.height, cfg.f_max))[None]
        with torch.no_grad():
            want = float(critic(x)[0, 0])
        assert values[i, j] == pytest.approx(want, abs=1e-5)


def test_an_exact_critic_gives_the_exact_matrix_and_the_myopic_hungarian():
    """The oracle: a critic that *is* the exact optimal value gives Hungarian on exact values,
    and its dispatcher hands out what ``hungarian_myopic`` does (same values, same rule)."""
    cfg = DeliveryConfig("delivery_5x5", n_agents=4)
    critic = TabularV(cfg, "onehot")
    scenarios = random_scenarios(cfg, 3, 2)
    cells = flat_cells(scenarios, cfg.grid.width)
    assert np.allclose(
        critic_value_matrix(critic, cfg, *cells, "onehot"),
        exact_value_matrix(cfg, *cells),
        atol=1e-5,
    )
    tables = ExactTables(cfg.with_(shared_cells=True))
    rng = np.random.default_rng(0)
    free = free_flat(cfg)
    for _ in range(5):
        idle = rng.choice(free, 3, replace=False)
        fuel = rng.integers(1, cfg.f_max + 1, 3)
        packets = rng.choice(free, 4, replace=False)
        dests = np.array([rng.choice(free[free != p]) for p in packets])
        got = ValueDispatcher(critic, "onehot")(idle, fuel, packets, dests, tables)
        want = hungarian_myopic(idle, fuel, packets, dests, tables)
        values = tables.task_values(idle, fuel, packets, dests)
        assert values[got].sum() == pytest.approx(values[want].sum(), abs=1e-5)


def test_value_matrices_of_a_batch_are_each_scenarios_own(net, critic):
    scenarios = random_scenarios(BASE.with_(n_agents=5), 3, 7)
    starts, packets, dests = flat_cells(scenarios, BASE.grid.width)
    batch = policy_value_matrix(net, BASE, starts, packets, dests, OBS)
    critic_batch = critic_value_matrix(critic, BASE, starts, packets, dests, OBS)
    for s in range(3):
        one = policy_value_matrix(net, BASE, starts[s], packets[s], dests[s], OBS)
        assert np.allclose(batch[s], one) and one.shape == (5, 5)
        critic_one = critic_value_matrix(critic, BASE, starts[s], packets[s], dests[s], OBS)
        assert np.allclose(critic_batch[s], critic_one, atol=1e-6)
        values = greedy_start_values(net, BASE.with_(n_agents=1), packets[s], dests[s], OBS)
        assert np.allclose(one, values[:, starts[s]].T)


# ----------------------------------------------------------------------- noise-free GA
def test_noise_free_ga_fitness_is_the_sum_of_the_matrix_entries():
    values = np.random.default_rng(0).normal(size=(7, 7))
    result = evolve_on_values(values, GAConfig(seed=3, generations=15))
    assert result.fitness == pytest.approx(values[np.arange(7), result.perm].sum())
    assert np.all(np.diff(result.history) >= 0) and result.n_rollouts == 0
    assert result.fitness <= optimal_assignment(values)[1] + 1e-12
    # Same seed, same search.
    again = evolve_on_values(values, GAConfig(seed=3, generations=15))
    assert np.array_equal(again.perm, result.perm)
    one = evolve_on_values(np.array([[2.0]]))
    assert one.perm.tolist() == [0] and one.fitness == 2.0
    with pytest.raises(ValueError, match="values must be an"):
        evolve_on_values(np.zeros((2, 3)))


# -------------------------------------------------------------------------- dispatchers
def test_value_dispatcher_never_hands_out_a_packet_on_the_drones_own_cell(net, critic):
    cfg = BASE.with_(n_agents=3)
    eager = copy.deepcopy(critic)  # every pair worth about 1: the dispatcher hands them out
    with torch.no_grad():
        eager.net[-1].bias.fill_(1.0)
    dispatch = ValueDispatcher(eager, OBS)
    result = simulate(cfg, 2, 30, 0.3, dispatch=dispatch, policy=QPolicy(net, cfg, OBS), seed=0)
    assert result.arrived.sum() > 0 and (result.packet_drone >= 0).any()
    tables = ExactTables(cfg.with_(shared_cells=True))
    drones, packets = dispatch(
        np.array([5, 6]), np.array([10, 10]), np.array([5, 7]), np.array([8, 9]), tables
    )
    assert not any(np.array([5, 6])[drones] == np.array([5, 7])[packets])


def test_ga_dispatcher_hands_out_only_worthwhile_pairs_and_matches_hungarian_on_small_cases():
    cfg = DeliveryConfig("delivery_5x5", n_agents=3, shared_cells=True)
    tables = ExactTables(cfg)
    rng = np.random.default_rng(0)
    free = free_flat(cfg)
    ga = GADispatcher()
    for k, m in ((3, 2), (2, 3), (3, 3), (1, 4)):
        idle = rng.choice(free, k)
        fuel = rng.integers(1, cfg.f_max + 1, k)
        packets = rng.choice(free, m, replace=False)
        dests = np.array([rng.choice(free[free != p]) for p in packets])
        drone, packet = ga(idle, fuel, packets, dests, tables)
        assert np.unique(drone).size == drone.size and np.unique(packet).size == packet.size
        values = tables.task_values(idle, fuel, packets, dests)
        assert (values[drone, packet] > 0).all() and (idle[drone] != packets[packet]).all()
        # With at most 4 x 4 pairs the GA finds the optimum the Hungarian method finds.
        hd, hp = hungarian_myopic(idle, fuel, packets, dests, tables)
        assert values[drone, packet].sum() == pytest.approx(values[hd, hp].sum())
    result = simulate(cfg, 2, 30, 0.3, dispatch=ga, seed=1, tables=tables)
    assert result.delivered.sum() > 0


@settings(max_examples=60, deadline=None)
@given(
    k=st.integers(1, 4),
    m=st.integers(1, 9),
    seed=st.integers(0, 10_000),
)
def test_each_drones_k_best_packets_hold_an_optimal_assignment(k, m, seed):
    """``candidate_packets``: the best assignment (drones may stay idle) over the candidates is
    worth as much as over every packet, by brute force."""
    from itertools import permutations

    from dronelib.assign.dispatch import candidate_packets

    rng = np.random.default_rng(seed)
    values = np.round(rng.normal(0.2, 0.5, (k, m)), 1)  # ties and non-positive values
    allowed = (values > 0) & (rng.random((k, m)) > 0.2)

    def best(cols):
        top = 0.0
        options = list(cols) + [None] * k
        for pick in permutations(options, k):
            chosen = [p for p in pick if p is not None]
            if len(set(chosen)) < len(chosen):
                continue
            top = max(
                top,
                sum(values[i, p] for i, p in enumerate(pick) if p is not None and allowed[i, p]),
            )
        return top

    candidates = candidate_packets(values, allowed)
    assert len(candidates) <= min(m, k * k)
    assert np.isclose(best(candidates), best(range(m)))
