"""Packet-assignment baselines for the GA (paper Figs. 14-16) and their batched evaluation.

Each baseline maps a ``dronelib.assign.scenario.Scenario`` to ``perm`` (n,): drone i carries packet
``perm[i]``. ``as_given`` and ``random_assignment`` are the paper's baselines; ``greedy_nearest``
is a cheap heuristic; ``hungarian_on_values`` solves the linear assignment problem on any value
matrix (e.g. a policy's own Q estimates), and ``exact_optimal`` on the exact single-drone values,
which is the true optimum because drones do not interact and rewards add up (STUDY.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import shortest_path

from dronelib.assign.ga import MAX_EPISODES, policy_for
from dronelib.assign.scenario import Scenario, assigned_env, is_permutation, scenario_config
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.maps import GridMap
from dronelib.env.rollout import rollout
from dronelib.solve.exact import exact_value_matrix


def as_given(scenario: Scenario) -> np.ndarray:
    """Drone i carries packet i (the paper's "packet as given")."""
    return np.arange(scenario.n)


def random_assignment(scenario: Scenario, rng) -> np.ndarray:
    """A uniformly random assignment."""
    return np.random.default_rng(rng).permutation(scenario.n)


def grid_distances(grid: GridMap, sources) -> np.ndarray:
    """(len(sources), n_cells) shortest-path lengths (moves, blocked cells avoided) from free
    flat ``sources`` to every cell by breadth-first search; inf where unreachable or blocked."""
    cells = np.arange(grid.n_cells)
    nxt = grid.next_cell[:, 1:]
    # Edges are the moves that change cell; no move enters a blocked cell, so blocked cells
    # (whose rows of next_cell are filler) are never reached from a free source.
    edge = nxt != cells[:, None]
    rows = np.broadcast_to(cells[:, None], nxt.shape)[edge]
    adj = coo_matrix((np.ones(len(rows)), (rows, nxt[edge])), shape=(grid.n_cells,) * 2)
    dist = shortest_path(adj.tocsr(), unweighted=True, indices=np.asarray(sources, np.int64))
    return np.atleast_2d(dist)


def greedy_nearest(scenario: Scenario, env_config: DeliveryConfig) -> np.ndarray:
    """Repeatedly give the closest (drone, packet) pair, by shortest grid path, to each other,
    among the unassigned; ties go to the lower drone, then the lower packet index."""
    n = scenario.n
    starts, packets, _ = scenario.flat(env_config.grid.width)
    dist = grid_distances(env_config.grid, packets)[:, starts].T  # (drone, packet)
    # Unreachable pairs rank after every reachable one but before assigned rows and columns.
    dist[np.isinf(dist)] = env_config.grid.n_cells
    perm = np.full(n, -1, np.int64)
    for _ in range(n):
        i, j = np.unravel_index(np.argmin(dist), dist.shape)
        perm[i] = j
        dist[i, :] = np.inf
        dist[:, j] = np.inf
    return perm


def hungarian_on_values(values: np.ndarray) -> np.ndarray:
    """The assignment maximizing ``sum_i values[i, perm[i]]`` for an (n, n) matrix
    (``values[i, j]``: drone i carrying packet j)."""
    values = np.asarray(values, np.float64)
    if values.ndim != 2 or values.shape[0] != values.shape[1]:
        raise ValueError(f"values must be an (n, n) matrix, got shape {values.shape}")
    rows, cols = linear_sum_assignment(values, maximize=True)
    perm = np.empty(len(rows), np.int64)
    perm[rows] = cols
    return perm


def exact_values(scenario: Scenario, env_config: DeliveryConfig) -> np.ndarray:
    """(n, n) exact value of drone i carrying packet j (``exact.exact_value_matrix``)."""
    cfg = scenario_config(env_config, scenario.n, scenario.shared_cells)
    return exact_value_matrix(cfg, *scenario.flat(cfg.grid.width))[0]


def exact_optimal(scenario: Scenario, env_config: DeliveryConfig) -> np.ndarray:
    """The optimal assignment: Hungarian on the exact single-drone values."""
    return hungarian_on_values(exact_values(scenario, env_config))


def evaluate_assignments(
    scenarios: Sequence[Scenario],
    perms_by_method: Mapping[str, np.ndarray],
    policy,
    env_config: DeliveryConfig,
    rollouts: int,
    seed,
    max_episodes: int = MAX_EPISODES,
) -> dict[str, np.ndarray]:
    """Mean discounted return per scenario of each method's assignments: method -> (S,).

    ``perms_by_method[method]``: (S, n). Every (scenario, method) x ``rollouts`` runs in one
    batched env (split by scenarios above ``max_episodes`` episodes). Rollout r of scenario s
    uses the same drift draws for every method (common random numbers, so differences between
    methods are paired), drawn from ``[seed, s]``, so results do not depend on the chunking.
    ``policy``: an object with ``act(env)`` or a factory ``policy(env)`` (see
    ``dronelib.assign.ga``); a factory such as ``exact_policy`` solves every episode's tasks, so
    keep chunks small for it.
    """
    names = list(perms_by_method)
    s_count = len(scenarios)
    if s_count == 0 or not names:
        return {m: np.zeros(0) for m in names}
    n = scenarios[0].n
    if any(s.n != n for s in scenarios):
        raise ValueError("all scenarios must have the same number of drones")
    perms = np.stack([np.asarray(perms_by_method[m], np.int64) for m in names], axis=1)
    if perms.shape != (s_count, len(names), n) or not is_permutation(perms.reshape(-1, n)):
        raise ValueError(f"each method needs an (S, n) = ({s_count}, {n}) array of permutations")
    cfg = scenario_config(env_config, n)
    n_m, horizon = len(names), cfg.horizon
    out = np.empty((s_count, n_m))
    per_chunk = max(1, max_episodes // (n_m * rollouts))
    for lo in range(0, s_count, per_chunk):
        chunk = range(lo, min(lo + per_chunk, s_count))
        c = len(chunk)
        # Row order (scenario, method, rollout); noise stream of a row: (scenario, rollout).
        rows = np.repeat(perms[lo : lo + c], rollouts, axis=1).reshape(-1, n)  # (c*M*R, n)
        scen = np.repeat(np.arange(c), n_m * rollouts)
        env = assigned_env(cfg, [scenarios[lo + s] for s in scen], rows)
        noise = np.concatenate(
            [np.random.default_rng([seed, s]).random((horizon, rollouts, n)) for s in chunk],
            axis=1,
        )
        stream = scen * rollouts + np.tile(np.arange(rollouts), c * n_m)
        returns = rollout(env, policy_for(policy, env), noise=noise, streams=stream).returns
        out[lo : lo + c] = returns.reshape(c, n_m, rollouts).mean(axis=2)
    return {m: out[:, k] for k, m in enumerate(names)}
