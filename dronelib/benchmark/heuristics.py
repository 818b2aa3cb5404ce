"""Hand-written single-drone policies: the heuristic rows of a leaderboard.

Both are functions of the raw observation (``x, y, f, px, py, dx, dy``; ``px = -1`` once the
packet is picked up), so ``score(policy, suite, obs="raw")`` evaluates them exactly:

- ``shortest_path_policy(config)``: fly along a shortest grid path (blocked cells avoided) to
  the packet, then to the delivery point, and ignore fuel;
- ``shortest_path_policy(config, refuel=True)``: the same, but when the fuel left cannot cover
  the path to the current target, fly to the nearest fuel station first (a drone on a station
  is refuelled, so it then heads for the target).

Neither plans for the slippery moves (``p_act``): each step takes the move whose intended cell
is nearest the goal, ties to the lower action.
"""

from __future__ import annotations

import numpy as np

from dronelib.assign.baselines import grid_distances
from dronelib.common.checks import check_bool, check_type
from dronelib.env.delivery import DeliveryConfig


def shortest_path_policy(config: DeliveryConfig, refuel: bool = False):
    """``act(raw_obs, mask) -> actions`` (module docstring) on ``config``'s map; a batch of
    (K, 7) raw observations and (K, 5) masks of the allowed actions gives (K,) actions."""
    check_type("config", config, DeliveryConfig)
    refuel = check_bool("refuel", refuel)
    g = config.grid
    dist = grid_distances(g, np.arange(g.n_cells))  # (C, C); inf where blocked or unreachable
    dist = np.where(np.isinf(dist), g.n_cells * 10, dist)
    moves = g.next_cell  # (C, 5) the cell each intended move leads to
    stations = np.flatnonzero(g.fuel.reshape(-1))
    if refuel and stations.size == 0:
        raise ValueError(f"refuel=True needs fuel stations on the map, and {g!r} has none")
    nearest_station = stations[dist[:, stations].argmin(axis=1)] if stations.size else None

    def act(obs, mask):
        obs = np.asarray(obs).astype(np.int64)
        cell = obs[:, 1] * g.width + obs[:, 0]
        carrying = obs[:, 3] < 0
        packet = np.where(carrying, 0, obs[:, 4] * g.width + obs[:, 3])
        dest = np.maximum(obs[:, 6], 0) * g.width + np.maximum(obs[:, 5], 0)
        goal = np.where(carrying, dest, packet)
        if refuel:
            on_station = nearest_station[cell] == cell
            short = (obs[:, 2] < dist[cell, goal]) & ~on_station
            goal = np.where(short, nearest_station[cell], goal)
        after = dist[goal[:, None], moves[cell]]  # (K, 5) distance left after each move
        after = np.where(np.asarray(mask, bool), after, np.inf)
        return after.argmin(axis=1).astype(np.int64)

    return act


HEURISTICS = {
    "shortest path": dict(refuel=False),
    "shortest path, refuel when short": dict(refuel=True),
}
"""A leaderboard's heuristic rows: name -> ``shortest_path_policy`` arguments."""
