"""Exact references for n drones: task values, joint optimum, value matrices, assignment.

Single-drone values come from ``dronelib.solve.single_drone`` (backward induction over the
horizon; the expected discounted return ``sum_{t<T} gamma^t r_t``, the same definition as the
rollouts of ``dronelib.env.rollout``, so a ratio to it compares like with like).

Drones do not interact and rewards add up, so the joint optimum of n drones with given tasks is
the sum of their single-drone values, and the best packet assignment is a linear assignment
problem on the matrix of exact values. ``value_matrix`` builds any such matrix from per-task
values (exact or a policy's), and ``best_pairs`` is the one linear assignment solver (the
Hungarian method) behind every assignment method and dispatcher of the study.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.solve.single_drone import solve_single_agent

FORBIDDEN = -1e9
"""The score ``best_pairs`` gives a pair that may not be made (below any real value)."""


def task_values(config: DeliveryConfig, starts, packets, destinations) -> np.ndarray:
    """Exact value of each drone's task from its start with full fuel; flat cells, any shape."""
    starts, packets, dests = (np.asarray(a) for a in (starts, packets, destinations))
    sol = solve_single_agent(config, packets.reshape(-1), dests.reshape(-1))
    return sol.start_value(starts.reshape(-1)).reshape(starts.shape)


def joint_optimum(env: DeliveryEnv) -> np.ndarray:
    """(B,) exact optimal joint value of each episode's current tasks (env just reset).

    The sum of the single-drone values, exact because drones do not interact.
    """
    return task_values(env.config, env.cell, env.task_packet, env.task_dest).sum(axis=1)


def distinct_tasks(config: DeliveryConfig, packets, destinations):
    """The distinct (packet, delivery point) tasks among flat cells of any shape: their
    ``(K,)`` packets and delivery points, and each input's task index (the inputs' shape)."""
    packets = np.asarray(packets, np.int64)
    keys = packets * config.grid.n_cells + np.asarray(destinations, np.int64)
    unique, inverse = np.unique(keys, return_inverse=True)
    n_cells = config.grid.n_cells
    return unique // n_cells, unique % n_cells, inverse.reshape(packets.shape)


def value_matrix(config: DeliveryConfig, starts, packets, destinations, start_values):
    """(..., n, n) value of drone i (flat start ``starts[..., i]``, full fuel) carrying packet j
    (``packets[..., j]`` to ``destinations[..., j]``), for (n,) or (B, n) flat cells.

    ``start_values(task_packets, task_destinations, cells) -> (K, len(cells))`` gives each of
    the K distinct tasks' value from each distinct start cell: the exact optimum's
    (``exact_start_values``), a policy's own (``learn.policy.greedy_start_values``) or a
    network's estimate. It is called once, on the distinct tasks and cells, so the cost grows
    with them (at most C x (C - 1) tasks), not with the n^2 pairs.
    """
    starts = config.grid.check_flat("starts", np.asarray(starts))
    t_packets, t_dests, task_of = distinct_tasks(config, packets, destinations)
    if task_of.shape != starts.shape:
        raise ValueError(
            f"starts, packets and destinations must have one shape, got {starts.shape} and "
            f"{task_of.shape}"
        )
    cells, cell_of = np.unique(starts, return_inverse=True)
    per_task = np.asarray(start_values(t_packets, t_dests, cells))  # (K, len(cells))
    return per_task[task_of[..., None, :], cell_of.reshape(starts.shape)[..., :, None]]


def exact_start_values(config: DeliveryConfig, packets, destinations) -> np.ndarray:
    """(..., C) exact optimal value of each task (flat cells, any shape) from every start cell
    with full fuel, in the config's start phase (carrying when ``start_carrying``)."""
    packets, dests = np.asarray(packets), np.asarray(destinations)
    sol = solve_single_agent(config, packets.reshape(-1), dests.reshape(-1))
    return sol.start_values().reshape(*packets.shape, -1)


def exact_value_matrix(config: DeliveryConfig, starts, packets, destinations) -> np.ndarray:
    """(B, n, n) exact value of drone i carrying packet j (flat cells, (B, n) or (n,))."""
    starts = np.atleast_2d(np.asarray(starts))
    packets, dests = np.atleast_2d(packets), np.atleast_2d(destinations)

    def solve(task_packets, task_dests, cells):
        return exact_start_values(config, task_packets, task_dests)[:, cells]

    return value_matrix(config, starts, packets, dests, solve)


def best_pairs(values, allowed=None, idle: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The (row, column) pairs of a (k, m) matrix that maximize the total of their
    ``values[row, col]``, each row and column used at most once: the Hungarian method
    (``scipy.optimize.linear_sum_assignment``), the study's one linear assignment solver.

    ``allowed`` (k, m) bool: only these pairs may be made (default: all). Without ``idle``,
    min(k, m) pairs are made if the allowed ones permit. With ``idle``, a row may also stay
    unpaired, worth 0, so no pair worth <= 0 is made (a drone that stays idle rather than take a
    task worth nothing). Returns the rows (increasing) and their columns, as int64 arrays.
    """
    values = np.asarray(values, np.float64)
    if values.ndim != 2:
        raise ValueError(f"values must be a (k, m) matrix, got shape {values.shape}")
    allowed = np.ones(values.shape, bool) if allowed is None else np.asarray(allowed, bool)
    if allowed.shape != values.shape:
        raise ValueError(f"allowed must have values' shape {values.shape}, got {allowed.shape}")
    if not np.isfinite(values[allowed]).all():
        raise ValueError("values must be finite: the value matrix holds NaN or infinity")
    k, m = values.shape
    # Forbidden pairs far below anything real; one "stay idle" column per row, worth 0.
    scored = np.where(allowed, values, FORBIDDEN)
    if idle:
        scored = np.concatenate([scored, np.zeros((k, k))], axis=1)
    rows, cols = linear_sum_assignment(scored, maximize=True)
    keep = cols < m
    rows, cols = rows[keep], cols[keep]
    keep = allowed[rows, cols]
    if idle:
        keep &= values[rows, cols] > 0
    return rows[keep].astype(np.int64), cols[keep].astype(np.int64)


def assignment_value(values, perms) -> np.ndarray | float:
    """``sum_i values[..., i, perms[..., i]]``: the total value of assignments (drone i carrying
    packet ``perms[..., i]``), (B,) for a batch, a float for one (n, n) matrix."""
    values, perms = np.asarray(values), np.asarray(perms, np.int64)
    total = np.take_along_axis(values, perms[..., None], axis=-1)[..., 0].sum(axis=-1)
    return float(total) if total.ndim == 0 else total


def optimal_assignment(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment (``best_pairs``) maximizing the total value for each (n, n) matrix
    of a batch.

    Returns ``perm`` (B, n) with drone i carrying packet ``perm[b, i]``, and the totals (B,);
    for one (n, n) matrix, its (n,) ``perm`` and total.
    """
    values = np.asarray(values, np.float64)
    if values.ndim == 2:
        perms, totals = optimal_assignment(values[None])
        return perms[0], float(totals[0])
    if values.ndim != 3 or values.shape[1] != values.shape[2]:
        raise ValueError(f"values must be (n, n) or (B, n, n), got shape {values.shape}")
    if not np.isfinite(values).all():
        raise ValueError("values must be finite: the value matrix holds NaN or infinity")
    perms = np.empty(values.shape[:2], np.int64)
    for b, matrix in enumerate(values):  # one small LAP per scenario
        rows, cols = best_pairs(matrix)
        perms[b, rows] = cols
    return perms, assignment_value(values, perms)
