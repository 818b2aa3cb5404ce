"""Notebook 06's comparison of assignment methods: exact scoring, brute-force optima, episodes
and the assignment explorer."""

from __future__ import annotations

from itertools import permutations

import numpy as np
import pytest
import torch

from dronelib.assign.baselines import exact_values
from dronelib.assign.ga import GAConfig
from dronelib.assign.scenario import assigned_env, flat_cells, random_scenarios
from dronelib.assign.values import policy_value_matrix
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import obs_size
from dronelib.env.rollout import rollout
from dronelib.learn.dqn import QNetwork
from dronelib.learn.policy import QPolicy
from dronelib.solve.exact import assignment_value, exact_value_matrix
from dronelib.study.assignment import (
    METHODS,
    compare_methods,
    counts_at,
    scenario_episodes,
    summary,
)

BASE = DeliveryConfig("delivery_5x5")


def network(obs="onehot", seed=0):
    torch.manual_seed(seed)
    g = BASE.grid
    return QNetwork(obs_size(obs, g.width, g.height, BASE.f_max), 5, (16,)).eval()


def critic_network(obs="onehot", seed=1):
    torch.manual_seed(seed)
    g = BASE.grid
    return QNetwork(obs_size(obs, g.width, g.height, BASE.f_max), 1, (16,)).eval()


@pytest.fixture(scope="module")
def three_drones():
    scenarios = random_scenarios(BASE.with_(n_agents=3), 6, seed=4)
    q = network()
    ga = GAConfig(seed=1, generations=6)
    result = compare_methods(q, BASE, scenarios, ga, critic=critic_network(), seed=2)
    return q, scenarios, result


def test_exact_value_matrices_match_per_scenario_values():
    scenarios = random_scenarios(BASE.with_(n_agents=3), 4, seed=0)
    m = exact_value_matrix(BASE.with_(n_agents=3), *flat_cells(scenarios, BASE.grid.width))
    for k, s in enumerate(scenarios):
        assert np.allclose(m[k], exact_values(s, BASE.with_(n_agents=3)))


def test_methods_are_permutations_and_bounded_by_the_references(three_drones):
    q, scenarios, result = three_drones
    n = 3
    cells = flat_cells(scenarios, BASE.grid.width)
    policy_m = policy_value_matrix(q, BASE.with_(n_agents=n), *cells)
    exact_m = exact_value_matrix(BASE.with_(n_agents=n), *cells)
    every = np.array(list(permutations(range(n))))
    for method, perms in result["perms"].items():
        assert perms.shape == (len(scenarios), n)
        assert (np.sort(perms, axis=1) == np.arange(n)).all(), method
        assert np.allclose(result["returns"][method], assignment_value(policy_m, perms))
    for k in range(len(scenarios)):
        # Brute force over all 3! assignments: the two Hungarian references are the best ones.
        by_perm = [policy_m[k][np.arange(n), p].sum() for p in every]
        exact_by_perm = [exact_m[k][np.arange(n), p].sum() for p in every]
        assert np.isclose(result["returns"]["policy_optimal"][k], max(by_perm))
        assert np.isclose(result["optimum"][k], max(exact_by_perm))
        for method in METHODS:
            # No method flown by the network beats the best assignment for it, nor the optimum.
            assert result["returns"][method][k] <= result["returns"]["policy_optimal"][k] + 1e-9
            assert result["returns"][method][k] <= result["optimum"][k] + 1e-9
    s = summary(result)
    assert s["optimum"]["fraction_of_optimum"] == 1.0
    assert set(s) == {*METHODS, "policy_optimal", "optimum"}


def test_compare_methods_is_deterministic(three_drones):
    q, scenarios, result = three_drones
    ga = GAConfig(seed=1, generations=6)
    again = compare_methods(q, BASE, scenarios, ga, critic=critic_network(), seed=2)
    for method in result["perms"]:
        assert np.array_equal(again["perms"][method], result["perms"][method])


def test_assigned_env_gives_drone_i_packet_perm_i_and_counts(three_drones):
    q, scenarios, result = three_drones
    perms = result["perms"]["random"]
    env = assigned_env(BASE, scenarios, perms, seed=0)
    width = BASE.grid.width
    for k, s in enumerate(scenarios):
        _, packets, dests = s.flat(width)
        starts = s.starts[:, 1] * width + s.starts[:, 0]
        assert np.array_equal(env.cell[k], starts)
        assert np.array_equal(env.task_packet[k], packets[perms[k]])
        assert np.array_equal(env.task_dest[k], dests[perms[k]])
    states = rollout(env, QPolicy(q, env.config), record=True).states
    picked, delivered = counts_at(env, states, 10**6)  # past the end: the last state
    assert np.array_equal(picked, env.picked.sum(axis=1))
    assert (delivered <= picked).all()
    picked0, delivered0 = counts_at(env, states, 0)
    assert (picked0 == 0).all() and (delivered0 == 0).all()


def test_expected_returns_match_monte_carlo():
    """The exact expected return of an assignment is what rollouts of the network average."""
    scenario = random_scenarios(BASE.with_(n_agents=2), 1, seed=7)[0]
    q = network("relative", seed=3)
    result = compare_methods(q, BASE, [scenario], GAConfig(generations=2), seed=0, obs="relative")
    reps = 3000
    perm = np.repeat(result["perms"]["as_given"], reps, axis=0)
    env = assigned_env(BASE, [scenario] * reps, perm, seed=11)
    returns = rollout(env, QPolicy(q, env.config, "relative")).returns
    half = 4 * returns.std() / np.sqrt(reps) + 1e-9
    assert abs(returns.mean() - result["returns"]["as_given"][0]) < half


def test_scenario_episodes_flies_every_method():
    scenario = random_scenarios(BASE.with_(n_agents=3), 1, seed=5)[0]
    ga = GAConfig(generations=2)
    out = scenario_episodes(network(), BASE, scenario, ga, seed=0, critic=critic_network())
    assert set(out["methods"]) == {*METHODS, "policy_optimal"}
    # Without a critic, every method but Hungarian on its values.
    out = scenario_episodes(network(), BASE, scenario, ga, seed=0)
    assert set(out["methods"]) == {*METHODS, "policy_optimal"} - {"hungarian_value"}
    for run in out["methods"].values():
        assert len(run["rewards"]) == len(run["states"]) - 1
        assert run["expected"] <= out["optimum"] + 1e-9


def test_assignment_explorer_builds_and_steps():
    from dronelib.viz import widgets

    box = widgets.assignment_explorer(network(), BASE, n_agents=3, seed=2)
    c = box.controls
    first = bytes(c["image"].value)
    assert first.startswith(b"\x89PNG") and "exact optimum" in c["status"].value
    c["step"].value = min(2, c["step"].max)
    assert bytes(c["image"].value) != first
    c["method"].value = "as_given"
    assert c["step"].value == 0 and "[0, 1, 2]" in c["status"].value
    c["new_scenario"].click()
    assert c["seed"].value == 3
    c["n_agents"].value = 2
    assert box.scenario["methods"]["ga"]["env"].n_agents == 2


def test_exact_policy_flight_and_the_exact_policy_ga():
    scenarios = random_scenarios(BASE.with_(n_agents=3), 4, seed=9)
    result = compare_methods(
        network(), BASE, scenarios, GAConfig(generations=8), seed=0, exact_policy_ga=True
    )
    exact = result["returns_exact"]
    assert np.allclose(exact["exact_assignment"], result["optimum"])
    for method, values in exact.items():
        assert (values <= result["optimum"] + 1e-9).all(), method
    perms = result["perms"]["ga_exact_policy"]
    assert (np.sort(perms, axis=1) == np.arange(3)).all()
    s = summary(result, flown_by="exact")
    assert np.isclose(s["exact_assignment"]["fraction_of_optimum"], 1.0)
    with pytest.raises(ValueError, match="flown_by must be"):
        summary(result, flown_by="nobody")


def test_decision_latency_is_a_positive_time():
    from dronelib.study.assignment import decision_latency_ms

    ms = decision_latency_ms(network(), BASE.with_(n_agents=3), episodes=4, repeat=5)
    assert 0 < ms < 10_000
