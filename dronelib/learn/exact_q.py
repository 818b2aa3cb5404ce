"""Exact single-drone Q-values as a network of observations: the bases a decomposition can
start from when the answer, or a policy's own values, are known.

``TabularQ`` maps one drone's observation (any of ``env.encoders.OBS_KINDS``) to its 5
Q-values, read from exact tables of the single-drone model (``solve.single_drone``):

- ``TabularQ.optimal``: ``Q*``, the optimal values. A decomposition on it *is* the joint
  optimum (the drones do not interact and rewards add up), so a correction trained on top of it
  has nothing to learn: the oracle test of deep correction.
- ``TabularQ.of_policy``: ``Q^pi`` of a network's greedy policy (for example PPO's actor,
  whose logits are not values): the expected return of each move when that policy flies
  afterwards, by exact policy evaluation rather than a fitted critic.

Both are the values at t = 0 (a whole horizon ahead): the observation carries no time step, so
a stationary network of it can only hold these. A task (packet, delivery point) is solved the
first time an observation of it arrives, a batch of new tasks at a time, and kept (a deep
copy shares the tables); the carrying phase depends on the delivery point only. The
do-nothing output is 0 (it is never allowed while the drone flies), and a drone that is done
gets 0 everywhere (its exact value). The module has no parameters: nothing of it learns.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dronelib.common.checks import check_type
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import check_obs, decode, obs_size
from dronelib.env.moves import N_ACTIONS
from dronelib.learn.policy import greedy_table
from dronelib.solve.single_drone import SingleDroneModel


def _grown(table: np.ndarray, rows: int) -> np.ndarray:
    """``table`` with room for at least ``rows`` rows (doubled when it must grow)."""
    if rows <= len(table):
        return table
    bigger = np.zeros((max(rows, 2 * len(table)), *table.shape[1:]), table.dtype)
    bigger[: len(table)] = table
    return bigger


class TabularQ(nn.Module):
    """Exact ``Q(s, .)`` of one drone from its observation (module docstring)."""

    def __init__(self, config: DeliveryConfig, obs: str, policy: nn.Module | None = None):
        super().__init__()
        check_type("config", config, DeliveryConfig)
        self.config = config.with_(n_agents=1)
        self.obs = check_obs(obs)
        self.policy = policy
        if policy is not None:
            check_type("policy", policy, nn.Module)
            policy.requires_grad_(False)
        g = self.config.grid
        self.shape = (g.width, g.height, self.config.f_max)
        self.obs_dim = obs_size(obs, *self.shape)
        self.model = SingleDroneModel.of(self.config)
        n_cells, f = g.n_cells, self.config.f_max
        # Row of each solved task (packet * C + destination) and of each delivery point.
        self._pick_row = np.full(n_cells * n_cells, -1, np.int64)
        self._carry_row = np.full(n_cells, -1, np.int64)
        # (rows, F + 1, C, 5) move values; fuel 0 and do-nothing stay 0.
        # Grown by doubling (``_grown``): a copy per new batch of tasks would cost quadratic time.
        self._pick = np.zeros((16, f + 1, n_cells, N_ACTIONS), np.float32)
        self._carry = np.zeros((16, f + 1, n_cells, N_ACTIONS), np.float32)
        self._n_pick = self._n_carry = 0
        self._free = np.flatnonzero(~g.blocked.reshape(-1))

    def __deepcopy__(self, memo):
        # Nothing of it learns, and its tables only grow: a copy (a DQN's target network, a
        # frozen base's copy) shares them.
        return self

    @classmethod
    def optimal(cls, config: DeliveryConfig, obs: str) -> TabularQ:
        """``Q*`` of ``config``'s single-drone tasks."""
        return cls(config, obs)

    @classmethod
    def of_policy(cls, network: nn.Module, config: DeliveryConfig, obs: str) -> TabularQ:
        """``Q^pi`` of ``network``'s greedy policy (argmax of its 5 outputs over the moves, as
        ``learn.policy.QPolicy`` flies it) on ``config``'s single-drone tasks."""
        return cls(config, obs, policy=network)

    @property
    def solved_tasks(self) -> int:
        """Tasks solved so far."""
        return self._n_pick

    def _solve(self, packets: np.ndarray, dests: np.ndarray) -> np.ndarray:
        """(K, 2, F + 1, C, 5) move values of K new tasks."""
        table = None
        if self.policy is not None:
            table = greedy_table(self.policy, self.config, packets, dests, self.obs)
        q = self.model.q_values(packets, dests, table)  # (K, 2, F, C, 4)
        out = np.zeros((len(packets), 2, self.shape[2] + 1, q.shape[3], N_ACTIONS), np.float32)
        out[:, :, 1:, :, 1:] = q
        return out

    def _learn_tasks(self, packets: np.ndarray, dests: np.ndarray, carrying: np.ndarray):
        n_cells = self.config.grid.n_cells
        keys = packets * n_cells + dests
        unseen_pick = ~carrying & (self._pick_row[keys] < 0)
        unseen_carry = carrying & (self._carry_row[dests] < 0)
        if not (unseen_pick.any() or unseen_carry.any()):  # the common case once warm
            return
        new_pick = np.unique(keys[unseen_pick])
        new_dest = np.setdiff1d(dests[unseen_carry], new_pick % n_cells)  # those come with one
        # A delivery point seen only while carrying: any other free cell stands for the packet.
        stand_in = np.where(self._free[0] == new_dest, self._free[1], self._free[0])
        new_packets = np.concatenate([new_pick // n_cells, stand_in])
        new_dests = np.concatenate([new_pick % n_cells, new_dest])
        q = self._solve(new_packets, new_dests)
        start = self._n_pick
        self._pick = _grown(self._pick, start + len(q))
        self._pick[start : start + len(q)] = q[:, 0]
        self._n_pick += len(q)
        self._pick_row[new_packets * n_cells + new_dests] = start + np.arange(len(q))
        unseen = self._carry_row[new_dests] < 0
        first = np.unique(new_dests[unseen], return_index=True)[1]
        rows = np.flatnonzero(unseen)[first]
        start = self._n_carry
        self._carry = _grown(self._carry, start + len(rows))
        self._carry[start : start + len(rows)] = q[rows, 1]
        self._n_carry += len(rows)
        self._carry_row[new_dests[rows]] = start + np.arange(len(rows))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(
                f"obs must have shape (B, {self.obs_dim}) for the {self.obs!r} observation, "
                f"got {tuple(obs.shape)}"
            )
        state = decode(obs.detach().cpu().numpy(), self.obs, *self.shape)
        x, y, fuel, px, py, dx, dy = state.T
        width = self.shape[0]
        cell, dest = y * width + x, dy * width + dx
        flying = (dx >= 0) & (fuel > 0)
        carrying = px < 0
        packet = np.where(carrying, 0, py * width + px)
        cell, dest, fuel, packet = (np.where(flying, a, 0) for a in (cell, dest, fuel, packet))
        self._learn_tasks(packet[flying], dest[flying], carrying[flying])
        n_cells = self.config.grid.n_cells
        out = np.zeros((len(state), N_ACTIONS), np.float32)
        pick = flying & ~carrying
        rows = self._pick_row[packet[pick] * n_cells + dest[pick]]
        out[pick] = self._pick[rows, fuel[pick], cell[pick]]
        carry = flying & carrying
        out[carry] = self._carry[self._carry_row[dest[carry]], fuel[carry], cell[carry]]
        return torch.from_numpy(out).to(obs.device)


class TabularV(nn.Module):
    """Exact ``V*(s)`` of one drone from its observation, (B, 1): ``TabularQ.optimal``'s best
    move. The oracle critic: a value estimate that is the answer (``learn.critic``)."""

    def __init__(self, config: DeliveryConfig, obs: str):
        super().__init__()
        self.q = TabularQ.optimal(config, obs)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q(obs)[:, 1:].max(dim=1, keepdim=True).values
