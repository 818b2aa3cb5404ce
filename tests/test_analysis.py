"""Exact regret diagnostics of a policy table, against brute force and Monte Carlo."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.rollout import rollout
from dronelib.solve.analysis import (
    TASK_KINDS,
    outcomes,
    regret_report,
    regret_split,
    shortest_delivery,
    task_kinds,
)
from dronelib.solve.single_drone import SingleDroneModel
from dronelib.solve.table_policy import TablePolicy

CFG5 = DeliveryConfig(map="delivery_5x5")


def tasks(config, n, seed):
    env = DeliveryEnv(config, n, seed=seed)
    return env.cell[:, 0], env.task_packet[:, 0], env.task_dest[:, 0]


def random_table(config, n, seed):
    rng = np.random.default_rng(seed)
    table = rng.integers(1, 5, (n, 2, config.f_max + 1, config.grid.n_cells)).astype(np.int8)
    table[:, :, 0] = 0
    return table


def bfs_delivery(config, start, packet, dest):
    """Brute force: breadth-first search over (phase, fuel, cell) with the intended moves."""
    grid, f_max = config.grid, config.f_max
    first = (int(config.start_carrying), f_max, int(start))
    seen, queue = {first}, deque([(first, 0)])
    station = grid.fuel.reshape(-1)
    while queue:
        (phase, fuel, cell), steps = queue.popleft()
        if fuel == 0 or steps >= config.horizon:
            continue
        for a in range(1, 5):
            nxt = int(grid.next_cell[cell, a])
            f = fuel - (nxt != cell) if config.fuel_limit else fuel
            if station[nxt]:
                f = f_max
            ph = 1 if (phase == 1 or nxt == packet) else 0
            if phase == 1 and nxt == dest:
                return steps + 1
            state = (ph, f, nxt)
            if state not in seen:
                seen.add(state)
                queue.append((state, steps + 1))
    return -1


@pytest.mark.parametrize("config", [CFG5, DeliveryConfig(), DeliveryConfig(f_max=4)])
def test_shortest_delivery_matches_breadth_first_search(config):
    s, p, d = tasks(config, 40, seed=3)
    got = shortest_delivery(config, s, p, d)
    want = [bfs_delivery(config, *task) for task in zip(s, p, d, strict=True)]
    assert got.tolist() == want


def test_task_kinds_cover_every_kind_and_follow_their_definitions():
    config = DeliveryConfig(f_max=6)
    s, p, d = tasks(config, 400, seed=1)
    kinds = task_kinds(config, s, p, d)
    assert set(kinds.tolist()) == set(range(len(TASK_KINDS)))
    fuel = shortest_delivery(config, s, p, d)
    free = shortest_delivery(config.with_(fuel_limit=False), s, p, d)
    assert (fuel[kinds == 3] == -1).all()
    assert (free[kinds == 0] <= config.f_max).all()
    assert (fuel[kinds == 2] > free[kinds == 2]).all()
    assert ((fuel[kinds == 1] == free[kinds == 1]) & (free[kinds == 1] > config.f_max)).all()


def test_optimal_policy_has_no_regret_and_splits_add_up():
    s, p, d = tasks(CFG5, 30, seed=2)
    best = SingleDroneModel.of(CFG5).optimal(p, d, with_policy=True)
    zero = regret_split(CFG5, s, p, d, best.policy, chunk=7)
    np.testing.assert_allclose(zero["regret_before_pickup"], 0, atol=1e-12)
    np.testing.assert_allclose(zero["regret_after_pickup"], 0, atol=1e-12)
    table = random_table(CFG5, 30, seed=4)
    split = regret_split(CFG5, s, p, d, table, chunk=7)
    total = split["optimum"] - split["value"]
    np.testing.assert_allclose(split["regret_before_pickup"] + split["regret_after_pickup"], total)
    assert (split["regret_before_pickup"] >= -1e-12).all()
    assert (split["regret_after_pickup"] >= -1e-12).all()
    # A policy that is optimal after the pick-up loses nothing there.
    hybrid = best.policy.copy()
    hybrid[:, :, 0] = table[:, None, 0]
    np.testing.assert_allclose(
        regret_split(CFG5, s, p, d, hybrid)["regret_after_pickup"], 0, atol=1e-12
    )


def test_outcomes_are_probabilities_and_match_monte_carlo():
    s, p, d = tasks(CFG5, 4, seed=5)
    table = random_table(CFG5, 4, seed=6)
    exact = outcomes(CFG5, s, p, d, table)
    parts = ("delivered", "out_of_fuel_before_pickup", "out_of_fuel_after_pickup")
    total = sum(exact[k] for k in parts) + exact["flying_at_horizon"]
    np.testing.assert_allclose(total, 1.0)
    reps = 3000
    env = DeliveryEnv(CFG5, 4 * reps, seed=7)
    xy = [np.repeat(env.xy(a), reps, axis=0)[:, None] for a in (s, p, d)]
    env.reset(starts=xy[0], packets=xy[1], destinations=xy[2])
    result = rollout(env, TablePolicy(CFG5, p, d, table))
    delivered = result.delivered[:, 0].reshape(4, reps).mean(axis=1)
    se = np.sqrt(exact["delivered"] * (1 - exact["delivered"]) / reps) + 1e-9
    assert (np.abs(delivered - exact["delivered"]) <= 4 * se + 1e-3).all()


def test_regret_report_summaries():
    s, p, d = tasks(CFG5, 50, seed=8)
    report = regret_report(CFG5, s, p, d, random_table(CFG5, 50, seed=9))
    summary = report["summary"]
    assert summary["regret_mean"] == pytest.approx(report["regret"].mean())
    assert summary["regret_before_pickup"] + summary["regret_after_pickup"] == pytest.approx(
        summary["regret_mean"]
    )
    shares = [v["share_of_regret"] for v in summary["by_kind"].values() if v["tasks"] > 0]
    assert sum(shares) == pytest.approx(1.0)
    assert summary["optimal_delivered"] >= summary["delivered"] - 1e-9
