"""The one table policy: actions looked up per task, phase, fuel and cell (and step).

A ``TablePolicy`` holds a policy table (``dronelib.solve.single_drone``'s format) for a set of
distinct single-drone tasks, keyed by (packet, delivery point). ``act`` works on any
``DeliveryEnv`` whose every drone holds one of these tasks, whatever the assignment of tasks to
drones or the batch size. The exact optimal policy is one (``TablePolicy.optimal``,
``exact_policy``); so is a network's greedy policy, tabulated once
(``dronelib.learn.policy.greedy_table_policy``).
"""

from __future__ import annotations

import numpy as np

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.moves import NOOP
from dronelib.solve.single_drone import SingleDroneModel


def task_keys(packets, destinations, n_cells: int) -> np.ndarray:
    """Flat key ``packet * C + destination`` of each task (any shape)."""
    return np.asarray(packets, np.int64) * n_cells + np.asarray(destinations, np.int64)


def distinct_tasks(packets, destinations, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """The distinct (packet, destination) pairs among tasks of any shape, sorted by key."""
    keys = np.unique(task_keys(packets, destinations, n_cells).reshape(-1))
    return keys // n_cells, keys % n_cells


class TablePolicy:
    """Act from ``table[k, ([t,]) phase, fuel, cell]`` for the K distinct tasks
    ``packets[k]`` -> ``destinations[k]`` (flat cells); do-nothing for drones that are done."""

    def __init__(self, config: DeliveryConfig, packets, destinations, table):
        n_cells = config.grid.n_cells
        keys = task_keys(packets, destinations, n_cells).reshape(-1)
        if len(np.unique(keys)) != len(keys):
            raise ValueError("TablePolicy needs distinct (packet, destination) tasks")
        table = np.asarray(table)
        if table.shape[0] != len(keys) or table.ndim not in (4, 5):
            raise ValueError(
                f"table must be (K, [T,] 2, F + 1, C) for K = {len(keys)} tasks, "
                f"got shape {table.shape}"
            )
        self.config = config
        self.table = table
        self.timed = table.ndim == 5
        self._task = np.full(n_cells * n_cells, -1, np.int64)
        self._task[keys] = np.arange(len(keys))

    @classmethod
    def optimal(cls, config: DeliveryConfig, packets, destinations) -> TablePolicy:
        """The exact optimal (time-dependent) policy for the distinct tasks among these."""
        packets, dests = distinct_tasks(packets, destinations, config.grid.n_cells)
        sol = SingleDroneModel.of(config).optimal(packets, dests, with_policy=True)
        return cls(config, packets, dests, sol.policy)

    def act(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) actions for the env's current state."""
        task = self._task[task_keys(env.task_packet, env.task_dest, env.grid.n_cells)]
        if (task < 0).any():
            raise ValueError("the env holds a task that this TablePolicy has no table for")
        index = [task]
        if self.timed:
            index.append(np.minimum(env.t, self.table.shape[1] - 1)[:, None])
        act = self.table[(*index, env.picked.astype(np.int64), env.fuel, env.cell)]
        return np.where(env.active(), act, NOOP).astype(np.int64)


def exact_policy(env: DeliveryEnv) -> TablePolicy:
    """The exact optimal policy for the tasks of ``env`` (solved once; a factory for
    ``TaskSet.rollout`` and the GA). Memory: about 220 kB per distinct task on 10x10."""
    return TablePolicy.optimal(env.config, env.task_packet, env.task_dest)
