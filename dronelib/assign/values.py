"""The value matrices an assignment method reads: ``values[..., i, j]`` is what drone i (from its
start cell, with full fuel) is worth carrying packet j.

- ``solve.exact.exact_value_matrix``: the exact optimum's values;
- ``policy_value_matrix``: the exact expected return of a network's greedy policy (what the
  assignment is worth when that network flies it);
- ``q_value_matrix``: the network's own estimate ``max_a Q(s0, a)``, what a planner without
  rollouts or a model would use.

Each is ``solve.exact.value_matrix`` over the distinct tasks of its (n,) or (B, n) flat cells, so
a fleet of 1,000 drones costs what its distinct tasks cost, not 10^6 pairs.
"""

from __future__ import annotations

import functools

import numpy as np

from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import drone_states
from dronelib.learn.policy import QPolicy, greedy_start_values
from dronelib.solve.exact import value_matrix


def policy_value_matrix(q_network, config: DeliveryConfig, starts, packets, dests, obs="onehot"):
    """(..., n, n) exact expected return of the network's greedy policy, drone i on packet j."""
    one = config.with_(n_agents=1)

    def values(task_packets, task_dests, cells):
        return greedy_start_values(q_network, one, task_packets, task_dests, obs)[:, cells]

    return value_matrix(config, starts, packets, dests, values)


def q_start_values(
    q_network, config: DeliveryConfig, packets, dests, cells, obs="onehot", chunk=32768
):
    """(K, len(cells)) the network's ``max`` over moves of ``Q(s0, a)`` for each task from each
    start cell with full fuel (a fresh drone may only move), ``chunk`` states a forward pass."""
    packets, dests = np.asarray(packets, np.int64), np.asarray(dests, np.int64)
    cells = np.asarray(cells, np.int64)
    c = np.tile(cells, packets.size)
    p, d = np.repeat(packets, cells.size), np.repeat(dests, cells.size)
    policy = QPolicy(q_network, config.with_(n_agents=1), obs)
    q = np.empty(c.size, np.float64)
    for lo in range(0, c.size, chunk):
        part = slice(lo, lo + chunk)
        states = drone_states(config.grid.width, c[part], config.f_max, p[part], d[part], False)
        q[part] = policy.q_of_states(states)[:, 1:].max(axis=1)
    return q.reshape(packets.size, cells.size)


def q_value_matrix(q_network, config: DeliveryConfig, starts, packets, dests, obs="onehot"):
    """(..., n, n) the network's own estimate ``max_a Q(s0, a)`` for drone i starting out with
    packet j (``q_start_values`` over the distinct tasks and start cells)."""
    values = functools.partial(q_start_values, q_network, config, obs=obs)
    return value_matrix(config, starts, packets, dests, values)
