"""Exact references for n drones: task values, joint optimum, value matrices, assignment.

Single-drone values come from ``dronelib.solve.single_drone`` (backward induction over the
horizon; the expected discounted return ``sum_{t<T} gamma^t r_t``, the same definition as the
rollouts of ``dronelib.env.rollout``, so a ratio to it compares like with like).

Drones do not interact and rewards add up, so the joint optimum of n drones with given tasks is
the sum of their single-drone values, and the best packet assignment is a linear assignment
problem on the matrix of exact values (``scipy.optimize.linear_sum_assignment``).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.solve.single_drone import solve_single_agent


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


def value_matrix(start_values: np.ndarray, starts) -> np.ndarray:
    """(B, n, n) value of drone i (flat start ``starts[b, i]``) carrying packet j of episode b,
    from ``start_values`` (B, n, C): the value of packet j's task from every start cell (the
    exact optimum's, ``exact_start_values``, or a policy's own, e.g. a network's greedy one)."""
    starts = np.atleast_2d(np.asarray(starts))
    if not np.issubdtype(starts.dtype, np.integer) or starts.min(initial=0) < 0:
        raise ValueError("starts must be non-negative integer flat cells")
    n = starts.shape[1]
    gathered = np.take_along_axis(start_values, starts[:, None, :].repeat(n, axis=1), axis=2)
    return gathered.transpose(0, 2, 1)


def exact_start_values(config: DeliveryConfig, packets, destinations) -> np.ndarray:
    """(..., C) exact optimal value of each task (flat cells, any shape) from every start cell
    with full fuel, in the config's start phase (carrying when ``start_carrying``)."""
    packets, dests = np.asarray(packets), np.asarray(destinations)
    sol = solve_single_agent(config, packets.reshape(-1), dests.reshape(-1))
    return sol.start_values().reshape(*packets.shape, -1)


def exact_value_matrix(config: DeliveryConfig, starts, packets, destinations) -> np.ndarray:
    """(B, n, n) exact value of drone i carrying packet j (flat cells, (B, n) or (n,))."""
    packets = np.atleast_2d(np.asarray(packets))
    starts = config.grid.check_flat("starts", np.atleast_2d(np.asarray(starts)))
    return value_matrix(exact_start_values(config, packets, np.atleast_2d(destinations)), starts)


def optimal_assignment(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment maximizing the total value for each (n, n) matrix of a batch.

    Returns ``perm`` (B, n) with drone i carrying packet ``perm[b, i]``, and the totals (B,).
    """
    values = np.asarray(values, np.float64)
    if values.ndim == 2:
        values = values[None]
    if values.ndim != 3 or values.shape[1] != values.shape[2]:
        raise ValueError(f"values must be (n, n) or (B, n, n), got shape {values.shape}")
    if not np.isfinite(values).all():
        raise ValueError("values must be finite: the value matrix holds NaN or infinity")
    perms = np.empty(values.shape[:2], np.int64)
    for b, matrix in enumerate(values):  # one small LAP per scenario
        rows, cols = linear_sum_assignment(matrix, maximize=True)
        perms[b, rows] = cols
    totals = np.take_along_axis(values, perms[..., None], axis=2)[..., 0].sum(axis=1)
    return perms, totals
