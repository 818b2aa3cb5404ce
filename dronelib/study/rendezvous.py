"""The rendezvous experiments of notebooks 02 and 03: DQN runs scored against the exact V*.

``run_rendezvous_dqn(params, seed)`` is a top-level, picklable function, so that
``dronelib.sweeps.run_sweep`` can run configs x seeds in worker processes or on a Dask cluster.
Each run logs the greedy evaluation return and the MSE between ``max_a Q(s, a)`` and the exact
``V*(s)`` over every non-terminal joint state.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from dronelib.common.stats import mean_ci95
from dronelib.env.tabular import Rendezvous
from dronelib.learn.dqn import DQNConfig, train
from dronelib.learn.tasks import RendezvousTask
from dronelib.solve.value_iteration import value_iteration


@dataclass(frozen=True)
class RendezvousReference:
    """The exact solution of the n-agent rendezvous and the states the MSE runs over."""

    problem: Rendezvous
    values: np.ndarray
    """(S,) exact V* of every joint state."""
    observations: np.ndarray
    """(S', obs_dim) encodings of every non-terminal joint state."""
    states: np.ndarray
    """(S',) their joint-state indices."""

    @property
    def tabular_parameters(self) -> int:
        """Entries of a tabular Q: the paper's yardstick for network sizes (Fig. 8)."""
        return self.problem.n_states * self.problem.n_joint_actions

    @property
    def optimum(self) -> float:
        """Mean V* over the non-terminal states: the expected optimal return from a uniform
        random non-terminal start, which is how the evaluation episodes start."""
        return float(self.values[self.states].mean())


@functools.lru_cache(maxsize=4)
def rendezvous_reference(n_agents: int = 2, gamma: float = 0.99, p_act: float = 0.8):
    problem = Rendezvous(n_agents=n_agents, gamma=gamma, p_act=p_act)
    values, _, _ = value_iteration(problem.table())
    task = RendezvousTask(problem, batch_size=1, seed=0)
    observations, states = task.all_nonterminal_observations()
    return RendezvousReference(problem, values, observations, states)


def q_network_parameters(obs_dim: int, n_actions: int, hidden: tuple[int, ...]) -> int:
    """Weights and biases of the MLP ``dronelib.dqn.QNetwork`` builds."""
    widths = [obs_dim, *hidden, n_actions]
    return sum(a * b + b for a, b in zip(widths[:-1], widths[1:], strict=True))


def value_mse(q_network, reference: RendezvousReference) -> float:
    """Mean squared error of ``max_a Q(s, a)`` against ``V*(s)`` over non-terminal states."""
    with torch.no_grad():
        q = q_network(torch.from_numpy(reference.observations)).max(dim=1).values.numpy()
    return float(np.mean((q - reference.values[reference.states]) ** 2))


#: Defaults of the rendezvous DQN runs; a sweep's params override them.
RENDEZVOUS_DEFAULTS = dict(
    total_env_steps=5_000,
    num_envs=1,
    hidden=(64, 64),
    batch_size=32,
    buffer_size=4096,
    learning_starts=200,
    train_every=1,
    gradient_steps=1,
    target_update_every=200,
    lr=1e-3,
    eps_decay_fraction=0.5,
    eval_every=500,
    eval_episodes=200,
)


def run_rendezvous_dqn(params: dict, seed: int) -> dict:
    """One DQN run on the 2-agent 5x5 rendezvous; returns its log and final scores.

    ``params`` overrides ``RENDEZVOUS_DEFAULTS`` and may set ``n_agents`` and any DQNConfig
    field. Torch runs on one thread: the sweeps run one process per core.
    """
    torch.set_num_threads(1)
    params = dict(params)
    n_agents = params.pop("n_agents", 2)
    reference = rendezvous_reference(n_agents)
    config = DQNConfig(
        seed=seed, gamma=reference.problem.gamma, **{**RENDEZVOUS_DEFAULTS, **params}
    )
    make_task = functools.partial(RendezvousTask, reference.problem)
    result = train(
        config,
        make_task,
        eval_fn=lambda q: {"mse": value_mse(q, reference)},
        progress=False,
    )
    last = result.log[-1]
    return {
        "log": result.log,
        "final_mse": last["mse"],
        "final_return": last["eval_return"],
        "optimum": reference.optimum,
        "parameters": q_network_parameters(
            reference.observations.shape[1], reference.problem.n_joint_actions, config.hidden
        ),
        "wall_s": result.wall_s,
    }


def curves(rows: list[dict], key: str, x: str = "bellman_updates") -> tuple[np.ndarray, ...]:
    """Mean and 95% band over seeds of log column ``key``: ``(x, mean, lo, hi)``.

    The runs of one config log at the same env steps, so their rows line up.
    """
    logs = [row["log"] for row in rows if row.get("status", "ok") == "ok"]
    if not logs:
        raise ValueError("no successful run to aggregate")
    length = min(len(log) for log in logs)
    xs = np.array([entry[x] for entry in logs[0][:length]], dtype=float)
    ys = np.array([[entry[key] for entry in log[:length]] for log in logs], dtype=float)
    stats = np.array([mean_ci95(column) for column in ys.T])
    return xs, stats[:, 0], stats[:, 1], stats[:, 2]


def first_reaching(log: list[dict], key: str, threshold: float, x: str = "env_steps"):
    """The first ``x`` at which column ``key`` reaches ``threshold`` (None if it never does)."""
    for entry in log:
        if entry[key] is not None and entry[key] >= threshold:
            return entry[x]
    return None
