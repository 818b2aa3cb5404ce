"""The fuel-aware model (``dronelib.solve.fuel_aware``) against brute force with explicit loops,
and the fuel-aware dispatcher with its refuel trips in ``assign.dispatch.simulate``."""

from __future__ import annotations

from itertools import product

import numpy as np
import pytest
from test_exact import STEP, free_cells, landing, outcomes, read

from dronelib.assign.dispatch import (
    DELIVERED,
    REFUEL,
    ExactTables,
    FuelAwareDispatcher,
    hungarian_myopic,
    simulate,
    tables_for,
)
from dronelib.env.delivery import DeliveryConfig
from dronelib.solve.fuel_aware import (
    FuelAwareModel,
    least_service_steps,
    map_tasks,
    throughput_upper_bound,
    trip_values,
)

TINY = "...\n.#F\n..."
WIDE = "F....\n.#...\n....."


def best_move(rows, c, f, p_act, f_max, landed):
    """max over the four moves from (c, f) of the expected reward plus continuation, where
    ``landed(nxt, f2)`` gives a landing's extra reward and continuation value."""
    best = -np.inf
    for a in (1, 2, 3, 4):
        total = 0.0
        for p, nxt in outcomes(c[0], c[1], a, p_act, rows):
            f2, r = landing(rows, c, f, nxt, f_max)
            extra, cont = landed(nxt, f2)
            total += p * (r + extra + cont)
        best = max(best, total)
    return best


def brute_trips(text, f_max, horizon, gamma, p_act, stranded, arrival):
    """{station: {(cell, fuel): value}} of the trip to each station, by loops."""
    rows, _, _ = read(text)
    cells = free_cells(rows)
    stations = [c for c in cells if rows[c[1]][c[0]] == "F"]
    out = {}
    for s, worth in zip(stations, arrival, strict=True):
        V = {(c, f): (stranded if f == 0 else 0.0) for c in cells for f in range(f_max + 1)}
        for _ in range(horizon):
            new = {}
            for c, f in V:
                if f == 0:
                    new[(c, f)] = stranded
                    continue

                def landed(nxt, f2, V=V, s=s, worth=worth):
                    return 0.0, worth if nxt == s else gamma * V[(nxt, f2)]

                new[(c, f)] = best_move(rows, c, f, p_act, f_max, landed)
            V = new
        for f in range(f_max + 1):
            V[(s, f)] = worth
        out[s] = V
    return out


def brute_fuel_aware_task(text, f_max, horizon, gamma, p_act, stranded, ready, packet, dest):
    """{(cell, fuel, phase): value} of one task in the fuel-aware model, by loops; ``ready``
    {(cell, fuel): value} is added, discounted, on delivery."""
    rows, _, _ = read(text)
    cells = free_cells(rows)
    keys = list(product(cells, range(f_max + 1), (0, 1)))
    V = {(c, f, ph): (stranded if f == 0 else 0.0) for c, f, ph in keys}
    for _ in range(horizon):
        new = {}
        for c, f, ph in keys:
            if f == 0:
                new[(c, f, ph)] = stranded
                continue

            def landed(nxt, f2, V=V, ph=ph):
                if ph == 0 and nxt == packet:
                    return 0.1, gamma * V[(nxt, f2, 1)]
                if ph == 1 and nxt == dest:
                    return 1.0, gamma * ready[(nxt, f2)]
                return 0.0, gamma * V[(nxt, f2, ph)]

            new[(c, f, ph)] = best_move(rows, c, f, p_act, f_max, landed)
        V = new
    return V


@pytest.mark.parametrize(
    ("text", "gamma", "p_act", "stranded"),
    [
        (TINY, 0.95, 0.8, -3.0),
        (TINY, 1.0, 0.6, -1.0),
        (WIDE, 0.9, 0.8, -10.0),
        (WIDE, 0.99, 1.0, 0.0),
    ],
)
def test_trips_ready_and_task_values_against_loops(text, gamma, p_act, stranded):
    f_max, horizon = 3, 6
    cfg = DeliveryConfig(map=text, f_max=f_max, horizon=horizon, gamma=gamma, p_act=p_act)
    fa = FuelAwareModel.of(cfg, stranded)
    rows, w, _ = read(text)
    cells = free_cells(rows)
    flat = {c: c[1] * w + c[0] for c in cells}
    arrival = np.linspace(0.3, -0.2, fa.stations.size)
    got, _ = trip_values(fa.task_model, fa.stations, arrival)
    want = brute_trips(text, f_max, horizon, gamma, p_act, stranded, arrival)
    for k, s in enumerate(sorted(want, key=flat.get)):
        assert flat[s] == fa.stations[k]
        for (c, f), v in want[s].items():
            assert np.isclose(got[k, f, flat[c]], v, rtol=0, atol=1e-10), (s, c, f)
    trips = brute_trips(text, f_max, horizon, gamma, p_act, stranded, [0.0] * fa.stations.size)
    ready = {key: max(t[key] for t in trips.values()) for key in trips[next(iter(trips))]}
    for c, f in ready:
        if rows[c[1]][c[0]] == "F":
            ready[(c, f)] = 0.0
        assert np.isclose(fa.ready[f, flat[c]], ready[(c, f)], rtol=0, atol=1e-10)
    tasks = [(p, d) for p in cells for d in cells if p != d][::3]
    sol = fa.task_model.optimal([flat[p] for p, _ in tasks], [flat[d] for _, d in tasks])
    for k, (packet, dest) in enumerate(tasks):
        V = brute_fuel_aware_task(text, f_max, horizon, gamma, p_act, stranded, ready, packet, dest)
        for (c, f, ph), v in V.items():
            assert np.isclose(sol.values[k, ph, f, flat[c]], v, rtol=0, atol=1e-10)


def test_the_fuel_aware_policy_refuels_on_the_way_where_the_paper_policy_does_not():
    """A deterministic map where a drone with 4 of 8 fuel can deliver, but then not get back to
    the station, unless it refuels first: the paper's task MDP flies straight (nothing counts
    after the delivery); the fuel-aware policy detours to the station, and is never stranded."""
    cfg = DeliveryConfig(map="F....\n.....", f_max=8, horizon=14, p_act=1.0)
    fa = FuelAwareModel.of(cfg, -5.0)
    packet, dest, start, fuel = 2, 4, 1, 4  # (2, 0) to (4, 0), from (1, 0); station (0, 0)
    tables, myopic = ExactTables(cfg, fa), ExactTables(cfg)
    value = tables.task_values([start], [fuel], [packet], [dest])[0, 0]
    # Detour: left to the station (refuel), 4 moves to deliver, 4 back to the station.
    want = 0.05 + sum(cfg.gamma**t * -0.04 for t in range(9)) + 0.1 * cfg.gamma**2
    want += cfg.gamma**4 * 1.0 + cfg.gamma**8 * 0.05
    assert np.isclose(value, want)
    assert myopic.task_values([start], [fuel], [packet], [dest])[0, 0] > value
    row, row_myopic = tables.rows([packet], [dest])[0], myopic.rows([packet], [dest])[0]
    assert tables.policy[row, 0, fuel, start] == 3  # left, to the station
    assert myopic.policy[row_myopic, 0, fuel, start] == 4  # right, to the packet


def brute_bfs(text, f_max, packet, dest):
    """Fewest intended moves from ``packet`` (full fuel) to ``dest``, by a loop BFS."""
    rows, _, _ = read(text)
    frontier, seen, steps = [(packet, f_max)], {(packet, f_max)}, 0
    while frontier:
        if any(c == dest for c, _ in frontier):
            return steps
        steps += 1
        nxt = []
        for c, f in frontier:
            if f == 0:
                continue
            for a in (1, 2, 3, 4):
                n = (c[0] + STEP[a][0], c[1] + STEP[a][1])
                if (
                    not (0 <= n[0] < len(rows[0]) and 0 <= n[1] < len(rows))
                    or rows[n[1]][n[0]] == "#"
                ):
                    n = c
                f2 = f - (n != c)
                if rows[n[1]][n[0]] == "F":
                    f2 = f_max
                if (n, f2) not in seen:
                    seen.add((n, f2))
                    nxt.append((n, f2))
        frontier = nxt
    return np.inf


@pytest.mark.parametrize(("text", "f_max"), [(TINY, 3), (WIDE, 2), (WIDE, 4), ("..#..\n..#..", 6)])
def test_least_service_steps_against_a_loop_search(text, f_max):
    cfg = DeliveryConfig(map=text, f_max=f_max)
    rows, w, _ = read(text)
    cells = free_cells(rows)
    tasks = [(p, d) for p in cells for d in cells if p != d]
    got = least_service_steps(
        cfg, [p[1] * w + p[0] for p, _ in tasks], [d[1] * w + d[0] for _, d in tasks]
    )
    want = [1 + brute_bfs(text, f_max, p, d) for p, d in tasks]
    assert np.array_equal(got, want)


def test_throughput_bound_against_a_fractional_knapsack_loop():
    cfg = DeliveryConfig(map=WIDE, f_max=2)
    rows, w, _ = read(WIDE)
    cells = free_cells(rows)
    tasks = [(p, d) for p in cells for d in cells if p != d]
    steps = sorted(1 + brute_bfs(WIDE, 2, p, d) for p, d in tasks)
    for n, rate in [(1, 0.05), (1, 0.5), (2, 0.3), (3, 5.0), (50, 0.5)]:
        left, x = float(n), 0.0
        for s in steps:  # the cheapest tasks first, each arriving at rate / len(tasks)
            if not np.isfinite(s):
                continue
            share = min(1.0, left / (rate / len(tasks) * s))
            x += share * rate / len(tasks)
            left -= share * rate / len(tasks) * s
            if left <= 0:
                break
        assert np.isclose(throughput_upper_bound(cfg, n, rate), x)
        assert throughput_upper_bound(cfg, n, rate) <= rate + 1e-12


# -------------------------------------------------------------------------- the simulator
CFG5 = DeliveryConfig(map="F.....\n..#...\n...#..\n.....F", n_agents=4, f_max=7, shared_cells=True)
"""Two stations, fuel tight enough that the paper's task values strand drones."""


def test_fuel_aware_dispatch_sends_refuel_trips_that_end_on_a_station_and_are_not_deliveries():
    dispatch = FuelAwareDispatcher(-3.0)
    tables = tables_for(CFG5, dispatch)
    result = simulate(CFG5, 6, 150, 0.3, dispatch=dispatch, seed=3, tables=tables, record=True)
    assert result.refuels.sum() > 0
    station = CFG5.grid.fuel.reshape(-1)
    for before, after in zip(result.states[:-1], result.states[1:], strict=True):
        trip = (
            before["picked"] & ~before["delivered"] & (before["task_packet"] == before["task_dest"])
        )
        assert station[before["task_dest"][trip]].all()
        ended = trip & after["delivered"]
        assert station[after["cell"][ended]].all()  # a trip ends on a station, full
        assert (after["fuel"][ended] == CFG5.f_max).all()
    done = result.packet_status == DELIVERED
    assert result.delivered.sum() == done.sum()  # trips are not counted as deliveries
    windows = result.deliveries_per_window(50)
    assert windows.shape == (6, 3)
    assert np.allclose(windows.sum(axis=1) * 50 / 100, result.delivered)


def test_fuel_aware_dispatch_loses_fewer_drones_than_myopic_hungarian():
    myopic = simulate(CFG5, 16, 200, 0.3, dispatch=hungarian_myopic, seed=0)
    dispatch = FuelAwareDispatcher(-3.0)
    fuel_aware = simulate(CFG5, 16, 200, 0.3, dispatch=dispatch, seed=0)
    assert fuel_aware.lost.sum() < myopic.lost.sum()
    assert fuel_aware.delivered.sum() > myopic.delivered.sum()


def test_replanning_takes_back_only_packets_not_picked_up_and_loses_none():
    dispatch = FuelAwareDispatcher(-3.0, replan=True)
    result = simulate(CFG5, 8, 200, 0.5, dispatch=dispatch, seed=1, record=True)
    assert result.replanned.sum() > 0
    assert np.array_equal(result.arrived, result.waiting + result.in_flight + result.delivered)
    # A carried packet stays with its drone until it is delivered: once picked up, a task is
    # never taken back (a refuel trip, carried too, ends on any station).
    station = CFG5.grid.fuel.reshape(-1)
    for before, after in zip(result.states[:-1], result.states[1:], strict=True):
        carried = before["picked"] & ~before["delivered"]
        trip = before["task_packet"] == before["task_dest"]
        same = (before["task_packet"] == after["task_packet"]) & (
            before["task_dest"] == after["task_dest"]
        )
        ended = np.where(trip, station[after["cell"]], after["cell"] == before["task_dest"])
        assert (same | ended | ~carried).all()
    kept = simulate(CFG5, 8, 200, 0.5, dispatch=FuelAwareDispatcher(-3.0), seed=1)
    assert kept.replanned.sum() == 0


def test_fuel_aware_dispatch_needs_its_own_tables():
    dispatch = FuelAwareDispatcher(-3.0)
    with pytest.raises(ValueError, match="fuel-aware tables"):
        simulate(CFG5, 2, 10, 0.5, dispatch=dispatch, seed=0, tables=ExactTables(CFG5))
    other = ExactTables(CFG5, FuelAwareModel.of(CFG5, -1.0))
    with pytest.raises(ValueError, match="stranded"):
        simulate(CFG5, 2, 10, 0.5, dispatch=dispatch, seed=0, tables=other)
    assert REFUEL < 0


def test_the_drone_step_shares_count_the_recorded_states():
    result = simulate(CFG5, 6, 120, 0.4, dispatch=FuelAwareDispatcher(-3.0), seed=2, record=True)
    before_moves = result.states[:-1]  # each step's state after its dispatch
    idle = sum((s["delivered"] & (s["fuel"] > 0)).sum(axis=1) for s in before_moves)
    lost = sum((s["fuel"] == 0).sum(axis=1) for s in before_moves)
    drone_steps = 120 * CFG5.n_agents
    assert np.allclose(result.idle_share, idle / drone_steps)
    assert np.allclose(result.lost_share, lost / drone_steps)
    assert np.allclose(result.idle_share + result.busy_share + result.lost_share, 1.0)
    assert (result.busy_share > 0).all() and (result.idle_share > 0).any()


def test_the_tasks_taken_from_a_station_against_a_loop_and_fewer_at_a_higher_cost():
    packets, dests = map_tasks(CFG5)
    stations = np.flatnonzero(CFG5.grid.fuel.reshape(-1))
    taken = {}
    for cost in (-3.0, -30.0):
        dispatch = FuelAwareDispatcher(cost)
        tables = tables_for(CFG5, dispatch)
        taken[cost] = dispatch.takes_from_stations(tables, packets, dests)
        for k, (p, d) in enumerate(zip(packets, dests, strict=True)):
            worth = [
                tables.task_values([s], [CFG5.f_max], [p], [d])[0, 0] > 0
                for s in stations
                if s != p  # never the packet on the drone's own cell
            ]
            assert taken[cost][k] == any(worth)
    # A costlier stranding lowers every task's value: the tasks taken shrink to a subset.
    assert taken[-3.0].sum() > taken[-30.0].sum() > 0
    assert not (taken[-30.0] & ~taken[-3.0]).any()
