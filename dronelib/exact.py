"""Exact references for the delivery problem: single-agent values, joint optimum, assignment.

One drone with a given task (packet cell, delivery cell) is a small MDP over
``phase x fuel x cell`` (phase 0: packet not yet picked, 1: carrying; delivered and out of fuel
are terminal with value 0). Backward induction over the horizon ``T`` gives the exact optimal
finite-horizon values ``V_t`` and a time-dependent optimal policy. The value is the expected
discounted return from the start state, ``sum_{t<T} gamma^t r_t``, the same definition that
``dronelib.evaluation`` uses for rollouts, so a ratio to it compares like with like.

Drones do not interact and rewards add up, so the joint optimum of n drones with given tasks is
the sum of their single-drone values, and the best packet assignment is a linear assignment
problem on the matrix of exact values (``scipy.optimize.linear_sum_assignment``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .delivery import DeliveryConfig, DeliveryEnv
from .moves import NOOP, OUTCOMES, outcome_probs


@dataclass(frozen=True)
class _Model:
    """Task-independent part of the single-drone MDP over active states (fuel >= 1).

    ``next_state[k, f-1, c, a-1]`` is the flat ``(fuel, cell)`` index reached from fuel f and
    cell c by move a with outcome k; ``expected_base[f-1, c, a-1]`` the expected move and refuel
    reward of that move.
    """

    next_state: np.ndarray  # (3, F, C, 4)
    expected_base: np.ndarray  # (F, C, 4)
    probs: np.ndarray  # (3,)


def _model(cfg: DeliveryConfig) -> _Model:
    grid = cfg.grid
    n_cells, f_max = grid.n_cells, cfg.f_max
    moves = OUTCOMES[1:].T  # (3, 4): realized move of outcome k for intended move a
    next_cell = grid.next_cell[:, moves].transpose(1, 0, 2)  # (3, C, 4)
    moved = next_cell != np.arange(n_cells)[None, :, None]
    burn = moved[:, None] if cfg.fuel_limit else 0  # no fuel limit: moves are free
    fuel = np.arange(1, f_max + 1)[None, :, None, None] - burn  # (3, F, C, 4)
    station = grid.fuel.reshape(-1)[next_cell][:, None]
    refuel = station & (fuel < f_max)
    fuel = np.where(station, f_max, fuel)
    probs = outcome_probs(cfg.p_act)[1]
    base = cfg.r_move + cfg.r_refuel * refuel
    return _Model(
        next_state=fuel * n_cells + next_cell[:, None],
        expected_base=np.tensordot(probs, base, axes=1),
        probs=probs,
    )


@dataclass
class SingleAgentSolution:
    """Exact finite-horizon solution for K single-drone tasks.

    ``values[k, phase, f, cell]``: optimal expected discounted return over the T steps of an
    episode that starts in (phase, f, cell); phase 0: packet not picked, 1: carrying.
    ``policy[k, t, phase, f, cell]``: an optimal action at step t (int8; do-nothing where the
    drone is out of fuel), or None when not requested.
    """

    config: DeliveryConfig
    packets: np.ndarray  # (K,) flat cells
    destinations: np.ndarray  # (K,) flat cells
    values: np.ndarray
    policy: np.ndarray | None

    def start_value(self, starts: np.ndarray) -> np.ndarray:
        """(K,) value of each task from its flat start cell with full fuel."""
        k = np.arange(len(self.packets))
        phase = int(self.config.start_carrying)
        return self.values[k, phase, self.config.f_max, np.asarray(starts)]


def _backup(arrive: np.ndarray, m: _Model) -> np.ndarray:
    """(F, C, 4, K) expected value after a move, given arrival values ``arrive`` ((F+1) C, K).

    Tasks are the last axis so that each gather copies contiguous rows.
    """
    out = m.probs[0] * arrive[m.next_state[0]]
    for k in (1, 2):
        out += m.probs[k] * arrive[m.next_state[k]]
    return out + m.expected_base[..., None]


def solve_single_agent(
    config: DeliveryConfig, packets, destinations, with_policy: bool = False
) -> SingleAgentSolution:
    """Backward induction for tasks given as flat cells ``packets[k]``, ``destinations[k]``.

    Vectorized over tasks, cells, fuel and actions: the only loop is over the T steps. The
    carrying phase depends only on the delivery point, so it is solved once per distinct one.
    """
    cfg = config
    packets = np.atleast_1d(np.asarray(packets, np.int64))
    dests = np.atleast_1d(np.asarray(destinations, np.int64))
    if packets.shape != dests.shape or packets.ndim != 1:
        raise ValueError("packets and destinations must be 1-D arrays of the same length")
    m = _model(cfg)
    n_tasks, n_cells, f_max, gamma = len(packets), cfg.grid.n_cells, cfg.f_max, cfg.gamma
    unique_dests, dest_of_task = np.unique(dests, return_inverse=True)
    n_dests = len(unique_dests)
    cells = np.tile(np.arange(n_cells), f_max + 1)[:, None]
    at_dest = cells == unique_dests[None]  # ((F+1) C, U)
    at_packet = cells == packets[None]  # ((F+1) C, K)
    # Values over flat (fuel, cell) x task; fuel 0 (stuck) keeps value 0 throughout.
    v0 = np.zeros(((f_max + 1) * n_cells, n_tasks))
    v1 = np.zeros(((f_max + 1) * n_cells, n_dests))
    policy = None
    if with_policy:
        policy = np.zeros((cfg.horizon, 2, f_max + 1, n_cells, n_tasks), np.int8)
    for t in range(cfg.horizon - 1, -1, -1):
        # What arriving somewhere is worth: a delivery ends the drone's episode, a pick-up
        # switches it to the carrying phase.
        arrive1 = np.where(at_dest, cfg.r_deliver, gamma * v1)
        arrive0 = np.where(at_packet, cfg.r_pick + gamma * v1[:, dest_of_task], gamma * v0)
        q1 = _backup(arrive1, m)  # (F, C, 4, U)
        q0 = _backup(arrive0, m)  # (F, C, 4, K)
        v1[n_cells:] = q1.max(axis=2).reshape(-1, n_dests)
        v0[n_cells:] = q0.max(axis=2).reshape(-1, n_tasks)
        if policy is not None:
            policy[t, 0, 1:] = q0.argmax(axis=2) + 1
            policy[t, 1, 1:] = q1.argmax(axis=2)[..., dest_of_task] + 1
    values = np.stack([v0, v1[:, dest_of_task]]).reshape(2, f_max + 1, n_cells, n_tasks)
    if policy is not None:
        policy = np.ascontiguousarray(policy.transpose(4, 0, 1, 2, 3))
    return SingleAgentSolution(cfg, packets, dests, values.transpose(3, 0, 1, 2), policy)


def _flat(env: DeliveryEnv) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return env.cell.copy(), env.task_packet, env.task_dest


def task_values(config: DeliveryConfig, starts, packets, destinations) -> np.ndarray:
    """Exact value of each drone's task from its start with full fuel; flat cells, any shape."""
    starts, packets, dests = (np.asarray(a, np.int64) for a in (starts, packets, destinations))
    sol = solve_single_agent(config, packets.reshape(-1), dests.reshape(-1))
    return sol.start_value(starts.reshape(-1)).reshape(starts.shape)


def joint_optimum(env: DeliveryEnv) -> np.ndarray:
    """(B,) exact optimal joint value of each episode's current tasks (env just reset).

    The sum of the single-drone values, exact because drones do not interact.
    """
    starts, packets, dests = _flat(env)
    return task_values(env.config, starts, packets, dests).sum(axis=1)


def value_matrix(config: DeliveryConfig, starts, packets, destinations) -> np.ndarray:
    """(B, n, n) exact value of drone i (start ``starts[b, i]``) carrying packet j of episode b."""
    starts, packets, dests = (
        np.atleast_2d(np.asarray(a, np.int64)) for a in (starts, packets, destinations)
    )
    b, n = starts.shape
    sol = solve_single_agent(config, packets.reshape(-1), dests.reshape(-1))
    v0 = sol.values[:, int(config.start_carrying), config.f_max].reshape(
        b, n, -1
    )  # (B, packet j, cell)
    return np.take_along_axis(v0, starts[:, None, :].repeat(n, axis=1), axis=2).transpose(0, 2, 1)


def optimal_assignment(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment maximizing the total value for each (n, n) matrix of a batch.

    Returns ``perm`` (B, n) with drone i carrying packet ``perm[b, i]``, and the totals (B,).
    """
    values = np.asarray(values, np.float64)
    if values.ndim == 2:
        values = values[None]
    perms = np.empty(values.shape[:2], np.int64)
    for b, matrix in enumerate(values):  # one small LAP per scenario
        rows, cols = linear_sum_assignment(matrix, maximize=True)
        perms[b, rows] = cols
    totals = np.take_along_axis(values, perms[..., None], axis=2)[..., 0].sum(axis=1)
    return perms, totals


def apply_assignment(env: DeliveryEnv, perm: np.ndarray) -> None:
    """Give drone i of episode b the packet (and delivery point) ``perm[b, i]``; env just reset."""
    perm = np.asarray(perm, np.int64)
    if perm.shape != env.cell.shape or not np.array_equal(
        np.sort(perm, axis=1), np.broadcast_to(np.arange(env.n_agents), perm.shape)
    ):
        raise ValueError(
            f"perm must hold a permutation of 0..{env.n_agents - 1} per episode, "
            f"shape {env.cell.shape}"
        )
    if env.picked.any() or env.t.any():
        raise ValueError("apply_assignment needs freshly reset episodes")
    env.task_packet = np.take_along_axis(env.task_packet, perm, axis=1)
    env.task_dest = np.take_along_axis(env.task_dest, perm, axis=1)


class ExactPolicy:
    """The exact optimal (time-dependent) policy for the tasks of an env, runnable on the env.

    Solve once after ``reset`` (``ExactPolicy(env)``), then ``act(env)`` each step. Memory is
    about ``220 kB x B x n`` on 10x10 (an int8 action per step, phase, fuel and cell).
    """

    def __init__(self, env: DeliveryEnv):
        self.config = env.config
        self.shape = env.cell.shape
        sol = solve_single_agent(
            env.config, env.task_packet.reshape(-1), env.task_dest.reshape(-1), with_policy=True
        )
        self.table = sol.policy
        self.values = sol.start_value(env.cell.reshape(-1)).reshape(self.shape)
        self._packets, self._dests = env.task_packet.copy(), env.task_dest.copy()

    def act(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) optimal actions for the env's current state."""
        if not (
            np.array_equal(env.task_packet, self._packets)
            and np.array_equal(env.task_dest, self._dests)
        ):
            raise ValueError("the env's tasks changed since this ExactPolicy was solved")
        t = np.minimum(env.t, self.config.horizon - 1)[:, None]
        task = np.arange(self.table.shape[0]).reshape(self.shape)
        act = self.table[task, t, env.picked.astype(np.int64), env.fuel, env.cell]
        return np.where(env.active(), act, NOOP).astype(np.int64)
