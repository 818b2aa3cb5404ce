"""How far a Q-network is from the exact Q*, on the states its own greedy policy visits.

Only this study can log it along a learning curve, because it has the exact values: the error
of ``Q(s, a)`` against ``Q*(s, a)`` (``SingleDroneModel.q_values``, the optimum with a whole
episode ahead) tells apart *divergence* (the error grows), *bias* (its mean is far from 0:
optimistic or pessimistic values) and *noise* (a small bias but a large spread), and the share
of visited states where the network's greedy move is an optimal one says how much of the error
reaches the policy. ``exact_scorer`` scores a network's greedy policy exactly (backward
induction over its policy table) against the optimum of fixed tasks: the learning curves of
every drone learner use it, so they carry no rollout noise.
"""

from __future__ import annotations

import numpy as np
import torch

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import drone_states, encode
from dronelib.env.rollout import rollout
from dronelib.learn.policy import QPolicy, greedy_policy_values
from dronelib.solve.exact import task_values
from dronelib.solve.single_drone import SingleDroneModel


def exact_scorer(delivery: DeliveryConfig, n_tasks: int, seed: int, obs: str = "relative"):
    """A function ``network -> {"ratio_to_optimum", "regret_mean"}`` on ``n_tasks`` fixed
    one-drone tasks of ``delivery`` (``DeliveryEnv(delivery, n_tasks, seed)``): the greedy
    policy's exact expected return over the tasks' exact optimum, and the mean per-task regret
    (optimum minus that return). About 4 s for 300 tasks of the 10x10 map on one core."""
    env = DeliveryEnv(delivery.with_(n_agents=1), n_tasks, seed)
    starts, packets, dests = env.cell[:, 0], env.task_packet[:, 0], env.task_dest[:, 0]
    optimum = task_values(delivery, starts, packets, dests)

    def score(network) -> dict:
        value = greedy_policy_values(network, delivery, starts, packets, dests, obs)
        return {
            "ratio_to_optimum": float(value.mean() / optimum.mean()),
            "regret_mean": float((optimum - value).mean()),
        }

    return score


class QErrorProbe:
    """Fixed one-drone tasks with their exact Q*; ``__call__(q_network)`` flies the network's
    greedy policy on them and measures its Q against Q* on every state it visits.

    Returns ``q_rmse``, ``q_bias`` (mean of Q - Q*), ``q_error_sd`` (spread of Q - Q* around
    the bias) over the four moves of every visited state, and ``greedy_optimal`` (the share of
    visited states whose greedy move is within ``tie`` of the best Q*).
    """

    def __init__(
        self, delivery: DeliveryConfig, n_tasks: int, seed: int, obs: str, tie: float = 1e-9
    ):
        self.delivery = delivery.with_(n_agents=1)
        self.env = DeliveryEnv(self.delivery, n_tasks, seed)
        self._start = self.env.get_state()
        self.obs, self.tie = obs, tie
        env = self.env
        self.q_star = SingleDroneModel.of(self.delivery).q_values(
            env.task_packet[:, 0], env.task_dest[:, 0]
        )  # (K, 2, F, C, 4)

    def __call__(self, q_network) -> dict:
        env, g = self.env, self.delivery.grid
        env.set_state(self._start)
        states = rollout(env, QPolicy(q_network, self.delivery, self.obs), record=True).states
        env.set_state(self._start)
        task, phase, fuel, cell = [], [], [], []
        for state in states[:-1]:
            live = np.flatnonzero(~state["delivered"][:, 0] & (state["fuel"][:, 0] > 0))
            task.append(live)
            phase.append(state["picked"][live, 0].astype(np.int64))
            fuel.append(state["fuel"][live, 0])
            cell.append(state["cell"][live, 0])
        task, phase, fuel, cell = (np.concatenate(a) for a in (task, phase, fuel, cell))
        exact = self.q_star[task, phase, fuel - 1, cell]  # (N, 4)
        eq16 = drone_states(
            g.width, cell, fuel, env.task_packet[task, 0], env.task_dest[task, 0], phase == 1
        )
        with torch.inference_mode():
            obs = torch.from_numpy(encode(eq16, self.obs, g.width, g.height, self.delivery.f_max))
            q = q_network(obs)[:, 1:].numpy().astype(np.float64)
        error = q - exact
        chosen = exact[np.arange(len(exact)), q.argmax(axis=1)]
        return {
            "q_rmse": float(np.sqrt((error**2).mean())),
            "q_bias": float(error.mean()),
            "q_error_sd": float(error.std()),
            "greedy_optimal": float((chosen >= exact.max(axis=1) - self.tie).mean()),
            "visited_states": int(len(exact)),
        }
