"""Small MDPs with explicit transition tables: the grid world and the rendezvous problem (Fig. 3).

Grid world (Fig. 3a)
    Description: one agent on a grid with blocked cells, a ``G`` goal (+1) and a ``P`` penalty
    (-1) cell, both terminal. Actions: ``0`` do nothing, ``1`` up, ``2`` down, ``3`` left,
    ``4`` right, all always allowed; moves slip as in ``dronelib.env.moves``. Observations: the
    index of the agent's free cell (row-major over free cells). Rewards: ``step_reward = -0.04``
    every step, plus +1 / -1 on entering the goal / penalty. Episode end: on reaching G or P.
    Arguments: ``map`` (default AIMA 4x3), ``p_act``, ``gamma`` (1.0 works: every optimal
    policy terminates), ``step_reward``, ``start``.

Rendezvous (Fig. 3b)
    Description: ``n_agents`` agents on an open 5x5 grid with one rendezvous cell ``R``.
    Actions: joint, ``a = sum_i a_i 5^i`` with per-agent actions as above. Observations: the
    joint state ``s = sum_i c_i C^i`` over free-cell indices ``c_i``. Rewards: ``-0.04`` per
    agent per step, ``+1`` when all agents stand on R. Episode end: all agents on R (terminal),
    or the horizon (batched simulator only).

Both build a ``TabularMDP``: for every (state, action) the successor states, their probabilities
and rewards, inspectable and exact; ``value_iteration`` solves it.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np

from dronelib.common.checks import check_finite, check_gamma, check_int
from dronelib.env.maps import GridMap, as_map
from dronelib.env.moves import N_ACTIONS, OUTCOMES, check_p_act, outcome_probs, realized_action


@dataclass
class TabularMDP:
    """An MDP as successor tables: from state s with action a, outcome k leads to
    ``next_state[s, a, k]`` with probability ``prob[s, a, k]`` and reward ``reward[s, a, k]``.
    Terminal states are absorbing with reward 0."""

    next_state: np.ndarray  # (S, A, K) int64
    prob: np.ndarray  # (S, A, K) float64, rows sum to 1
    reward: np.ndarray  # (S, A, K) float64
    terminal: np.ndarray  # (S,) bool
    gamma: float

    @property
    def n_states(self) -> int:
        return int(self.next_state.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.next_state.shape[1])

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """Dense ``P[s, a, s']`` and expected reward ``R[s, a]`` (small problems only)."""
        s, a, k = self.next_state.shape
        P = np.zeros((s, a, s))
        rows, acts = np.meshgrid(np.arange(s), np.arange(a), indexing="ij")
        for j in range(k):
            np.add.at(P, (rows, acts, self.next_state[:, :, j]), self.prob[:, :, j])
        return P, (self.prob * self.reward).sum(axis=2)


def _absorbing(mdp: TabularMDP) -> TabularMDP:
    """Make terminal states self-loops with reward 0."""
    term = mdp.terminal
    mdp.next_state[term] = np.arange(mdp.n_states)[term, None, None]
    mdp.prob[term], mdp.reward[term] = 0.0, 0.0
    mdp.prob[term, :, 0] = 1.0
    return mdp


def _free_index(grid: GridMap) -> np.ndarray:
    """Flat cell -> free-cell index (-1 on blocked cells)."""
    index = np.full(grid.n_cells, -1, np.int64)
    free = grid.free_cells[:, 1] * grid.width + grid.free_cells[:, 0]
    index[free] = np.arange(len(free))
    return index


def _single_agent_successors(grid: GridMap, p_act: float):
    """(C, 5, 3) successor free-cell indices and probabilities of one agent's moves."""
    index = _free_index(grid)
    free = grid.free_cells[:, 1] * grid.width + grid.free_cells[:, 0]
    nxt = index[grid.next_cell[free][:, OUTCOMES]]
    probs = np.broadcast_to(outcome_probs(p_act), nxt.shape).copy()
    return nxt, probs


class GridWorld:
    """The single-agent grid world of Fig. 3a (see the module docstring)."""

    def __init__(self, map="aima_4x3", p_act=0.8, gamma=1.0, step_reward=-0.04, start=None):
        self.grid = as_map(map, symbols=".#GP")
        self.p_act = check_p_act(p_act)
        self.gamma = check_gamma(gamma)
        self.step_reward = check_finite("step_reward", step_reward)
        goals, penalties = self.grid.marks.get("G", ()), self.grid.marks.get("P", ())
        if not goals:
            raise ValueError("grid world map needs at least one goal cell 'G'")
        index = _free_index(self.grid)
        w = self.grid.width
        self.goal_states = [int(index[y * w + x]) for x, y in goals]
        self.penalty_states = [int(index[y * w + x]) for x, y in penalties]
        if start is None:  # bottom-left free cell, as in AIMA
            cells = self.grid.free_cells
            start = tuple(cells[np.lexsort((cells[:, 0], -cells[:, 1]))[0]])
        x, y = start
        if not (0 <= x < w and 0 <= y < self.grid.height) or self.grid.blocked[y, x]:
            raise ValueError(f"start must be a free (x, y) cell, got {start!r}")
        self.start_state = int(index[y * w + x])

    @property
    def n_states(self) -> int:
        return self.grid.n_free

    def table(self) -> TabularMDP:
        nxt, prob = _single_agent_successors(self.grid, self.p_act)
        terminal = np.zeros(self.n_states, bool)
        terminal[self.goal_states + self.penalty_states] = True
        bonus = np.zeros(self.n_states)
        bonus[self.goal_states], bonus[self.penalty_states] = 1.0, -1.0
        reward = self.step_reward + bonus[nxt]
        return _absorbing(TabularMDP(nxt, prob, reward, terminal, self.gamma))

    def cell_of(self, state: int) -> tuple[int, int]:
        return tuple(int(v) for v in self.grid.free_cells[state])

    def values_on_grid(self, values: np.ndarray) -> np.ndarray:
        """(height, width) array of per-state numbers, NaN on blocked cells (for plotting)."""
        out = np.full((self.grid.height, self.grid.width), np.nan)
        cells = self.grid.free_cells
        out[cells[:, 1], cells[:, 0]] = values
        return out


class Rendezvous:
    """n agents that must all meet on the rendezvous cell (Fig. 3b; module docstring)."""

    def __init__(
        self,
        n_agents=2,
        map="rendezvous_5x5",
        p_act=0.8,
        gamma=0.99,
        step_reward=-0.04,
        goal_reward=1.0,
        horizon=50,
    ):
        self.grid = as_map(map, symbols=".#R")
        self.n_agents = check_int("n_agents", n_agents, 1)
        self.p_act = check_p_act(p_act)
        self.gamma = check_gamma(gamma)
        self.step_reward = check_finite("step_reward", step_reward)
        self.goal_reward = check_finite("goal_reward", goal_reward)
        self.horizon = check_int("horizon", horizon, 1)
        marks = self.grid.marks.get("R", ())
        if len(marks) != 1:
            raise ValueError(f"rendezvous map needs exactly one 'R' cell, found {len(marks)}")
        x, y = marks[0]
        self.meeting_cell = int(_free_index(self.grid)[y * self.grid.width + x])

    @property
    def n_cells(self) -> int:
        return self.grid.n_free

    @property
    def n_states(self) -> int:
        return self.n_cells**self.n_agents

    @property
    def n_joint_actions(self) -> int:
        return N_ACTIONS**self.n_agents

    def decode(self, states: np.ndarray) -> np.ndarray:
        """(..., n) per-agent free-cell indices of joint states."""
        states = np.asarray(states)
        return (states[..., None] // self.n_cells ** np.arange(self.n_agents)) % self.n_cells

    def encode(self, cells: np.ndarray) -> np.ndarray:
        return (np.asarray(cells) * self.n_cells ** np.arange(self.n_agents)).sum(axis=-1)

    def decode_action(self, joint: np.ndarray) -> np.ndarray:
        joint = np.asarray(joint)
        return (joint[..., None] // N_ACTIONS ** np.arange(self.n_agents)) % N_ACTIONS

    def table(self) -> TabularMDP:
        """Joint successor table: (C^n, 5^n, 3^n); dense enough for n <= 3."""
        n = self.n_agents
        nxt1, prob1 = _single_agent_successors(self.grid, self.p_act)
        cells = self.decode(np.arange(self.n_states))  # (S, n)
        acts = self.decode_action(np.arange(self.n_joint_actions))  # (A, n)
        outs = np.array(list(product(range(3), repeat=n)))  # (K, n)
        agent = np.arange(n)
        # nxt1[cells[s, i], acts[a, i], outs[k, i]] for every s, a, k, i
        idx = nxt1[
            cells[:, None, None, agent], acts[None, :, None, agent], outs[None, None, :, agent]
        ]
        prob = prob1[
            cells[:, None, None, agent], acts[None, :, None, agent], outs[None, None, :, agent]
        ].prod(axis=-1)
        nxt = self.encode(idx)
        terminal = (cells == self.meeting_cell).all(axis=1)
        reward = n * self.step_reward + self.goal_reward * terminal[nxt]
        return _absorbing(TabularMDP(nxt, prob, reward, terminal, self.gamma))


class RendezvousEnv:
    """Batched rendezvous simulator: B episodes x n agents, one vectorized ``step``.

    State: (B, n) free-cell indices. ``step(actions (B, n))`` returns reward (B,), terminated,
    truncated (at ``horizon``). Every action is allowed (the mask is all ones). Starts are drawn
    uniformly over non-terminal joint states.
    """

    def __init__(self, problem: Rendezvous, batch_size=1, seed=None):
        self.problem = problem
        self.batch_size = int(batch_size)
        self.rng = np.random.default_rng(seed)
        g = problem.grid
        free = g.free_cells[:, 1] * g.width + g.free_cells[:, 0]
        self._free_flat, self._index = free, _free_index(g)
        self.cells = np.zeros((self.batch_size, problem.n_agents), np.int64)
        self.t = np.zeros(self.batch_size, np.int64)
        self.reset()

    def reset(self, seed=None, mask=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        rows = np.ones(self.batch_size, bool) if mask is None else np.asarray(mask, bool)
        k = int(rows.sum())
        n, m = self.problem.n_agents, self.problem.meeting_cell
        cells = self.rng.integers(0, self.problem.n_cells, size=(k, n))
        # Redraw the rare all-on-the-meeting-cell start.
        bad = (cells == m).all(axis=1)
        while bad.any():
            cells[bad] = self.rng.integers(0, self.problem.n_cells, size=(int(bad.sum()), n))
            bad = (cells == m).all(axis=1)
        self.cells[rows] = cells
        self.t[rows] = 0
        return self.cells.copy()

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    @property
    def gamma(self) -> float:
        return self.problem.gamma

    def joint_state(self) -> np.ndarray:
        return self.problem.encode(self.cells)

    def done(self) -> np.ndarray:
        """(B,) bool: every agent stands on the rendezvous cell (terminated)."""
        return (self.cells == self.problem.meeting_cell).all(axis=1)

    def action_mask(self) -> np.ndarray:
        """(B, n, 5) bool: every action is allowed."""
        return np.ones((*self.cells.shape, N_ACTIONS), bool)

    def get_state(self) -> dict:
        return {"cells": self.cells.copy(), "t": self.t.copy(), "rng": self.rng.bit_generator.state}

    def set_state(self, state: dict) -> None:
        self.cells = np.array(state["cells"], copy=True)
        self.t = np.array(state["t"], copy=True)
        self.rng.bit_generator.state = state["rng"]

    def step(self, actions, draws=None):
        actions = np.asarray(actions)
        if actions.shape != self.cells.shape or np.any((actions < 0) | (actions >= N_ACTIONS)):
            raise ValueError(f"actions must be ints in 0..4 of shape {self.cells.shape}")
        if draws is None:
            draws = self.rng.random(self.cells.shape)
        real = realized_action(actions, draws, self.problem.p_act)
        flat = self._free_flat[self.cells]
        self.cells = self._index[self.problem.grid.next_cell[flat, real]]
        terminated = (self.cells == self.problem.meeting_cell).all(axis=1)
        reward = (
            self.problem.n_agents * self.problem.step_reward + self.problem.goal_reward * terminated
        )
        self.t += 1
        truncated = (self.t >= self.problem.horizon) & ~terminated
        return reward, terminated, truncated, {}
