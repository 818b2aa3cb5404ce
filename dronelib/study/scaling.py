"""Scaling beyond the paper (notebook 07, issue #13): state spaces, packet assignment for
2 to 10,000 drones, and continuous operation.

State spaces
    ``space_rows`` counts states and state-action pairs of 1 to 10 drones from the definitions
    (``dronelib.env.spaces``); ``training_costs`` reads what each learner of this study paid in
    training time from the results files of notebooks 04 and 05 (None where not run yet).

Fleets
    A fleet of n drones is n start cells and n packets with their delivery points, as flat
    cells (``draw_fleet``). With more than a third of the map's free cells in drones, cells
    must be shared (``DeliveryConfig(shared_cells=True)``): the 10x10 map has 90 free cells.
    The value matrices ``values[i, j]`` (drone i carrying packet j) are built once per
    *distinct* task and start cell, so their cost grows with the distinct tasks (at most
    90 x 89 on 10x10) and not with n^2 pairs:

    - ``q_value_matrix``: the network's own ``max_a Q(s0, a)`` (one batched forward pass over
      the distinct (start cell, task) pairs);
    - ``exact_matrix``: the exact optimal values (one backward induction per distinct task,
      vectorized over start cells);
    - ``policy_matrix``: the exact expected return of the network's greedy policy
      (``dronelib.learn.policy.greedy_start_values``).

    Methods: ``greedy_nearest_cells`` (the same assignment as
    ``dronelib.assign.baselines.greedy_nearest``, at the cost of the distinct cells instead of
    the drones), Hungarian on each matrix, the paper's GA (K rollouts of the network's greedy
    policy, tabulated; on shared cells a ``Scenario(shared_cells=True)``) and
    ``evolve_on_values``: the same GA with a noise-free
    fitness, the sum of the policy matrix's entries of a permutation (each drone's exact
    expected return under the network). ``fleet_run`` times and scores every method on one
    fleet; it is the run function of the sweep (``dronelib.study.sweeps.run_sweep``).

Continuous operation
    ``continuous_rows`` runs ``dronelib.assign.dispatch.simulate`` at several arrival rates
    for each dispatcher and summarizes each metric with its 95% interval over the independent
    episodes; ``QDispatcher`` is a dispatcher by Hungarian on the network's Q (flown by the
    network, ``QPolicy``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from dronelib.assign.baselines import grid_distances, hungarian_on_values
from dronelib.assign.dispatch import ExactTables, simulate
from dronelib.assign.ga import GAConfig, GAResult, evolve, search
from dronelib.assign.scenario import Scenario
from dronelib.common.checks import check_int
from dronelib.common.io import CorruptFileError, read_json
from dronelib.common.stats import mean_ci95
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import drone_states
from dronelib.env.maps import GridMap
from dronelib.env.spaces import joint_state_actions, joint_states
from dronelib.learn.policy import (
    QPolicy,
    greedy_start_values,
    greedy_table_policy,
    load_q_network,
)
from dronelib.solve.exact import exact_start_values

PAPER_STATES_LOG10 = {1: 7, 2: 14, 3: 21, 5: 35}
"""The paper's quoted state counts (powers of ten) for 1, 2, 3 and 5 drones on 10x10."""
PAPER_STATE_ACTIONS_LOG10 = {10: 77}
"""The paper's quoted state-action count for 10 drones (a power of ten)."""

TRAINING_RUNS = {
    "10x10_n3": ("04_correction", "deep correction, 3 drones"),
    "10x10_n3_joint": ("04_correction", "joint DQN+PER, 3 drones"),
    "10x10_n5": ("04_correction", "deep correction, 5 drones"),
    "ppo_policy": ("05_curriculum", "PPO drone policy (1 drone, flies any fleet)"),
    "dqn_policy": ("05_curriculum", "DQN + curriculum (1 drone, the paper's learner)"),
}
"""Training runs whose wall time ``training_costs`` reads: key -> (notebook, label)."""

METHODS = (
    "greedy_nearest",
    "hungarian_q",
    "hungarian_exact",
    "policy_optimal",
    "ga",
    "ga_noise_free",
)
"""The assignment methods of the fleet-size sweep."""
LABELS = {
    "greedy_nearest": "greedy nearest",
    "hungarian_q": "Hungarian on Q",
    "hungarian_exact": "Hungarian on exact values",
    "policy_optimal": "Hungarian on the policy's exact values",
    "ga": "GA (paper, K rollouts)",
    "ga_noise_free": "GA, noise-free fitness",
}

RATES = (0.1, 0.3, 0.6)
"""Packet arrival rates (per step and episode) of the continuous-operation runs."""
DISPATCH_METRICS = ("deliveries_per_100", "mean_delivery_time", "waiting", "lost")


# ------------------------------------------------------------------------- state spaces
def space_rows(width: int = 10, height: int = 10, f_max: int = 10, agents=range(1, 11)) -> list:
    """One row per drone count: exact ``states`` and ``state_actions`` (Python ints), their
    ``log10`` and the paper's quoted powers of ten where it gives one (else None)."""
    rows = []
    for n in agents:
        states = joint_states(width, height, f_max, n)
        pairs = joint_state_actions(width, height, f_max, n)
        rows.append(
            {
                "n_agents": int(n),
                "states": states,
                "state_actions": pairs,
                "states_log10": math.log10(states),
                "state_actions_log10": math.log10(pairs),
                "paper_states_log10": PAPER_STATES_LOG10.get(int(n)),
                "paper_state_actions_log10": PAPER_STATE_ACTIONS_LOG10.get(int(n)),
            }
        )
    return rows


def _wall_s(data: dict, notebook: str, key: str):
    metrics = data.get("metrics", {})
    if notebook == "04_correction":
        setting = metrics.get("settings", {}).get(key)
        return None if setting is None else setting["wall_s"]["mean"]
    if key == "ppo_policy":
        return metrics.get("policy", {}).get("train_wall_s")
    return metrics.get("dqn_policy", {}).get("train_wall_s")


def training_costs(results_dir) -> list[dict]:
    """Training wall time of every run in ``TRAINING_RUNS``, read from ``results_dir``'s
    results files: rows ``{key, label, notebook, wall_s, profile, status}``; ``wall_s`` is None
    and ``status`` "not run yet" where the file (or the setting in it) is missing. A file that
    holds another notebook's results stops with ``CorruptFileError`` naming it."""
    results_dir = Path(results_dir)
    rows = []
    for key, (notebook, label) in TRAINING_RUNS.items():
        path = results_dir / f"{notebook}.json"
        wall_s, profile = None, None
        if path.is_file():
            what = f"the results of notebook {notebook}"
            data = read_json(path, what)
            if data.get("notebook") != notebook:
                reason = f"it holds the results of {data.get('notebook')!r}"
                raise CorruptFileError(path, what, reason)
            wall_s, profile = _wall_s(data, notebook, key), data.get("profile")
        rows.append(
            {
                "key": key,
                "label": label,
                "notebook": notebook,
                "wall_s": None if wall_s is None else float(wall_s),
                "profile": profile,
                "status": "not run yet" if wall_s is None else "ok",
            }
        )
    return rows


# ------------------------------------------------------------------------------ fleets
def fleet_config(base: DeliveryConfig, n: int) -> DeliveryConfig:
    """``base`` with ``n_agents = n``, cells shared when the map has too few for 3n distinct."""
    shared = base.shared_cells or base.grid.n_free < 3 * n
    return base.with_(n_agents=int(n), shared_cells=shared)


def draw_fleet(config: DeliveryConfig, seed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n,) flat start cells, packets and delivery points of one random fleet of
    ``config.n_agents`` drones (``DeliveryEnv``'s random spawn)."""
    env = DeliveryEnv(config, batch_size=1, seed=seed)
    return env.cell[0].copy(), env.task_packet[0].copy(), env.task_dest[0].copy()


def _distinct_tasks(config: DeliveryConfig, packets, dests):
    keys = np.asarray(packets, np.int64) * config.grid.n_cells + np.asarray(dests, np.int64)
    unique, inverse = np.unique(keys, return_inverse=True)
    return unique // config.grid.n_cells, unique % config.grid.n_cells, inverse


def q_value_matrix(
    q_network, config: DeliveryConfig, starts, packets, dests, obs="relative", chunk=32768
) -> np.ndarray:
    """(n, n) the network's ``max`` over moves of ``Q(s0, a)`` for drone i (full fuel on
    ``starts[i]``) starting out with packet j, by batched forward passes over the distinct
    (start cell, task) pairs, ``chunk`` states a pass."""
    starts = np.asarray(starts, np.int64)
    cells, cell_of = np.unique(starts, return_inverse=True)
    t_packets, t_dests, task_of = _distinct_tasks(config, packets, dests)
    c = np.repeat(cells, t_packets.size)
    p, d = np.tile(t_packets, cells.size), np.tile(t_dests, cells.size)
    policy = QPolicy(q_network, config.with_(n_agents=1), obs)
    q = np.empty(c.size, np.float64)
    for lo in range(0, c.size, chunk):
        part = slice(lo, lo + chunk)
        states = drone_states(config.grid.width, c[part], config.f_max, p[part], d[part], False)
        q[part] = policy.q_of_states(states)[:, 1:].max(axis=1)  # a fresh drone may only move
    return q.reshape(cells.size, t_packets.size)[cell_of[:, None], task_of[None, :]]


def exact_matrix(config: DeliveryConfig, starts, packets, dests) -> np.ndarray:
    """(n, n) exact optimal value of drone i carrying packet j: one backward induction per
    distinct task, vectorized over start cells."""
    t_packets, t_dests, task_of = _distinct_tasks(config, packets, dests)
    values = exact_start_values(config.with_(n_agents=1), t_packets, t_dests)  # (K, C)
    return values[task_of[None, :], np.asarray(starts, np.int64)[:, None]]


def policy_matrix(q_network, config: DeliveryConfig, starts, packets, dests, obs="relative"):
    """(n, n) exact expected return of the network's greedy policy, drone i on packet j."""
    t_packets, t_dests, task_of = _distinct_tasks(config, packets, dests)
    values = greedy_start_values(q_network, config.with_(n_agents=1), t_packets, t_dests, obs)
    return values[task_of[None, :], np.asarray(starts, np.int64)[:, None]]


def assignment_total(values: np.ndarray, perm: np.ndarray) -> float:
    """``sum_i values[i, perm[i]]``."""
    return float(values[np.arange(len(perm)), perm].sum())


def greedy_nearest_cells(grid: GridMap, starts, packets) -> np.ndarray:
    """The assignment of ``dronelib.assign.baselines.greedy_nearest`` (repeatedly the closest
    unassigned (drone, packet) by shortest grid path; ties to the lower drone, then the lower
    packet; unreachable pairs last), for flat cells that may be shared.

    Drones on one cell are interchangeable up to their index, so the candidates are one per
    pair of (drone cell, packet cell): that cell's lowest unassigned drone and packet. Each of
    the n matches takes one argmin over the distinct cell pairs, not over the n^2 drone pairs.
    """
    starts = np.asarray(starts, np.int64)
    packets = np.asarray(packets, np.int64)
    n = starts.size
    if packets.size != n:
        raise ValueError(f"starts and packets must have one length, got {n} and {packets.size}")
    s_cells, s_of = np.unique(starts, return_inverse=True)
    p_cells, p_of = np.unique(packets, return_inverse=True)
    dist = grid_distances(grid, p_cells)[:, s_cells].T  # (drone cells, packet cells)
    dist = np.where(np.isinf(dist), grid.n_cells, dist).astype(np.int64)
    # Each cell's drones (packets) in index order, and a pointer to the next unassigned one.
    s_order, p_order = np.argsort(s_of, kind="stable"), np.argsort(p_of, kind="stable")
    s_start = np.searchsorted(s_of[s_order], np.arange(s_cells.size))
    p_start = np.searchsorted(p_of[p_order], np.arange(p_cells.size))
    s_end = np.append(s_start[1:], n)
    p_end = np.append(p_start[1:], n)
    s_ptr, p_ptr = s_start.copy(), p_start.copy()
    base = n + 1
    never = np.iinfo(np.int64).max

    def next_index(order, ptr, end):
        return np.where(ptr < end, order[np.minimum(ptr, n - 1)], never)

    s_next, p_next = next_index(s_order, s_ptr, s_end), next_index(p_order, p_ptr, p_end)
    # Lexicographic key (distance, drone, packet) in one int64.
    key = dist * base * base + s_next[:, None] * base + p_next[None, :]
    perm = np.full(n, -1, np.int64)
    for _ in range(n):  # one match each: the greedy rule is sequential
        a, b = np.unravel_index(np.argmin(key), key.shape)
        perm[s_next[a]] = p_next[b]
        s_ptr[a] += 1
        p_ptr[b] += 1
        s_next[a] = next_index(s_order, s_ptr[a], s_end[a])
        p_next[b] = next_index(p_order, p_ptr[b], p_end[b])
        if s_next[a] == never:
            key[a, :] = never
        else:
            key[a, :] = np.where(
                p_next == never, never, dist[a] * base * base + s_next[a] * base + p_next
            )
        if p_next[b] == never:
            key[:, b] = never
        else:
            key[:, b] = np.where(
                s_next == never, never, dist[:, b] * base * base + s_next * base + p_next[b]
            )
    return perm


def evolve_on_values(values: np.ndarray, config: GAConfig | None = None) -> GAResult:
    """The GA of ``dronelib.assign.ga.evolve`` (same operators, selection, elitism, stopping
    rule and random streams) with a noise-free fitness: a permutation's fitness is
    ``sum_i values[i, perm[i]]``, e.g. each drone's exact expected return under the policy
    (``policy_matrix``). ``n_rollouts`` is 0 and ``cache`` empty: nothing is simulated."""
    t0 = time.perf_counter()
    cfg = config if config is not None else GAConfig()
    values = np.asarray(values, np.float64)
    if values.ndim != 2 or values.shape[0] != values.shape[1]:
        raise ValueError(f"values must be an (n, n) matrix, got shape {values.shape}")
    n = values.shape[0]
    rows = np.arange(n)
    rng = np.random.default_rng([cfg.seed, 0])

    evaluations = [0]

    def fitness(pop: np.ndarray) -> np.ndarray:
        evaluations[0] += len(pop)
        return values[rows[None, :], pop].sum(axis=1)

    best_perm, best_fit, history, mean_history = search(n, fitness, cfg, rng)
    return GAResult(
        perm=best_perm,
        fitness=best_fit,
        history=history,
        mean_history=mean_history,
        n_evaluations=evaluations[0],
        n_rollouts=0,
        wall_s=time.perf_counter() - t0,
        cache={},
    )


@dataclass(frozen=True)
class FleetConfig:
    """One fleet size of the sweep (``fleet_run``): which methods run on it."""

    n_agents: int
    """Drones (and packets) in the fleet."""
    model: str
    """Path of the drone network (``load_q_network``)."""
    map: str = "delivery_10x10"
    methods: tuple = METHODS
    """Methods to run (``METHODS``)."""
    ga_generations: int = GAConfig.generations
    """Generations at most of both GAs."""
    reference: bool = True
    """Compute the policy's exact value matrix and score every method by it (as a fraction of
    ``policy_optimal``); False: times only (the fleets where that matrix is too dear)."""

    def __post_init__(self):
        check_int("n_agents", self.n_agents, 1)
        check_int("ga_generations", self.ga_generations, 0)
        unknown = set(self.methods) - set(METHODS)
        if unknown:
            raise ValueError(f"methods must be among {METHODS}, got {sorted(unknown)}")


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def fleet_run(config: FleetConfig, seed: int) -> dict:
    """Time and score every method of ``config`` on one random fleet drawn from ``seed``.

    Returns ``n_agents``, ``shared_cells``, ``distinct_tasks`` and per method ``<m>_s`` (its
    decision time: value matrix and search, from the cells to the assignment) and, with
    ``reference``, ``<m>_return`` (exact expected return of its assignment flown by the
    network) and ``<m>_fraction`` (of ``policy_optimal``'s, the best for this network); with
    ``hungarian_exact``, ``<m>_exact_return`` (flown by the exact optimal policy). Only
    ``greedy_nearest`` and ``hungarian_exact`` without ``reference`` run with no network
    (``model=""``).
    The GA's time includes tabulating the policy; the noise-free GA's, the policy matrix.
    """
    methods = set(config.methods)
    q_network, obs = None, None
    if config.reference or methods - {"greedy_nearest", "hungarian_exact"}:
        if not config.model:
            raise ValueError("model: these methods (or reference=True) need the drone network")
        q_network, _, meta = load_q_network(config.model)
        obs = meta["obs"]
    cfg = fleet_config(DeliveryConfig(config.map), config.n_agents)
    starts, packets, dests = draw_fleet(cfg, [int(seed), config.n_agents])
    ga_config = GAConfig(seed=int(seed), generations=config.ga_generations)
    out: dict = {
        "n_agents": config.n_agents,
        "shared_cells": cfg.shared_cells,
        "distinct_tasks": int(_distinct_tasks(cfg, packets, dests)[0].size),
    }
    perms: dict[str, np.ndarray] = {}
    policy_m = exact_m = None
    if "greedy_nearest" in methods:
        perms["greedy_nearest"], out["greedy_nearest_s"] = _timed(
            greedy_nearest_cells, cfg.grid, starts, packets
        )
    if "hungarian_q" in methods:
        t0 = time.perf_counter()
        q_m = q_value_matrix(q_network, cfg, starts, packets, dests, obs)
        perms["hungarian_q"] = hungarian_on_values(q_m)
        out["hungarian_q_s"] = time.perf_counter() - t0
    if "hungarian_exact" in methods:
        t0 = time.perf_counter()
        exact_m = exact_matrix(cfg, starts, packets, dests)
        perms["hungarian_exact"] = hungarian_on_values(exact_m)
        out["hungarian_exact_s"] = time.perf_counter() - t0
    if config.reference or methods & {"policy_optimal", "ga_noise_free"}:
        policy_m, matrix_s = _timed(policy_matrix, q_network, cfg, starts, packets, dests, obs)
        out["policy_matrix_s"] = matrix_s
        perms["policy_optimal"], lap_s = _timed(hungarian_on_values, policy_m)
        out["policy_optimal_s"] = matrix_s + lap_s
    if "ga_noise_free" in methods:
        result = evolve_on_values(policy_m, ga_config)
        perms["ga_noise_free"] = result.perm
        out["ga_noise_free_s"] = out["policy_matrix_s"] + result.wall_s
        out["ga_noise_free_search_s"] = result.wall_s
    if "ga" in methods:
        xy = [
            np.stack(np.divmod(a, cfg.grid.width)[::-1], axis=1) for a in (starts, packets, dests)
        ]
        t0 = time.perf_counter()
        table = greedy_table_policy(q_network, cfg, packets, dests, obs)
        result = evolve(Scenario(*xy, shared_cells=cfg.shared_cells), table, ga_config, cfg)
        perms["ga"] = result.perm
        out["ga_s"] = time.perf_counter() - t0
        out["ga_generations_run"] = len(result.history) - 1
    if exact_m is not None:  # every assignment flown by the exact optimal policy instead
        for method, perm in perms.items():
            out[f"{method}_exact_return"] = assignment_total(exact_m, perm)
    if policy_m is not None:
        best = assignment_total(policy_m, perms["policy_optimal"])
        for method, perm in perms.items():
            out[f"{method}_return"] = assignment_total(policy_m, perm)
            out[f"{method}_fraction"] = out[f"{method}_return"] / best if best > 0 else None
    return out


def fleet_configs(sizes, model, ga_max_agents: int, ga_generations: int, full_max: int = 1000):
    """The sweep's configs: every method up to ``full_max`` drones (the paper's GA up to
    ``ga_max_agents``), only greedy nearest and no reference above (time only)."""
    out = []
    for n in sizes:
        if n > full_max:
            out.append(FleetConfig(n, str(model), methods=("greedy_nearest",), reference=False))
            continue
        methods = tuple(m for m in METHODS if m != "ga" or n <= ga_max_agents)
        out.append(FleetConfig(n, str(model), methods=methods, ga_generations=ga_generations))
    return out


def fleet_table(rows: list[dict]) -> list[dict]:
    """Per fleet size and method: the mean decision time and mean fraction of the best
    assignment for the network, each with its 95% interval over the seeds (None where not
    run). Rows with status "error" raise, naming the fleet size and the error."""
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        raise RuntimeError(f"fleet run n_agents={bad[0]['n_agents']} failed:\n{bad[0]['error']}")
    table = []
    for n in sorted({r["n_agents"] for r in rows}):
        group = [r for r in rows if r["n_agents"] == n]
        for method in METHODS:
            times = [r[f"{method}_s"] for r in group if f"{method}_s" in r]
            if not times:
                continue
            fractions = [r.get(f"{method}_fraction") for r in group]
            fractions = [f for f in fractions if f is not None]
            table.append(
                {
                    "n_agents": n,
                    "method": method,
                    "seconds": mean_ci95(times),
                    "fraction": mean_ci95(fractions) if fractions else None,
                    "runs": len(times),
                }
            )
    return table


# -------------------------------------------------------------------- continuous operation
@dataclass
class QDispatcher:
    """Dispatcher (``dronelib.assign.dispatch``'s signature) by Hungarian on the network's
    ``max_a Q`` of each (idle drone with its fuel, waiting packet) pair. Every possible pair is
    made (a PPO actor's outputs are logits, not values, so no threshold); a drone is never given
    the packet on its own cell."""

    q_network: torch.nn.Module
    obs: str = "relative"
    _policy: QPolicy | None = field(default=None, repr=False)

    def __call__(self, idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
        cfg = tables.config
        if self._policy is None:
            self._policy = QPolicy(self.q_network, cfg.with_(n_agents=1), self.obs)
        idle_cells = np.asarray(idle_cells, np.int64)
        packet_cells = np.asarray(packet_cells, np.int64)
        k, m = idle_cells.size, packet_cells.size
        states = drone_states(
            cfg.grid.width,
            np.repeat(idle_cells, m),
            np.repeat(np.asarray(idle_fuel, np.int64), m),
            np.tile(packet_cells, k),
            np.tile(np.asarray(dest_cells, np.int64), k),
            False,
        )
        q = self._policy.q_of_states(states)[:, 1:].max(axis=1).reshape(k, m).astype(np.float64)
        forbidden = idle_cells[:, None] == packet_cells[None, :]
        drone, packet = linear_sum_assignment(np.where(forbidden, -1e9, q), maximize=True)
        keep = ~forbidden[drone, packet]
        return drone[keep].astype(np.int64), packet[keep].astype(np.int64)


def _summary(values: np.ndarray) -> dict:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"mean": None, "ci95": None, "episodes": 0}
    mean, lo, hi = mean_ci95(finite)
    return {"mean": mean, "ci95": [lo, hi], "episodes": int(finite.size)}


@dataclass
class GADispatcher:
    """Dispatcher (``dronelib.assign.dispatch``'s signature) by the paper's GA with a noise-free
    fitness (``evolve_on_values``) on the same exact values ``hungarian_exact`` uses: each new
    task's value from the idle drone's cell and fuel. The (idle drones x waiting packets) matrix
    is padded square with "stay idle" / "keep waiting" entries worth 0; a pair the GA makes is
    handed out only when its task is worth > 0 and the packet is not on the drone's cell, so a
    permutation's fitness is the sum of its pairs' values clipped at 0."""

    config: GAConfig = field(default_factory=GAConfig)

    def __call__(self, idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
        idle_cells = np.asarray(idle_cells, np.int64)
        idle_fuel = np.asarray(idle_fuel, np.int64)
        packet_cells = np.asarray(packet_cells, np.int64)
        rows = tables.rows(packet_cells, dest_cells)
        values = tables.values[rows[None, :], 0, idle_fuel[:, None], idle_cells[:, None]]
        allowed = (idle_cells[:, None] != packet_cells[None, :]) & (values > 0)
        k, m = values.shape
        square = np.zeros((max(k, m), max(k, m)))
        square[:k, :m] = np.where(allowed, values, 0.0)
        perm = evolve_on_values(square, self.config).perm
        drone = np.arange(k)
        packet = perm[:k]
        keep = packet < m
        drone, packet = drone[keep], packet[keep]
        keep = allowed[drone, packet]
        return drone[keep].astype(np.int64), packet[keep].astype(np.int64)


def continuous_rows(
    config: DeliveryConfig,
    rates,
    episodes: int,
    steps: int,
    seed: int,
    dispatchers: dict,
    progress=None,
) -> list[dict]:
    """``simulate`` at each arrival rate for each dispatcher: rows ``{rate, dispatcher,
    <metric>: {mean, ci95, episodes}}`` over the ``episodes`` independent episodes (one seed
    stream each; ``mean_delivery_time`` over the episodes that delivered), plus ``wall_s``.

    ``dispatchers``: name -> ``(dispatch, policy)``: a dispatcher or its name in
    ``dispatch.DISPATCHERS``, and the policy flying the drones (None: ``ExactPolicy``). Every
    dispatcher sees the same arrivals at a rate (one seed per rate); one ``ExactTables`` cache
    serves all runs, filled with every task of the map up front when the runs' expected
    arrivals exceed a quarter of them.
    """
    tables = ExactTables(config.with_(shared_cells=True))
    grid = tables.config.grid
    free = grid.free_cells[:, 1] * grid.width + grid.free_cells[:, 0]
    packets, dests = (a.reshape(-1) for a in np.meshgrid(free, free, indexing="ij"))
    packets, dests = packets[packets != dests], dests[packets != dests]
    # Solving tasks as they come costs a backward induction per dispatch event that meets a
    # new one; when the arrivals will meet a good share of all tasks anyway, solving them all
    # in large chunks up front is cheaper (same values).
    if sum(rates) * steps * episodes > packets.size / 4:
        tables.rows(packets, dests)
    jobs = [(rate, name) for rate in rates for name in dispatchers]
    rows = []
    for rate, name in progress(jobs, desc="continuous operation") if progress else jobs:
        dispatch, policy = dispatchers[name]
        t0 = time.perf_counter()
        result = simulate(
            config,
            episodes,
            steps,
            rate,
            dispatch=dispatch,
            policy=policy,
            seed=[int(seed), int(round(1000 * rate))],
            tables=tables,
        )
        row = {"rate": float(rate), "dispatcher": name, "wall_s": time.perf_counter() - t0}
        for metric in DISPATCH_METRICS:
            row[metric] = _summary(np.asarray(getattr(result, metric), np.float64))
        rows.append(row)
    return rows
