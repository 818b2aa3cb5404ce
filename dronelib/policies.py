"""A single-drone Q-network as a policy of the batched delivery env, and its evaluation.

``QPolicy`` is the frozen drone policy of the later notebooks (deep correction, GA): the same
single-agent network flies every drone of a ``DeliveryEnv`` independently. Each call encodes
the eq. 16 state of every *active* drone in one batched call, runs one forward pass for all of
them, and takes the argmax over the actions ``env.action_mask()`` allows; drones that are done
(delivered or out of fuel) do nothing without touching the network.

``TaskSet`` is a fixed set of random tasks with their exact optimum (``dronelib.exact``): it
replays the same episodes, with the same random draws, for every policy it scores, so a learning
curve is measured on one set of tasks throughout. ``evaluate_on_tasks`` is its one-call form.
``greedy_policy_values`` evaluates the greedy policy of a single-drone network *exactly*
(backward induction over the task's states, the way ``exact.solve_single_agent`` finds the
optimum), which removes the rollouts' sampling noise from a ratio to the optimum.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .delivery import DeliveryConfig, DeliveryEnv
from .dqn import QNetwork
from .encoders import check_obs, encode, obs_size
from .evaluation import Rollout, rollout
from .exact import ExactPolicy, _backup, _model, task_values
from .moves import N_ACTIONS, NOOP
from .results import mean_ci95, to_jsonable


def _device(module: nn.Module) -> torch.device:
    try:
        return next(module.parameters()).device
    except StopIteration:  # a parameter-free module (tests): CPU
        return torch.device("cpu")


class QPolicy:
    """Greedy policy of a single-drone Q-network (5 outputs), applied to every drone.

    ``obs`` is the encoding the network was trained on (one of ``OBS_KINDS``, as in
    ``dronelib.tasks.DeliveryTask`` with one drone). The network is only read (no mode change,
    no gradients), so a training loop can keep using it.
    """

    def __init__(self, q_network: nn.Module, config: DeliveryConfig, obs: str = "onehot"):
        check_obs(obs)
        self.q_network = q_network
        self.config = config
        self.obs = obs
        g = config.grid
        self._shape = (g.width, g.height, config.f_max)

    def _q(self, states: np.ndarray) -> np.ndarray:
        """(K, 5) float32 Q-values of (K, 7) eq. 16 states: one forward pass."""
        obs = torch.from_numpy(encode(states, self.obs, *self._shape))
        device = _device(self.q_network)
        with torch.inference_mode():
            q = self.q_network(obs if device.type == "cpu" else obs.to(device)).cpu().numpy()
        if q.shape != (len(states), N_ACTIONS):
            raise ValueError(
                f"the network must map one drone's observation to {N_ACTIONS} Q-values, "
                f"got output shape {q.shape}"
            )
        return q

    def q_values(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n, 5) float32 Q-values of every drone's current state; -inf where not allowed."""
        mask = env.action_mask().reshape(-1, N_ACTIONS)
        q = self._q(env.state().reshape(-1, 7))
        return np.where(mask, q, -np.inf).reshape(env.batch_size, env.n_agents, N_ACTIONS)

    def act(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) greedy valid actions; do-nothing for drones that are done."""
        active = env.active().reshape(-1)
        actions = np.full(active.shape, NOOP, np.int64)
        rows = np.flatnonzero(active)
        if rows.size:
            q = self._q(env.state().reshape(-1, 7)[rows])
            mask = env.action_mask().reshape(-1, N_ACTIONS)[rows]
            actions[rows] = np.where(mask, q, -np.inf).argmax(axis=1)
        return actions.reshape(env.batch_size, env.n_agents)

    def q_start_values(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) max over allowed actions of Q at every drone's current state (the start
        state after a reset: the network's own estimate of the value of each drone's task)."""
        return self.q_values(env).max(axis=2).astype(np.float64)


def _as_policy(policy, env: DeliveryEnv):
    """A policy object; a factory such as ``ExactPolicy`` is called with the env first."""
    if hasattr(policy, "act") and not isinstance(policy, type):
        return policy
    if callable(policy):
        return policy(env)
    raise TypeError(f"policy must have act(env) or be a factory of one, got {policy!r}")


class TaskSet:
    """``n_tasks`` fixed random episodes of ``config`` (``DeliveryEnv(config, n_tasks, seed)``).

    ``values`` (B,): the exact optimal value of each episode (sum over its drones).
    ``rollout(policy)`` replays the episodes from their start, with the same random draws every
    time (the env's generator is restored too), so two policies meet the same slips while their
    paths agree. The exact policy's rollout is computed once, on first use.
    """

    def __init__(self, config: DeliveryConfig, n_tasks: int = 1000, seed=0):
        self.config = config
        self.env = DeliveryEnv(config, n_tasks, seed)
        self._start = self.env.get_state()
        env = self.env
        self.values = task_values(config, env.cell, env.task_packet, env.task_dest).sum(axis=1)
        self._optimal: Rollout | None = None

    @property
    def n_tasks(self) -> int:
        return self.env.batch_size

    def reset(self) -> DeliveryEnv:
        """The env back at the start of every episode (and at the same generator state)."""
        self.env.set_state(self._start)
        return self.env

    def rollout(self, policy) -> Rollout:
        """Run ``policy`` (or a factory of one, called with the reset env) on every episode."""
        env = self.reset()
        return rollout(env, _as_policy(policy, env))

    def optimal_rollout(self) -> Rollout:
        """Rollouts of the exact optimal policy (cached)."""
        if self._optimal is None:
            self._optimal = self.rollout(ExactPolicy)
        return self._optimal

    def evaluate(self, policy, optimal: bool = True) -> dict:
        """Scores of ``policy`` against the exact optimum of these tasks.

        ``return_mean`` and ``return_ci95`` (discounted return from the start, over the
        tasks), ``optimum_mean``, ``ratio_to_optimum`` (= return_mean / optimum_mean),
        ``success_rate`` (every drone delivered), and with ``optimal`` the exact policy's
        ``optimal_return_mean`` and ``optimal_success_rate`` from its rollouts on the same
        tasks.
        """
        result = self.rollout(policy)
        mean, lo, hi = mean_ci95(result.returns)
        optimum = float(self.values.mean())
        out = {
            "n_tasks": self.n_tasks,
            "return_mean": mean,
            "return_ci95": [lo, hi],
            "optimum_mean": optimum,
            "ratio_to_optimum": mean / optimum,
            "success_rate": float(result.success.mean()),
        }
        if optimal:
            best = self.optimal_rollout()
            out["optimal_return_mean"] = float(best.returns.mean())
            out["optimal_success_rate"] = float(best.success.mean())
        return out


def evaluate_on_tasks(policy, config: DeliveryConfig, n_tasks: int = 1000, seed=0) -> dict:
    """Score ``policy`` on ``n_tasks`` random tasks (``DeliveryEnv(config, n_tasks, seed)``)
    against their exact optimum; the keys of ``TaskSet.evaluate``. ``policy`` may also be a
    factory called with the reset env, e.g. ``ExactPolicy``."""
    return TaskSet(config, n_tasks, seed).evaluate(policy)


# ------------------------------------------------------------------- exact policy evaluation
def _greedy_moves(policy: QPolicy, cfg: DeliveryConfig, packets, dests, chunk: int):
    """(F, C, K) greedy moves (0..3 for up..right) at every active (fuel, cell) of K tasks.

    ``packets[k] = -1`` means the packet is picked up (the carrying phase: the drone sees the
    picked sentinel). Blocked cells keep a dummy move; they are never reached.
    """
    g = cfg.grid
    n_cells, f_max, k = g.n_cells, cfg.f_max, len(packets)
    y, x = np.divmod(np.arange(n_cells), g.width)
    carrying = packets < 0
    py, px = np.divmod(packets, g.width)
    py, px = np.where(carrying, -1, py), np.where(carrying, -1, px)
    dy, dx = np.divmod(dests, g.width)
    table = np.zeros((f_max, n_cells, k), np.int64)
    free = np.flatnonzero(~g.blocked.reshape(-1))
    fu, ce = (a.reshape(-1) for a in np.meshgrid(np.arange(1, f_max + 1), free, indexing="ij"))
    for start in range(0, k, chunk):
        tasks = np.arange(start, min(start + chunk, k))
        t = np.repeat(tasks, fu.size)
        f, c = np.tile(fu, len(tasks)), np.tile(ce, len(tasks))
        states = np.stack([x[c], y[c], f, px[t], py[t], dx[t], dy[t]], axis=1)
        table[f - 1, c, t] = policy._q(states)[:, 1:].argmax(axis=1)
    return table


def greedy_policy_values(
    q_network: nn.Module,
    config: DeliveryConfig,
    starts,
    packets,
    destinations,
    obs: str = "onehot",
    chunk: int = 256,
) -> np.ndarray:
    """Exact expected discounted return of the network's greedy policy on single-drone tasks.

    The same backward induction over ``phase x fuel x cell`` and the T steps as
    ``exact.solve_single_agent``, with the network's (stationary) greedy move in place of the
    max. Flat cells, any shape (one value per task). Costs one forward pass over every active
    state of every task (about 900 per 10x10 task, plus as many per distinct delivery point
    for the carrying phase, which depends on nothing else), ``chunk`` tasks at a time.
    """
    cfg = config
    starts, packets, dests = (np.asarray(a, np.int64) for a in (starts, packets, destinations))
    shape = starts.shape
    starts, packets, dests = starts.reshape(-1), packets.reshape(-1), dests.reshape(-1)
    v = _greedy_values(q_network, cfg, packets, dests, obs, chunk)
    return v[cfg.f_max, starts, np.arange(len(packets))].reshape(shape)


def _greedy_values(q_network, cfg: DeliveryConfig, packets, dests, obs, chunk) -> np.ndarray:
    """((F+1), C, K) exact value at t = 0 of the greedy policy from every (fuel, cell)."""
    policy = QPolicy(q_network, cfg.with_(n_agents=1), obs)
    unique_dests, dest_of_task = np.unique(dests, return_inverse=True)
    n_dests = len(unique_dests)
    pick1 = _greedy_moves(policy, cfg, np.full(n_dests, -1), unique_dests, chunk)[:, :, None]
    pick0 = _greedy_moves(policy, cfg, packets, dests, chunk)[:, :, None]  # (F, C, 1, K)
    m = _model(cfg)
    n_cells, f_max, gamma, k = cfg.grid.n_cells, cfg.f_max, cfg.gamma, len(packets)
    cells = np.tile(np.arange(n_cells), f_max + 1)[:, None]
    at_dest, at_packet = cells == unique_dests[None], cells == packets[None]
    v0 = np.zeros(((f_max + 1) * n_cells, k))
    v1 = np.zeros(((f_max + 1) * n_cells, n_dests))
    for _ in range(cfg.horizon):
        arrive1 = np.where(at_dest, cfg.r_deliver, gamma * v1)
        arrive0 = np.where(at_packet, cfg.r_pick + gamma * v1[:, dest_of_task], gamma * v0)
        q1 = _backup(arrive1, m)  # (F, C, 4, U)
        q0 = _backup(arrive0, m)  # (F, C, 4, K)
        v1[n_cells:] = np.take_along_axis(q1, pick1, axis=2)[:, :, 0].reshape(-1, n_dests)
        v0[n_cells:] = np.take_along_axis(q0, pick0, axis=2)[:, :, 0].reshape(-1, k)
    if getattr(cfg, "start_carrying", False):
        v = v1[:, dest_of_task].reshape(f_max + 1, n_cells, k)
    else:
        v = v0.reshape(f_max + 1, n_cells, k)
    return v


def greedy_start_values(
    q_network, config: DeliveryConfig, packets, destinations, obs="onehot", chunk=256
) -> np.ndarray:
    """(K, C) exact value of the network's greedy policy for each task (flat packet and
    delivery cells) from every start cell with full fuel; distinct tasks are solved once."""
    packets = np.asarray(packets, np.int64).reshape(-1)
    dests = np.asarray(destinations, np.int64).reshape(-1)
    n_cells = config.grid.n_cells
    keys, inverse = np.unique(packets * n_cells + dests, return_inverse=True)
    v = _greedy_values(q_network, config, keys // n_cells, keys % n_cells, obs, chunk)
    return v[config.f_max].T[inverse]


class GreedyTablePolicy:
    """The network's greedy policy tabulated for a fixed set of single-drone tasks.

    The same actions as ``QPolicy`` (the network is a fixed function of the state), looked up
    instead of computed: one forward pass per task state up front, then ``act`` is an index.
    Works on any env whose drones each hold one of these tasks, whatever the assignment.
    """

    def __init__(self, q_network, config: DeliveryConfig, packets, destinations, obs="onehot"):
        packets = np.asarray(packets, np.int64).reshape(-1)
        dests = np.asarray(destinations, np.int64).reshape(-1)
        n_cells = config.grid.n_cells
        keys = np.unique(packets * n_cells + dests)
        policy = QPolicy(q_network, config.with_(n_agents=1), obs)
        pick0 = _greedy_moves(policy, config, keys // n_cells, keys % n_cells, 256)
        pick1 = _greedy_moves(policy, config, np.full(len(keys), -1), keys % n_cells, 256)
        # (K, phase, F, C) moves 1..4; fuel index f - 1 holds fuel f.
        self.table = np.stack([pick0, pick1]).transpose(3, 0, 1, 2).astype(np.int8) + 1
        self._task = np.full(n_cells * n_cells, -1, np.int64)
        self._task[keys] = np.arange(len(keys))

    def act(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) greedy actions for the env's current state; do-nothing where done."""
        task = self._task[env.task_packet * env.grid.n_cells + env.task_dest]
        if (task < 0).any():
            raise ValueError("the env holds a task that this GreedyTablePolicy was not built for")
        fuel = np.maximum(env.fuel - 1, 0)
        act = self.table[task, env.picked.astype(np.int64), fuel, env.cell]
        return np.where(env.active(), act, NOOP).astype(np.int64)


# ------------------------------------------------------------------------- saved networks
def _delivery_fields(config: DeliveryConfig) -> dict:
    """Every init field of the config, the map as its text (so a load needs no template)."""
    out = {f.name: getattr(config, f.name) for f in fields(config) if f.init}
    return {**out, "map": config.grid.text()}


def config_hash(payload: dict) -> str:
    """First 16 hex digits of the SHA-256 of ``payload`` as sorted, compact JSON."""
    text = json.dumps(to_jsonable(payload), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_q_network(
    path, q_network: nn.Module, delivery: DeliveryConfig, dqn_config, obs="onehot", **extra
):
    """Save a single-drone network with what rebuilds it: its DQNConfig (as a dict), the
    delivery problem it was trained on, the observation kind, ``extra`` (JSON-able notes) and
    ``config_hash`` of the two configs. Returns the metadata written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dqn = asdict(dqn_config) if not isinstance(dqn_config, dict) else dict(dqn_config)
    meta = {"dqn_config": dqn, "delivery": _delivery_fields(delivery), "obs": obs, **extra}
    meta["config_hash"] = config_hash({"dqn_config": dqn, "delivery": meta["delivery"]})
    state = {k: v.detach().cpu() for k, v in q_network.state_dict().items()}
    # Atomic: a reader (another notebook, a parallel test) sees the old file or the new one.
    handle = tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", delete=False)
    try:
        with handle:
            torch.save({"meta": meta, "state_dict": state}, handle)
        os.chmod(handle.name, 0o644)
        os.replace(handle.name, path)
    except BaseException:
        Path(handle.name).unlink(missing_ok=True)
        raise
    return meta


def load_q_network(path) -> tuple[nn.Module, DeliveryConfig, dict]:
    """The network saved by ``save_q_network`` (eval mode), its DeliveryConfig and metadata."""
    saved = torch.load(path, weights_only=False)
    meta = saved["meta"]
    delivery = DeliveryConfig(**meta["delivery"])
    g = delivery.grid
    obs_dim = obs_size(meta["obs"], g.width, g.height, delivery.f_max)
    net = QNetwork(obs_dim, N_ACTIONS, tuple(meta["dqn_config"]["hidden"]))
    net.load_state_dict(saved["state_dict"])
    return net.eval(), delivery, meta
