"""The packet-distribution GA and the assignment baselines.

Operators against plain-Python references (OX1 written from its textbook definition); rank
selection by a chi-square test; the fitness cache with a counting policy; the GA against brute
force over all permutations (same fitness function) and against the exact single-drone values;
the baselines against brute force and an own breadth-first search.
"""

from __future__ import annotations

from collections import Counter, deque
from itertools import permutations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chisquare

from dronelib.assign.baselines import (
    as_given,
    evaluate_assignments,
    exact_optimal,
    exact_values,
    greedy_nearest,
    grid_distances,
    random_assignment,
)
from dronelib.assign.ga import (
    GAConfig,
    common_noise,
    elites,
    evolve,
    fitness,
    initial_population,
    order_one_crossover,
    order_one_crossover_at,
    rank_probabilities,
    rank_select,
    simulate,
    swap_mutation,
)
from dronelib.assign.scenario import Scenario, exact_policy_for, random_scenarios
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.maps import TEMPLATES
from dronelib.env.moves import NOOP
from dronelib.env.rollout import rollout
from dronelib.solve.table_policy import TablePolicy, exact_policy

MAPS = ("delivery_5x5", "delivery_10x10")
FAST = GAConfig(generations=15, patience=5, rollouts=8, seed=3)


def ref_ox1(a, b, i, j):
    """Textbook OX1: keep a[i:j]; fill the rest, from position j cyclically, with b's genes read
    from position j cyclically, skipping those already kept."""
    a, b, n = list(a), list(b), len(a)
    child = [None] * n
    child[i:j] = a[i:j]
    genes = [g for g in b[j:] + b[:j] if g not in a[i:j]]
    spots = [(j + k) % n for k in range(n) if child[(j + k) % n] is None]
    for spot, g in zip(spots, genes, strict=True):
        child[spot] = g
    return child


def perm_pair(n_min=2, n_max=12):
    return st.integers(n_min, n_max).flatmap(
        lambda n: st.tuples(st.permutations(range(n)), st.permutations(range(n)))
    )


def valid(perm, n):
    return sorted(np.asarray(perm).tolist()) == list(range(n))


# ------------------------------------------------------------------------------ operators
@settings(max_examples=200, deadline=None)
@given(perm_pair(), st.data())
def test_ox1_at_matches_reference(pair, data):
    a, b = (np.array(p) for p in pair)
    n = len(a)
    i = data.draw(st.integers(0, n - 1))
    j = data.draw(st.integers(i + 1, n))
    child = order_one_crossover_at(a, b, i, j)
    assert child.tolist() == ref_ox1(a, b, i, j)
    assert valid(child, n) and child[i:j].tolist() == a[i:j].tolist()


@settings(max_examples=200, deadline=None)
@given(perm_pair(), st.integers(0, 2**32 - 1))
def test_ox1_random_cuts_valid_and_inherit_a_slice(pair, seed):
    a, b = (np.array(p) for p in pair)
    n = len(a)
    child = order_one_crossover(a, b, np.random.default_rng(seed))
    assert child.shape == (n,) and valid(child, n)
    # The child is the OX1 child of some cut pair: it keeps a contiguous slice of a.
    cuts = [(i, j) for i in range(n) for j in range(i + 1, n + 1)]
    assert any(child.tolist() == ref_ox1(a, b, i, j) for i, j in cuts)


@settings(max_examples=50, deadline=None)
@given(st.integers(2, 12), st.integers(1, 30), st.integers(0, 2**32 - 1))
def test_ox1_batched_rows_match_reference(n, m, seed):
    rng = np.random.default_rng(seed)
    a = np.argsort(rng.random((m, n)), axis=1)
    b = np.argsort(rng.random((m, n)), axis=1)
    i = rng.integers(0, n, m)
    j = i + 1 + (rng.random(m) * (n - i)).astype(int)
    child = order_one_crossover_at(a, b, i, j)
    for r in range(m):
        assert child[r].tolist() == ref_ox1(a[r], b[r], i[r], j[r])
    assert all(valid(c, n) for c in order_one_crossover(a, b, rng))


def test_ox1_slice_lengths_cover_one_to_n():
    # Cut points are drawn from 0..n, so every slice length 1..n occurs.
    n, rng = 5, np.random.default_rng(0)
    a = np.tile(np.arange(n), (4000, 1))
    b = a[:, ::-1]
    child = order_one_crossover(a, b, rng)
    kept = (child == a).sum(axis=1)
    assert set(np.unique(kept)) >= {1, n}


@settings(max_examples=200, deadline=None)
@given(st.integers(2, 12).flatmap(lambda n: st.permutations(range(n))), st.integers(0, 2**32))
def test_swap_mutation_swaps_exactly_two(perm, seed):
    perm = np.array(perm)
    out = swap_mutation(perm, np.random.default_rng(seed))
    assert valid(out, len(perm))
    diff = np.flatnonzero(out != perm)
    assert len(diff) == 2 and out[diff[0]] == perm[diff[1]] and out[diff[1]] == perm[diff[0]]
    batch = np.tile(perm, (7, 1))
    swapped = swap_mutation(batch, np.random.default_rng(seed))
    assert (batch == perm).all() and ((swapped != batch).sum(axis=1) == 2).all()


def test_rank_select_frequencies_follow_ranks():
    # Fitness spread very unevenly, so fitness-proportional selection would fail this test.
    fit = np.array([5.0, -3.0, 100.0, 0.0, 0.5, 7.0, 1000.0, -50.0])
    ranks = np.argsort(np.argsort(fit)) + 1
    np.testing.assert_allclose(rank_probabilities(fit), ranks / ranks.sum())
    pairs = rank_select(fit, 40_000, np.random.default_rng(1))
    assert pairs.shape == (40_000, 2) and (pairs[:, 0] != pairs[:, 1]).all()
    counts = np.bincount(pairs[:, 0], minlength=len(fit))
    assert chisquare(counts, ranks / ranks.sum() * counts.sum()).pvalue > 1e-3
    # The second parent: rank-proportional among the others.
    p = ranks / ranks.sum()
    expect = np.zeros(len(fit))
    for f in range(len(fit)):
        q = p.copy()
        q[f] = 0
        expect += p[f] * q / q.sum()
    counts2 = np.bincount(pairs[:, 1], minlength=len(fit))
    assert chisquare(counts2, expect * counts2.sum()).pvalue > 1e-3


def test_rank_ties_share_rank_and_elites_are_the_fittest():
    np.testing.assert_allclose(rank_probabilities([1.0, 1.0, 3.0]), np.array([1.5, 1.5, 3]) / 6)
    pop = np.array([[0, 1], [1, 0], [0, 1]])
    np.testing.assert_array_equal(elites(pop, np.array([1.0, 3.0, 2.0]), 2), pop[[1, 2]])


def test_initial_population_distinct_and_as_given():
    rng = np.random.default_rng(0)
    pop = initial_population(4, 20, rng)
    assert len({tuple(p) for p in pop.tolist()}) == 20 and all(valid(p, 4) for p in pop)
    small = initial_population(3, 20, rng, as_given=True)
    assert len({tuple(p) for p in small.tolist()}) == 6 and small[0].tolist() == [0, 1, 2]


# ------------------------------------------------------------------------------ fixtures
def config(map_name, n):
    return DeliveryConfig(map_name, n_agents=n)


def scenario_and_policy(map_name, n, seed):
    cfg = config(map_name, n)
    scenario = random_scenarios(cfg, 1, seed)[0]
    return cfg, scenario, exact_policy_for([scenario], cfg)


class EpsilonPolicy:
    """A deliberately imperfect policy: the exact action, or with probability eps a random move."""

    def __init__(self, base, eps, seed):
        self.base, self.eps, self.rng = base, eps, np.random.default_rng(seed)

    def act(self, env):
        act = self.base.act(env)
        flip = self.rng.random(act.shape) < self.eps
        act = np.where(flip, self.rng.integers(1, 5, act.shape), act)
        return np.where(env.active(), act, NOOP)


# ------------------------------------------------------------------------------ policy, fitness
@pytest.mark.parametrize("map_name", MAPS)
def test_task_exact_policy_acts_like_exact_policy(map_name):
    cfg = config(map_name, 3)
    env = DeliveryEnv(cfg, batch_size=16, seed=5)
    ref = exact_policy(env)
    scenarios = [
        Scenario(*(env.xy(a[b]) for a in (env.cell, env.task_packet, env.task_dest)))
        for b in range(16)
    ]
    mine = exact_policy_for(scenarios, cfg)
    while not env.done().all() and env.t.max() < cfg.horizon:
        a = ref.act(env)
        np.testing.assert_array_equal(mine.act(env), a)
        env.step(a)
    with pytest.raises(ValueError, match="no table"):
        TablePolicy.optimal(cfg, [0], [1]).act(DeliveryEnv(cfg, batch_size=2, seed=0))


def test_rollout_with_noise_matches_the_env_generator():
    # The same drift draws, given explicitly (the GA's common random numbers), give the same
    # returns as drawing them from the env's generator.
    cfg, scenario, policy = scenario_and_policy("delivery_10x10", 4, 11)
    b = 32
    env = DeliveryEnv(cfg, batch_size=b, seed=9)
    env.reset(starts=scenario.starts, packets=scenario.packets, destinations=scenario.destinations)
    saved = env.get_state()
    ref = rollout(env, policy).returns
    env.set_state(saved)
    noise = np.random.default_rng()
    noise.bit_generator.state = saved["rng"]
    draws = noise.random((cfg.horizon, b, cfg.n_agents))
    got = rollout(env, policy, noise=draws, streams=np.arange(b)).returns
    np.testing.assert_allclose(got, ref)


@pytest.mark.parametrize("map_name", MAPS)
def test_fitness_estimates_exact_values(map_name):
    cfg, scenario, policy = scenario_and_policy(map_name, 3, 4)
    values = exact_values(scenario, cfg)
    perms = np.array(list(permutations(range(3))))
    k = 400
    r = simulate(scenario, perms, policy, cfg, common_noise(cfg, k, 3, seed=1))
    exact = values[np.arange(3), perms].sum(axis=1)
    se = r.std(axis=1) / np.sqrt(k)
    assert np.all(np.abs(r.mean(axis=1) - exact) < 4 * se + 1e-9)
    # fitness() is the mean over its own K streams, the same simulation.
    f = fitness(scenario, perms, policy, cfg, rollouts=8, seed=1)
    assert f.shape == (6,) and np.abs(f - exact).max() < 1.0


# ------------------------------------------------------------------------------ GA
class CountingFactory:
    """A policy factory recording the assignment of every episode it is asked to simulate."""

    def __init__(self, scenario, cfg, eps=0.0):
        self.scenario, self.base = scenario, exact_policy_for([scenario], cfg)
        self.eps, self.width, self.simulated = eps, cfg.grid.width, Counter()

    def __call__(self, env):
        packets = self.scenario.flat(self.width)[1]
        perm = np.argmax(env.task_packet[..., None] == packets, axis=-1)
        self.simulated.update(tuple(p) for p in perm.tolist())
        return EpsilonPolicy(self.base, self.eps, 0) if self.eps else self.base


@pytest.mark.parametrize(
    ("map_name", "n", "eps"), [("delivery_5x5", 4, 0.0), ("delivery_10x10", 6, 0.2)]
)
def test_fitness_cache_never_resimulates(map_name, n, eps):
    cfg = config(map_name, n)
    scenario = random_scenarios(cfg, 1, 2)[0]
    factory = CountingFactory(scenario, cfg, eps)
    ga = GAConfig(generations=20, patience=20, rollouts=5, seed=1)
    result = evolve(scenario, factory, ga, cfg)
    k = ga.rollouts
    assert set(factory.simulated.values()) == {k}  # each assignment: K episodes, once
    assert result.n_evaluations == len(factory.simulated) == len(result.cache)
    assert result.n_rollouts == k * result.n_evaluations
    # Evaluations are fewer than population x generations: repeats came from the cache.
    assert result.n_evaluations < ga.population * len(result.history)
    assert result.fitness == max(result.cache.values())


@pytest.mark.parametrize("map_name", MAPS)
@pytest.mark.parametrize("n", [3, 4])
def test_ga_finds_brute_force_best(map_name, n):
    cfg, scenario, policy = scenario_and_policy(map_name, n, 20 + n)
    result = evolve(scenario, policy, FAST, cfg)
    perms = np.array(list(permutations(range(n))))
    f = fitness(scenario, perms, policy, cfg, rollouts=FAST.rollouts, seed=FAST.seed)
    # The cache holds the same fitness function's values, whatever the batch they ran in.
    for key, value in result.cache.items():
        assert value == pytest.approx(f[perms.tolist().index(list(key))], abs=1e-12)
    assert result.fitness == pytest.approx(f.max(), abs=1e-12)
    assert f[perms.tolist().index(result.perm.tolist())] == pytest.approx(f.max(), abs=1e-12)
    assert np.all(np.diff(result.history) >= 0) and len(result.history) <= FAST.generations + 1


@pytest.mark.parametrize("map_name", MAPS)
def test_ga_search_finds_best_of_120_with_small_population(map_name):
    # n = 5 (120 assignments), population 8: the GA must search, not enumerate. It simulates
    # well under half of the assignments yet mostly finds the best one (9-10 of 12 when
    # written; a heuristic, so a miss must still come within 10% of the fitness range).
    cfg = config(map_name, 5)
    perms = np.array(list(permutations(range(5))))
    hits, evaluations = 0, []
    for seed, scenario in enumerate(random_scenarios(cfg, 12, 50)):
        policy = exact_policy_for([scenario], cfg)
        ga = GAConfig(population=8, generations=60, patience=60, rollouts=8, seed=seed)
        result = evolve(scenario, policy, ga, cfg)
        f = fitness(scenario, perms, policy, cfg, rollouts=8, seed=seed)
        assert result.fitness >= f.max() - 0.1 * (f.max() - f.min())
        hits += result.fitness == pytest.approx(f.max(), abs=1e-12)
        evaluations.append(result.n_evaluations)
    assert np.mean(evaluations) < len(perms) / 2
    assert hits >= 8


@pytest.mark.parametrize("map_name", MAPS)
@pytest.mark.parametrize("n", [3, 4])
@pytest.mark.parametrize("seed", [0, 1])
def test_ga_no_worse_than_as_given(map_name, n, seed):
    cfg, scenario, policy = scenario_and_policy(map_name, n, 100 + seed)
    ga = GAConfig(generations=10, patience=5, rollouts=16, seed=seed)
    result = evolve(scenario, policy, ga, cfg)
    values = exact_values(scenario, cfg)
    mine, given_value = values[np.arange(n), result.perm].sum(), np.trace(values)
    # Monte-Carlo noise of the K-rollout comparison (paired, common random numbers).
    noise = np.random.default_rng([seed, 1]).random((cfg.horizon, ga.rollouts, n))
    r = simulate(scenario, np.stack([result.perm, as_given(scenario)]), policy, cfg, noise)
    tol = 3 * (r[0] - r[1]).std() / np.sqrt(ga.rollouts)
    assert mine >= given_value - tol - 1e-9


def test_ga_beats_as_given_for_ten_drones():
    cfg = config("delivery_10x10", 10)
    gains = []
    for scenario in random_scenarios(cfg, 3, 5):
        policy = exact_policy_for([scenario], cfg)
        result = evolve(scenario, policy, GAConfig(seed=0), cfg)
        values = exact_values(scenario, cfg)
        optimum = values[np.arange(10), exact_optimal(scenario, cfg)].sum()
        mine = values[np.arange(10), result.perm].sum()
        gains.append(mine - np.trace(values))
        assert mine <= optimum + 1e-9 and mine > 0.7 * optimum
    assert np.mean(gains) > 0


def test_ga_deterministic_and_factory_equals_policy_object():
    cfg, scenario, policy = scenario_and_policy("delivery_5x5", 3, 8)
    one = evolve(scenario, policy, FAST, cfg)
    two = evolve(scenario, policy, FAST, cfg)
    assert one.perm.tolist() == two.perm.tolist() and one.cache == two.cache
    np.testing.assert_array_equal(one.history, two.history)
    # exact_policy as a factory (solved on each batched env) picks the same actions.
    three = evolve(scenario, exact_policy, FAST, cfg)
    assert three.perm.tolist() == one.perm.tolist() and three.cache == one.cache
    other = evolve(scenario, policy, GAConfig(generations=15, patience=5, seed=4), cfg)
    assert other.cache != one.cache  # another seed, other noise


def test_scenario_validation():
    ok = np.array([[0, 0], [1, 0]]), np.array([[2, 0], [3, 0]]), np.array([[4, 0], [4, 1]])
    assert Scenario(*ok).n == 2
    with pytest.raises(ValueError, match="coincides"):  # start 1 on packet 0
        Scenario(np.array([[0, 0], [2, 0]]), ok[1], ok[2])
    with pytest.raises(ValueError, match="coincides"):  # packet 1 on its delivery point
        Scenario(ok[0], ok[1], np.array([[4, 0], [3, 0]]))
    with pytest.raises(ValueError, match="int array"):
        Scenario(ok[0].astype(float), ok[1], ok[2])


def test_ga_config_validation():
    for bad in ({"population": 1}, {"elite": 20}, {"mutation_rate": 1.5}, {"rollouts": 0}):
        with pytest.raises(ValueError):
            GAConfig(**bad)


# ------------------------------------------------------------------------------ baselines
@pytest.mark.parametrize("map_name", MAPS)
@pytest.mark.parametrize("n", [2, 3, 5])
def test_exact_optimal_equals_brute_force(map_name, n):
    cfg = config(map_name, n)
    for scenario in random_scenarios(cfg, 3, n):
        values = exact_values(scenario, cfg)
        best = max(values[np.arange(n), list(p)].sum() for p in permutations(range(n)))
        perm = exact_optimal(scenario, cfg)
        assert valid(perm, n) and values[np.arange(n), perm].sum() == pytest.approx(best)


def ref_bfs(text, source):
    rows = [r.strip() for r in text.strip().splitlines() if r.strip()]
    h, w = len(rows), len(rows[0])
    dist = {source: 0}
    queue = deque([source])
    while queue:
        x, y = queue.popleft()
        for dx, dy in ((0, -1), (0, 1), (-1, 0), (1, 0)):
            nx, ny = x + dx, y + dy
            if 0 <= nx < w and 0 <= ny < h and rows[ny][nx] != "#" and (nx, ny) not in dist:
                dist[(nx, ny)] = dist[(x, y)] + 1
                queue.append((nx, ny))
    return dist, w, h


@pytest.mark.parametrize("map_name", MAPS)
def test_grid_distances_match_bfs(map_name):
    cfg = config(map_name, 1)
    text = TEMPLATES[map_name][0]
    free = cfg.grid.free_cells
    sources = free[:: max(1, len(free) // 7)]
    got = grid_distances(cfg.grid, sources[:, 1] * cfg.grid.width + sources[:, 0])
    for row, (sx, sy) in zip(got, sources, strict=True):
        dist, w, h = ref_bfs(text, (int(sx), int(sy)))
        want = np.full(w * h, np.inf)
        for (x, y), d in dist.items():
            want[y * w + x] = d
        np.testing.assert_array_equal(row, want)


def test_greedy_nearest():
    cfg = config("delivery_5x5", 3)
    # Drone 0 at (0, 0) next to packet 2; drone 2 at (4, 4) next to packet 0; drone 1 gets 1.
    s = Scenario(
        starts=np.array([[0, 0], [2, 0], [4, 4]]),
        packets=np.array([[4, 3], [2, 2], [1, 0]]),
        destinations=np.array([[0, 4], [4, 0], [3, 0]]),
    )
    assert greedy_nearest(s, cfg).tolist() == [2, 1, 0]
    # The blocked cell (1, 1) makes (0, 1) -> (2, 1) take 4 moves instead of Manhattan's 2.
    d = grid_distances(cfg.grid, [1 * 5 + 0])[0]
    assert d[1 * 5 + 2] == 4 and d[1 * 5 + 1] == np.inf
    big = config("delivery_10x10", 8)
    for scenario in random_scenarios(big, 10, 3):
        assert valid(greedy_nearest(scenario, big), 8)


def test_baselines_are_permutations():
    cfg = config("delivery_10x10", 6)
    scenario = random_scenarios(cfg, 1, 0)[0]
    assert as_given(scenario).tolist() == list(range(6))
    one, two = random_assignment(scenario, 3), random_assignment(scenario, 3)
    assert valid(one, 6) and one.tolist() == two.tolist()


def test_evaluate_assignments():
    cfg = config("delivery_10x10", 4)
    scenarios = random_scenarios(cfg, 5, 1)
    policy = exact_policy_for(scenarios, cfg)
    given_perms = np.stack([as_given(s) for s in scenarios])
    best = np.stack([exact_optimal(s, cfg) for s in scenarios])
    methods = {"given": given_perms, "again": given_perms.copy(), "optimal": best}
    out = evaluate_assignments(scenarios, methods, policy, cfg, rollouts=64, seed=2)
    assert set(out) == set(methods) and all(v.shape == (5,) for v in out.values())
    np.testing.assert_array_equal(out["given"], out["again"])  # common random numbers
    chunked = evaluate_assignments(scenarios, methods, policy, cfg, 64, 2, max_episodes=200)
    for m in methods:
        np.testing.assert_allclose(chunked[m], out[m])
    exact = np.array(
        [exact_values(s, cfg)[np.arange(4), p].sum() for s, p in zip(scenarios, best, strict=True)]
    )
    assert np.abs(out["optimal"] - exact).max() < 0.25
    assert out["optimal"].mean() > out["given"].mean()
    with pytest.raises(ValueError):
        evaluate_assignments(scenarios, {"bad": np.zeros((5, 4), int)}, policy, cfg, 2, 0)
