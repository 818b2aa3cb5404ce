"""The fuel-aware single-drone model for continuous operation, refuel trips, and an upper bound
on a fleet's throughput.

Why
    In continuous operation a drone serves task after task. The paper's task MDP
    (``dronelib.solve.single_drone``) ends the drone's episode at the delivery, so a delivery
    made on the last unit of fuel, far from a station, is worth as much as one that leaves the
    drone ready for the next task, and a drone that runs dry costs nothing. A dispatcher on
    those values strands its fleet.

The model: serve, then be ready again
    The same moves, drift, fuel and rewards, with two terms added (``SingleDroneModel``'s
    ``stranded`` and ``after_delivery``):

    - being out of fuel off a station is worth ``stranded`` (< 0) instead of 0: the fleet
      loses the drone;
    - a delivery made in flat state (fuel f, cell c) adds ``gamma * ready[f, c]``, the exact
      optimal value of the trip from there to a fuel station (below), 0 on a station.

    So a task's fuel-aware value is the exact optimum of "serve it, then get to a station",
    and its optimal policy refuels on the way wherever the fuel is tight.

Refuel trips
    ``trip_values(model, stations, arrival)``: the exact optimal value ``[s, f, c]`` of flying
    from (f, c) to station s (moves cost ``r_move``, a station that raises the fuel earns
    ``r_refuel``, running dry costs ``stranded``, landing on s ends the trip and is worth
    ``arrival[s]``), over the horizon T, and its moves at t = 0. ``ready`` is the best trip
    with ``arrival`` 0.

Least risk
    ``least_risk``: for each task, the smallest probability, over every policy and every start
    cell at full fuel, that a drone fails to deliver and then reach a station within the
    horizon: the same induction with no rewards, no discount, and 1 for standing on a station
    after the delivery. Under drift it is above 0 for nearly every task of a map with tight
    fuel, so that risk is the map's, not a dispatcher's.

Throughput bound
    A delivery occupies one drone for at least ``least_service_steps``: one step to reach the
    packet (it is never on the drone's own cell), then the fewest moves from the packet, with
    full fuel, to the delivery point, with refuelling stops where the fuel does not reach
    (no drift: the drift only adds steps). ``throughput_upper_bound`` is the fluid bound of n
    drones serving a Poisson stream of uniformly drawn tasks: the deliveries per step x that
    fit both ``x <= rate`` and the drone-steps, serving the shortest tasks first. It is loose
    (the drift, the waits and the trips between tasks are left out) but computed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from dronelib.common.checks import check_float, check_int
from dronelib.env.delivery import DeliveryConfig
from dronelib.solve.single_drone import SingleDroneModel, task_cells

STRANDED = -10.0
"""Default value of a drone stranded off a station: the cost notebook 07's declared protocol
chose among ``study.scaling.STRANDED_SPACE`` on 10x10 (``models/07_stranded_tuning.json``). A
larger cost refuses more tasks and loses fewer drones; no cost avoids every loss, since nearly
every task carries some least risk (``least_risk``)."""


def trip_values(model: SingleDroneModel, stations, arrival=None) -> tuple[np.ndarray, np.ndarray]:
    """Exact optimal values ``(S, F+1, C)`` and t = 0 moves ``(S, F+1, C)`` (int8, 1..4, 0 at
    fuel 0) of the trip to each station (module docstring); ``arrival`` (S,) is what landing on
    station s is worth (default 0). On station s itself the value is ``arrival[s]``."""
    cfg = model.config
    n_cells, f_max, gamma = cfg.grid.n_cells, cfg.f_max, cfg.gamma
    stations = np.asarray(stations, np.int64).reshape(-1)
    n = stations.size
    arrival = np.zeros(n) if arrival is None else np.asarray(arrival, np.float64).reshape(n)
    at_station = np.tile(np.arange(n_cells), f_max + 1)[:, None] == stations[None]
    v = np.zeros(((f_max + 1) * n_cells, n))
    v[:n_cells] = model.stranded
    q = None
    for _ in range(cfg.horizon):
        q = model.backup(np.where(at_station, arrival[None], gamma * v))  # (F, C, 4, S)
        v[n_cells:] = q.max(axis=2).reshape(-1, n)
    values = v.reshape(f_max + 1, n_cells, n).transpose(2, 0, 1).copy()
    values[np.arange(n), :, stations] = arrival[:, None]
    policy = np.zeros((n, f_max + 1, n_cells), np.int8)
    if q is not None:
        policy[:, 1:] = (q.argmax(axis=2) + 1).transpose(2, 0, 1)
    return values, policy


@dataclass(frozen=True)
class FuelAwareModel:
    """One config's fuel-aware task model (module docstring) and its refuel trips."""

    config: DeliveryConfig
    stranded: float
    """Value of a drone out of fuel off a station."""
    stations: np.ndarray
    """(S,) flat cells of the fuel stations."""
    trips: np.ndarray
    """(S, F+1, C) exact optimal value of the trip to each station (arrival worth 0)."""
    trip_policy: np.ndarray
    """(S, F+1, C) its moves at t = 0, flown at every step (a stationary policy)."""
    ready: np.ndarray
    """(F+1, C) value of getting ready again: the best trip, 0 on a station, ``stranded`` at
    fuel 0 off one."""
    task_model: SingleDroneModel
    """The task MDP with ``stranded`` and ``after_delivery = gamma * ready``."""

    @classmethod
    def of(cls, config: DeliveryConfig, stranded: float = STRANDED) -> FuelAwareModel:
        stranded = check_float("stranded", stranded, -float("inf"), 0.0)
        base = replace(SingleDroneModel.of(config), stranded=stranded)
        grid = config.grid
        stations = np.flatnonzero(grid.fuel.reshape(-1))
        trips, trip_policy = trip_values(base, stations)
        ready = np.zeros((config.f_max + 1, grid.n_cells))
        ready[0] = stranded
        if stations.size:
            ready = trips.max(axis=0)
        ready[:, stations] = 0.0
        task_model = replace(base, after_delivery=ready.reshape(-1))
        return cls(config, stranded, stations, trips, trip_policy, ready, task_model)


def least_risk(config: DeliveryConfig, packets, destinations, chunk: int = 512) -> np.ndarray:
    """(K,) exact least risk of each task (flat cells; module docstring), in chunks of
    ``chunk`` tasks."""
    zero = {f"r_{term}": 0.0 for term in ("deliver", "pick", "refuel", "move")}
    cfg = config.with_(gamma=1.0, **zero)
    model = SingleDroneModel.of(cfg)
    grid = cfg.grid
    stations = np.flatnonzero(grid.fuel.reshape(-1))
    success = np.zeros((cfg.f_max + 1, grid.n_cells))  # P(reach a station): the trip's value
    if stations.size:
        trips, _ = trip_values(model, stations, np.ones(stations.size))
        success = trips.max(axis=0)
        success[:, stations] = 1.0
    model = replace(model, after_delivery=success.reshape(-1))
    packets = np.atleast_1d(np.asarray(packets, np.int64))
    dests = np.atleast_1d(np.asarray(destinations, np.int64))
    free = grid.free_cells[:, 1] * grid.width + grid.free_cells[:, 0]
    out = []
    for lo in range(0, packets.size, check_int("chunk", chunk, 1)):
        p, d = packets[lo : lo + chunk], dests[lo : lo + chunk]
        full = model.optimal(p, d).values[:, 0, cfg.f_max][:, free]  # (k, free cells)
        full[free[None, :] == p[:, None]] = -np.inf  # never on the packet's own cell
        out.append(1.0 - full.max(axis=1))
    return np.clip(np.concatenate(out) if out else np.zeros(0), 0.0, 1.0)


def map_tasks(config: DeliveryConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every task of the map: (packets, destinations) flat cells of each ordered pair of
    distinct free cells."""
    grid = config.grid
    free = grid.free_cells[:, 1] * grid.width + grid.free_cells[:, 0]
    packets, dests = (a.reshape(-1) for a in np.meshgrid(free, free, indexing="ij"))
    keep = packets != dests
    return packets[keep], dests[keep]


def least_service_steps(config: DeliveryConfig, packets, destinations) -> np.ndarray:
    """(K,) fewest steps a drone spends on each task (module docstring): 1 to reach the packet,
    then the fewest moves from the packet with full fuel to the delivery point, refuelling where
    needed (a breadth-first search over (fuel, cell) with every move going its intended way);
    ``inf`` where no sequence of moves delivers."""
    packets, dests = task_cells(packets, destinations, config.grid)
    distinct, inverse = np.unique(packets, return_inverse=True)
    steps = _fuel_feasible_steps(config, distinct)  # (P, C)
    return 1.0 + steps[inverse.reshape(-1), dests]


def _fuel_feasible_steps(config: DeliveryConfig, sources: np.ndarray) -> np.ndarray:
    """(P, C) fewest intended moves from each source cell with full fuel to every cell, fuel
    dropping by 1 per cell change and filled on a station; batched over the sources."""
    grid = config.grid
    n_cells, f_max = grid.n_cells, config.f_max
    nxt = grid.next_cell[:, 1:5]  # (C, 4): the cell each move reaches without drift
    moved = nxt != np.arange(n_cells)[:, None]
    station = grid.fuel.reshape(-1)
    n_src = sources.size
    # reached[p, f, c]: (fuel f, cell c) is reachable from source p in the steps taken so far.
    reached = np.zeros((n_src, f_max + 1, n_cells), bool)
    reached[np.arange(n_src), f_max, sources] = True
    best = np.full((n_src, n_cells), np.inf)
    best[np.arange(n_src), sources] = 0.0
    frontier = reached.copy()
    step = 0
    while frontier.any():
        step += 1
        new = np.zeros_like(reached)
        for a in range(4):
            src_f = np.arange(1, f_max + 1) if config.fuel_limit else np.arange(f_max + 1)
            f_after = np.where(
                moved[:, a][None, :], src_f[:, None] - config.fuel_limit, src_f[:, None]
            )
            f_after = np.where(station[nxt[:, a]][None, :], f_max, f_after)  # (F', C)
            hit = frontier[:, src_f]  # (P, F', C)
            p, fi, c = np.nonzero(hit)
            new[p, f_after[fi, c], nxt[c, a]] = True
        frontier = new & ~reached
        reached |= frontier
        got = frontier.any(axis=1) & np.isinf(best)
        best[got] = step
    return best


def throughput_upper_bound(config: DeliveryConfig, n_drones: int, rate: float) -> float:
    """Fluid upper bound on deliveries per step of ``n_drones`` drones serving Poisson arrivals
    (``rate`` per step) of tasks drawn uniformly among the map's ordered pairs of distinct free
    cells (module docstring): the largest x <= rate such that the cheapest share x / rate of the
    tasks takes at most ``n_drones`` drone-steps per step."""
    n_drones = check_int("n_drones", n_drones, 1)
    rate = check_float("rate", rate, 0.0, float("inf"))
    packets, dests = map_tasks(config)
    n_tasks = packets.size
    steps = np.sort(least_service_steps(config, packets, dests))
    steps = steps[np.isfinite(steps)]  # the tasks that can be delivered at all
    # Serving the cheapest tasks first: the drone-steps per step of serving the cheapest k.
    load = rate * np.cumsum(steps) / n_tasks
    k = int(np.searchsorted(load, n_drones, side="right"))
    if k >= steps.size:
        return float(rate * steps.size / n_tasks)
    # Part of the next task fits: the fluid bound is linear between the two.
    done = load[k - 1] if k else 0.0
    extra = (n_drones - done) / (rate * steps[k] / n_tasks)
    return float(rate * (k + extra) / n_tasks)
