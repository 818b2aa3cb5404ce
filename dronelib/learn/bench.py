"""The upper-bound bench: what a network can represent of the optimal drone policy.

A candidate network is fitted by *supervised* learning onto the exact optimal Q-values
(``SingleDroneModel.q_values``, at t = 0) of a set of training tasks, on states drawn from a
chosen distribution, and its greedy policy is scored *exactly* on held-out tasks against their
optimum. It is cheap and free of rollout noise, so it tells architectures and losses apart
before any RL run; the exact targets are a yardstick here, never the study policy's training
signal (that one learns from rewards alone).

Losses
    ``regression``: squared error of the four move outputs against ``Q*``;
    ``advantage``: squared error against the advantages ``Q* - max Q*`` (only the ranking and
    the gaps, not the level); ``classification``: cross-entropy onto the optimal move.
States
    ``uniform``: uniform over (task, phase, fuel >= 1, free cell); ``optimal``: the states the
    exact optimal policy visits (rollouts on the training tasks); ``policy``: the states a
    given policy visits (the learner's own).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from dronelib.common.checks import check_choice, check_hidden, check_int, check_positive
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import check_obs, drone_states, encode, obs_size
from dronelib.env.moves import N_ACTIONS
from dronelib.env.rollout import rollout
from dronelib.learn.dqn import QNetwork
from dronelib.learn.policy import greedy_policy_values
from dronelib.solve.exact import task_values
from dronelib.solve.single_drone import SingleDroneModel
from dronelib.solve.table_policy import exact_policy

LOSSES = ("regression", "advantage", "classification")
STATES = ("uniform", "optimal", "policy")


@dataclass(frozen=True)
class BenchConfig:
    """One fit of the upper-bound bench."""

    loss: str = "classification"
    """One of ``LOSSES``."""
    states: str = "uniform"
    """Where the training states come from, one of ``STATES``."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the candidate ``QNetwork``."""
    obs: str = "relative"
    """Observation encoding of the candidate."""
    train_tasks: int = 2_000
    """Tasks whose exact Q* is the training set."""
    eval_tasks: int = 1_000
    """Held-out tasks the greedy policy is scored on, exactly."""
    gradient_steps: int = 20_000
    """Adam steps."""
    batch_size: int = 1_024
    """States per step."""
    lr: float = 1e-3
    """Adam learning rate (constant)."""
    eval_every: int = 5_000
    """Gradient steps between exact scores."""
    seed: int = 0
    """Seeds the tasks, the states drawn and the network's init."""

    def __post_init__(self):
        check_choice("loss", self.loss, LOSSES)
        check_choice("states", self.states, STATES)
        check_obs(self.obs)
        for name in ("train_tasks", "eval_tasks", "gradient_steps", "batch_size", "eval_every"):
            check_int(name, getattr(self, name), 1)
        check_int("seed", self.seed, 0)
        check_positive("lr", self.lr)
        object.__setattr__(self, "hidden", check_hidden("hidden", self.hidden))


@dataclass
class BenchResult:
    config: BenchConfig
    network: nn.Module
    log: list[dict]
    """Rows: ``gradient_steps``, ``wall_s`` (fitting only), ``ratio_to_optimum``,
    ``regret_mean`` (exact, per held-out task)."""
    wall_s: float


def _tasks(delivery: DeliveryConfig, n: int, seed: int):
    env = DeliveryEnv(delivery.with_(n_agents=1), n, seed)
    return env, env.cell[:, 0].copy(), env.task_packet[:, 0].copy(), env.task_dest[:, 0].copy()


@dataclass(frozen=True)
class BenchTargets:
    """The exact side of a fit (``exact_targets``): what every fit with the same delivery
    config, task counts and seed shares, whatever its loss, states or network."""

    key: tuple
    """(delivery config, train_tasks, eval_tasks, seed)."""
    q: np.ndarray
    """(K, 2, F, C, 4) float32 optimal Q-values at t = 0 of the training tasks' moves."""
    optimum: np.ndarray
    """(E,) exact optimal value of each held-out task from its start."""


def _one_drone(delivery: DeliveryConfig | None) -> DeliveryConfig:
    return DeliveryConfig() if delivery is None else delivery.with_(n_agents=1)


def _targets_key(config: BenchConfig, delivery: DeliveryConfig) -> tuple:
    return (delivery, config.train_tasks, config.eval_tasks, config.seed)


def exact_targets(config: BenchConfig, delivery: DeliveryConfig | None = None) -> BenchTargets:
    """The exact Q* of ``config``'s training tasks and the optimum of its held-out ones (the
    costly part of a fit's setup; pass it to several ``fit_exact`` calls to solve it once)."""
    delivery = _one_drone(delivery)
    _, _, packets, dests = _tasks(delivery, config.train_tasks, config.seed)
    _, e_starts, e_packets, e_dests = _tasks(delivery, config.eval_tasks, config.seed + 10_000)
    q = SingleDroneModel.of(delivery).q_values(packets, dests).astype(np.float32)
    optimum = task_values(delivery, e_starts, e_packets, e_dests)
    q.flags.writeable = optimum.flags.writeable = False  # shared between fits
    return BenchTargets(key=_targets_key(config, delivery), q=q, optimum=optimum)


def visited_states(env: DeliveryEnv, policy, repeats: int = 4) -> np.ndarray:
    """(M, 2) ``(task, flat active state)`` pairs met by ``policy`` in ``repeats`` rollouts of
    every episode of ``env`` (one drone each) from its start; the flat state is
    ``(phase * (F + 1) + fuel) * C + cell``."""
    start = env.get_state()
    cfg = env.config
    pairs = []
    for _ in range(repeats):
        states = rollout(env, policy, record=True).states
        for state in states[:-1]:
            active = ~state["delivered"][:, 0] & (state["fuel"][:, 0] > 0)
            task = np.flatnonzero(active)
            phase = state["picked"][task, 0].astype(np.int64)
            flat = (phase * (cfg.f_max + 1) + state["fuel"][task, 0]) * cfg.grid.n_cells
            pairs.append(np.stack([task, flat + state["cell"][task, 0]], axis=1))
        start["rng"] = env.rng.bit_generator.state  # fresh slips next time, same tasks
        env.set_state(start)
    return np.concatenate(pairs)


def fit_exact(
    config: BenchConfig,
    delivery: DeliveryConfig | None = None,
    policy=None,
    progress=False,
    targets: BenchTargets | None = None,
) -> BenchResult:
    """Fit a fresh candidate network to the exact targets and score it along the way.

    ``policy`` (with ``states="policy"``): the policy whose visited states are the training
    states (anything ``dronelib.env.rollout`` flies, e.g. ``QPolicy`` of a learner).
    ``targets``: ``exact_targets(config, delivery)`` solved already (else solved here).
    """
    cfg = config
    delivery = _one_drone(delivery)
    if cfg.states == "policy" and policy is None:
        raise ValueError("states='policy' needs the policy whose states to fit on")
    g, f_max = delivery.grid, delivery.f_max
    n_cells, size = g.n_cells, (f_max + 1) * g.n_cells
    rng = np.random.default_rng(cfg.seed)
    env, _, packets, dests = _tasks(delivery, cfg.train_tasks, cfg.seed)
    _, e_starts, e_packets, e_dests = _tasks(delivery, cfg.eval_tasks, cfg.seed + 10_000)
    if targets is None:
        targets = exact_targets(cfg, delivery)
    if not isinstance(targets, BenchTargets) or targets.key != _targets_key(cfg, delivery):
        raise ValueError(
            "targets must be exact_targets(config, delivery) of this fit's delivery config, "
            "train_tasks, eval_tasks and seed"
        )
    q, optimum = targets.q, targets.optimum  # (K, 2, F, C, 4) and (E,)

    if cfg.states == "uniform":
        free = np.flatnonzero(~g.blocked.reshape(-1))
        pool = None
    else:
        flier = exact_policy(env) if cfg.states == "optimal" else policy
        pool = visited_states(env, flier)

    def draw(n: int) -> tuple[np.ndarray, ...]:
        if pool is None:
            task = rng.integers(0, cfg.train_tasks, n)
            phase = rng.integers(0, 2, n)
            fuel = rng.integers(1, f_max + 1, n)
            cell = free[rng.integers(0, len(free), n)]
        else:
            task, flat = pool[rng.integers(0, len(pool), n)].T
            phase, rest = np.divmod(flat, size)
            fuel, cell = np.divmod(rest, n_cells)
        return task, phase, fuel, cell

    def encode_states(task, phase, fuel, cell):
        state = drone_states(g.width, cell, fuel, packets[task], dests[task], phase == 1)
        return torch.from_numpy(encode(state, cfg.obs, g.width, g.height, f_max))

    obs_dim = obs_size(cfg.obs, g.width, g.height, f_max)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        net = QNetwork(obs_dim, N_ACTIONS, cfg.hidden)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    log: list[dict] = []
    fit_s = 0.0

    def score(step: int):
        net.eval()
        value = greedy_policy_values(net, delivery, e_starts, e_packets, e_dests, cfg.obs)
        net.train()
        log.append(
            {
                "gradient_steps": step,
                "wall_s": fit_s,
                "ratio_to_optimum": float(value.mean() / optimum.mean()),
                "regret_mean": float((optimum - value).mean()),
            }
        )

    for step in tqdm(range(cfg.gradient_steps), disable=not progress, desc="bench"):
        if step % cfg.eval_every == 0:
            score(step)
        t0 = time.perf_counter()
        task, phase, fuel, cell = draw(cfg.batch_size)
        target = torch.from_numpy(q[task, phase, fuel - 1, cell])  # (B, 4) moves
        out = net(encode_states(task, phase, fuel, cell))[:, 1:]  # a flying drone only moves
        if cfg.loss == "regression":
            loss = F.mse_loss(out, target)
        elif cfg.loss == "advantage":
            loss = F.mse_loss(out, target - target.max(dim=1, keepdim=True).values)
        else:
            loss = F.cross_entropy(out, target.argmax(dim=1))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        fit_s += time.perf_counter() - t0
    score(cfg.gradient_steps)
    net.eval()
    return BenchResult(cfg, net, log, fit_s)
