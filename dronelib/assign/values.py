"""The value matrices an assignment method reads: ``values[..., i, j]`` is what drone i (from its
start cell, with full fuel) is worth carrying packet j.

- ``solve.exact.exact_value_matrix``: the exact optimum's values;
- ``policy_value_matrix``: the exact expected return of a network's greedy policy (what the
  assignment is worth when that network flies it);
- ``critic_value_matrix``: a critic's estimate of the flying policy's value (``learn.critic``),
  what a planner without rollouts or a model would use. (A policy network's own outputs are
  not values: an actor's logits only rank moves.)

Each is ``solve.exact.value_matrix`` over the distinct tasks of its (n,) or (B, n) flat cells, so
a fleet of 1,000 drones costs what its distinct tasks cost, not 10^6 pairs.
"""

from __future__ import annotations

import functools

import numpy as np

from dronelib.env.delivery import DeliveryConfig
from dronelib.learn.critic import start_states, state_values
from dronelib.learn.policy import greedy_start_values
from dronelib.solve.exact import value_matrix


def policy_value_matrix(q_network, config: DeliveryConfig, starts, packets, dests, obs="onehot"):
    """(..., n, n) exact expected return of the network's greedy policy, drone i on packet j."""
    one = config.with_(n_agents=1)

    def values(task_packets, task_dests, cells):
        return greedy_start_values(q_network, one, task_packets, task_dests, obs)[:, cells]

    return value_matrix(config, starts, packets, dests, values)


def critic_start_values(
    critic, config: DeliveryConfig, packets, dests, cells, obs="relative", chunk=32768
) -> np.ndarray:
    """(K, len(cells)) the critic's value (``learn.critic``) of each task from each start cell
    with full fuel, ``chunk`` states a forward pass."""
    packets, dests = np.asarray(packets, np.int64), np.asarray(dests, np.int64)
    cells = np.asarray(cells, np.int64)
    one = config.with_(n_agents=1)
    c = np.tile(cells, packets.size)
    p, d = np.repeat(packets, cells.size), np.repeat(dests, cells.size)
    states = start_states(one, c, p, d)
    return state_values(critic, one, obs, states, chunk).reshape(packets.size, cells.size)


def critic_value_matrix(critic, config: DeliveryConfig, starts, packets, dests, obs="relative"):
    """(..., n, n) the critic's estimate of the flying policy's value, drone i starting out with
    packet j (``critic_start_values`` over the distinct tasks and start cells)."""
    values = functools.partial(critic_start_values, critic, config, obs=obs)
    return value_matrix(config, starts, packets, dests, values)
