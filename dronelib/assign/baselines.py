"""Packet-assignment baselines for the GA (paper Figs. 14-16) and their batched evaluation.

Each baseline maps a ``dronelib.assign.scenario.Scenario`` to ``perm`` (n,): drone i carries packet
``perm[i]``. ``as_given`` and ``random_assignment`` are the paper's baselines; ``greedy_nearest``
is a cheap heuristic (``greedy_nearest_pairs``, the study's one greedy nearest, also behind the
fleet sweep and a dispatcher); ``exact_optimal`` solves the linear assignment problem on the
exact single-drone values (``solve.exact.optimal_assignment``), which is the true optimum
because drones do not interact and rewards add up (STUDY.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import shortest_path

from dronelib.assign.ga import MAX_EPISODES, policy_for
from dronelib.assign.scenario import Scenario, assigned_env, is_permutation, scenario_config
from dronelib.common.checks import check_choice
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.maps import GridMap
from dronelib.env.rollout import rollout
from dronelib.solve.exact import exact_value_matrix, optimal_assignment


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


GREEDY_METRICS = ("path", "manhattan")
"""Distances greedy nearest can pair by: the shortest grid path (moves, blocked cells avoided;
unreachable pairs rank last), or the Manhattan distance (blocked cells ignored)."""


def _cell_distances(grid: GridMap, drone_cells, packet_cells, metric: str) -> np.ndarray:
    if metric == "path":
        dist = grid_distances(grid, packet_cells)[:, drone_cells].T
        return np.where(np.isinf(dist), grid.n_cells, dist).astype(np.int64)
    dy, dx = np.divmod(drone_cells[:, None], grid.width)
    py, px = np.divmod(packet_cells[None, :], grid.width)
    return np.abs(dx - px) + np.abs(dy - py)


def greedy_nearest_pairs(
    grid: GridMap, drone_cells, packet_cells, metric: str = "path", own_cell: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy nearest: repeatedly pair the closest unpaired (drone, packet) by ``metric``
    (``GREEDY_METRICS``), ties to the lower drone, then the lower packet, until drones or
    packets run out. ``own_cell=False`` never pairs a drone with a packet on its own cell (a
    dispatcher's rule: the env picks a packet up only on arrival). Cells are flat and may be
    shared. Returns ``(drone, packet)`` index arrays in the order the pairs were made.

    Drones on one cell are interchangeable up to their index, so the candidates are one per
    pair of (drone cell, packet cell): that cell's lowest unpaired drone and packet. Each match
    takes one argmin over the distinct cell pairs, not over the k x m drone-packet pairs, so
    10,000 drones cost what their distinct cells cost.
    """
    check_choice("metric", metric, GREEDY_METRICS)
    starts = grid.check_flat("drone_cells", np.asarray(drone_cells).reshape(-1))
    packets = grid.check_flat("packet_cells", np.asarray(packet_cells).reshape(-1))
    k, m = starts.size, packets.size
    if k == 0 or m == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    s_cells, s_of = np.unique(starts, return_inverse=True)
    p_cells, p_of = np.unique(packets, return_inverse=True)
    dist = _cell_distances(grid, s_cells, p_cells, metric)  # (drone cells, packet cells)
    barred = np.zeros(dist.shape, bool) if own_cell else s_cells[:, None] == p_cells[None, :]
    # Each cell's drones (packets) in index order, and a pointer to the next unpaired one.
    s_order, p_order = np.argsort(s_of, kind="stable"), np.argsort(p_of, kind="stable")
    s_start = np.searchsorted(s_of[s_order], np.arange(s_cells.size))
    p_start = np.searchsorted(p_of[p_order], np.arange(p_cells.size))
    s_end, p_end = np.append(s_start[1:], k), np.append(p_start[1:], m)
    s_ptr, p_ptr = s_start.copy(), p_start.copy()
    base = max(k, m) + 1
    never = np.iinfo(np.int64).max

    def next_index(order, ptr, end):
        return np.where(ptr < end, order[np.minimum(ptr, order.size - 1)], never)

    def keys(d, drone, packet, bar):
        # Lexicographic key (distance, drone, packet) in one int64; never where no pair is left
        # (the exhausted side's index is zeroed first, so nothing overflows).
        gone = bar | (drone == never) | (packet == never)
        drone, packet = np.where(drone == never, 0, drone), np.where(packet == never, 0, packet)
        return np.where(gone, never, d * base * base + drone * base + packet)

    s_next, p_next = next_index(s_order, s_ptr, s_end), next_index(p_order, p_ptr, p_end)
    key = keys(dist, s_next[:, None], p_next[None, :], barred)
    drones, matched = [], []
    for _ in range(min(k, m)):  # one match each: the greedy rule is sequential
        a, b = np.unravel_index(np.argmin(key), key.shape)
        if key[a, b] == never:
            break
        drones.append(s_next[a])
        matched.append(p_next[b])
        s_ptr[a] += 1
        p_ptr[b] += 1
        s_next[a] = next_index(s_order, s_ptr[a], s_end[a])
        p_next[b] = next_index(p_order, p_ptr[b], p_end[b])
        key[a, :] = keys(dist[a], s_next[a], p_next, barred[a])
        key[:, b] = keys(dist[:, b], s_next, p_next[b], barred[:, b])
    return np.asarray(drones, np.int64), np.asarray(matched, np.int64)


def greedy_nearest_assignment(grid: GridMap, starts, packets) -> np.ndarray:
    """(n,) greedy nearest (``greedy_nearest_pairs`` by shortest grid path) of n drones on flat
    ``starts`` and n packets, as a permutation: drone i carries packet ``perm[i]``."""
    if np.size(starts) != np.size(packets):
        raise ValueError(
            f"starts and packets must have one length, got {np.size(starts)} and {np.size(packets)}"
        )
    drones, matched = greedy_nearest_pairs(grid, starts, packets)
    perm = np.empty(drones.size, np.int64)
    perm[drones] = matched
    return perm


def greedy_nearest(scenario: Scenario, env_config: DeliveryConfig) -> np.ndarray:
    """The greedy nearest assignment of a scenario (``greedy_nearest_assignment``)."""
    starts, packets, _ = scenario.flat(env_config.grid.width)
    return greedy_nearest_assignment(env_config.grid, starts, packets)


def exact_values(scenario: Scenario, env_config: DeliveryConfig) -> np.ndarray:
    """(n, n) exact value of drone i carrying packet j (``exact.exact_value_matrix``)."""
    cfg = scenario_config(env_config, scenario.n, scenario.shared_cells)
    return exact_value_matrix(cfg, *scenario.flat(cfg.grid.width))[0]


def exact_optimal(scenario: Scenario, env_config: DeliveryConfig) -> np.ndarray:
    """The optimal assignment: Hungarian on the exact single-drone values."""
    return optimal_assignment(exact_values(scenario, env_config))[0]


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
