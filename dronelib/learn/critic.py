"""A critic of a frozen greedy drone policy: ``V^pi(s)`` as a network of one drone's observation.

An assignment planner without a model needs what each (drone, packet) pair is worth under the
policy that will fly it. A policy network's outputs do not say: an actor's logits rank the
moves, and their level is free (a constant added to all five changes no probability). PPO's own
critic is a value, but of the *sampling* policy it trained with (random moves, an entropy
bonus), not of the greedy policy that flies the study's drones. So the critic here is fitted
after training, to the frozen greedy actor:

- **targets**: the greedy policy's exact values at t = 0, ``V^pi``, by backward induction over
  its greedy table (``learn.policy.greedy_table``, ``SingleDroneModel.evaluate``), on
  ``CriticConfig.train_tasks`` tasks drawn with ``CriticConfig.seed``;
- **states**: half of each batch at the start states an assignment reads (a drone on any free
  cell with full fuel, before pickup), half uniform over (phase, fuel >= 1, free cell), which a
  dispatcher reads mid-operation (a drone with the fuel it has left);
- **loss**: squared error; Adam at a constant learning rate.

``critic_tracking`` scores a critic (or any value estimate of start states) against the
policy's exact values on held-out tasks: their correlation and RMSE. ``state_values`` is the
batched forward pass that ``assign.values.critic_value_matrix`` and the dispatchers read.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from dronelib.common.checks import check_hidden, check_int, check_positive, check_type
from dronelib.env.delivery import DeliveryConfig, single_drone_tasks
from dronelib.env.encoders import check_obs, drone_states, encode, obs_size
from dronelib.learn.dqn import QNetwork
from dronelib.learn.policy import greedy_policy_values, greedy_table, outputs_of_states
from dronelib.solve.single_drone import SingleDroneModel

TRACKING_SEED_OFFSET = 10_000
"""Held-out tasks of ``critic_tracking`` are drawn with ``seed + TRACKING_SEED_OFFSET``."""


@dataclass(frozen=True)
class CriticConfig:
    """One fit of a greedy policy's critic (module docstring)."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the critic ``QNetwork`` (one output: the value)."""
    train_tasks: int = 2_000
    """Tasks whose exact ``V^pi`` tables are the training set."""
    gradient_steps: int = 10_000
    """Adam steps."""
    batch_size: int = 1_024
    """States per step (half start states, half uniform)."""
    lr: float = 1e-3
    """Adam learning rate (constant)."""
    eval_tasks: int = 1_000
    """Held-out tasks the fit is tracked on along the way (``critic_tracking``)."""
    eval_every: int = 2_500
    """Gradient steps between tracking scores."""
    seed: int = 0
    """Seeds the training tasks, the states drawn and the network's init."""

    def __post_init__(self):
        for name in ("train_tasks", "gradient_steps", "batch_size", "eval_tasks", "eval_every"):
            check_int(name, getattr(self, name), 1)
        check_int("seed", self.seed, 0)
        check_positive("lr", self.lr)
        object.__setattr__(self, "hidden", check_hidden("hidden", self.hidden))


@dataclass
class CriticResult:
    config: CriticConfig
    critic: nn.Module
    log: list[dict]
    """Rows: ``gradient_steps``, ``wall_s`` (fitting only), ``loss`` (the last batch's; None
    before any) and ``critic_tracking``'s ``corr`` and ``rmse`` on the held-out tasks."""
    wall_s: float


def _one_drone(delivery: DeliveryConfig) -> DeliveryConfig:
    check_type("delivery", delivery, DeliveryConfig)
    return delivery.with_(n_agents=1)


def policy_values(actor: nn.Module, delivery: DeliveryConfig, packets, dests, obs: str):
    """(K, 2, F + 1, C) exact ``V^pi`` at t = 0 of ``actor``'s greedy policy on K tasks."""
    delivery = _one_drone(delivery)
    table = greedy_table(actor, delivery, packets, dests, obs)
    return SingleDroneModel.of(delivery).evaluate(packets, dests, table).values


def state_values(
    critic: nn.Module, delivery: DeliveryConfig, obs: str, states: np.ndarray, chunk=32_768
) -> np.ndarray:
    """(K,) float64 critic values of (K, 7) single-drone states (``env.encoders.drone_states``),
    ``chunk`` states a forward pass (a ``QNetwork`` on a one-hot code reads the hot slots)."""
    g = delivery.grid
    shape = (g.width, g.height, delivery.f_max)
    out = np.empty(len(states), np.float64)
    for lo in range(0, len(states), chunk):
        part = states[lo : lo + chunk]
        v = outputs_of_states(critic, obs, shape, part)
        if v.ndim != 2 or v.shape[1] != 1:
            raise ValueError(
                f"the critic must map one drone's observation to 1 value, got output shape "
                f"{tuple(v.shape)}"
            )
        out[lo : lo + len(part)] = v[:, 0]
    return out


def start_states(delivery: DeliveryConfig, starts, packets, dests, fuel=None) -> np.ndarray:
    """(K, 7) states of K drones about to fly their tasks (before pickup), with full fuel
    unless ``fuel`` says otherwise."""
    fuel = delivery.f_max if fuel is None else fuel
    return drone_states(delivery.grid.width, starts, fuel, packets, dests, False)


def critic_tracking(estimate, exact) -> dict:
    """How well value estimates follow the exact values: Pearson ``corr`` and ``rmse``."""
    estimate, exact = np.asarray(estimate, np.float64), np.asarray(exact, np.float64)
    corr = float(np.corrcoef(estimate, exact)[0, 1]) if exact.std() > 0 else float("nan")
    return {"corr": corr, "rmse": float(np.sqrt(np.mean((estimate - exact) ** 2)))}


def tracking_report(
    actor: nn.Module,
    critic: nn.Module,
    delivery: DeliveryConfig,
    obs: str,
    n_tasks: int = 1_000,
    seed: int = TRACKING_SEED_OFFSET,
) -> dict:
    """How well ``critic`` tracks ``actor``'s greedy policy on ``n_tasks`` tasks of
    ``DeliveryEnv(delivery, n_tasks, seed)``, each from its start with full fuel:
    ``critic_tracking`` of the critic's values against the policy's exact ones (``critic``), and
    the same for the actor's largest allowed logit (``logits``: what reading a policy network as
    a value function gives). Also ``n_tasks`` and ``exact_mean``."""
    delivery = _one_drone(delivery)
    tasks = single_drone_tasks(delivery, check_int("n_tasks", n_tasks, 2), seed)
    states = start_states(delivery, *tasks)
    exact = greedy_policy_values(actor, delivery, *tasks, obs)
    g = delivery.grid
    with torch.inference_mode():
        x = torch.from_numpy(encode(states, obs, g.width, g.height, delivery.f_max))
        logits = actor(x)[:, 1:].max(dim=1).values.double().numpy()  # a flying drone only moves
    return {
        "n_tasks": n_tasks,
        "exact_mean": float(exact.mean()),
        "critic": critic_tracking(state_values(critic, delivery, obs, states), exact),
        "logits": critic_tracking(logits, exact),
    }


def fit_critic(
    actor: nn.Module,
    delivery: DeliveryConfig,
    obs: str,
    config: CriticConfig | None = None,
    progress: bool = False,
) -> CriticResult:
    """Fit a fresh critic to ``actor``'s greedy policy (module docstring); tracked on held-out
    tasks every ``eval_every`` steps."""
    cfg = CriticConfig() if config is None else check_type("config", config, CriticConfig)
    delivery = _one_drone(delivery)
    obs = check_obs(obs)
    g, f_max = delivery.grid, delivery.f_max
    rng = np.random.default_rng(cfg.seed)
    _, packets, dests = single_drone_tasks(delivery, cfg.train_tasks, cfg.seed)
    values = policy_values(actor, delivery, packets, dests, obs).astype(np.float32)
    held_out = single_drone_tasks(delivery, cfg.eval_tasks, cfg.seed + TRACKING_SEED_OFFSET)
    e_states = start_states(delivery, *held_out)
    e_exact = greedy_policy_values(actor, delivery, *held_out, obs)
    free = np.flatnonzero(~g.blocked.reshape(-1))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        critic = QNetwork(obs_size(obs, g.width, g.height, f_max), 1, cfg.hidden)
    optimizer = torch.optim.Adam(critic.parameters(), lr=cfg.lr)
    log: list[dict] = []
    fit_s, loss = 0.0, None

    def track(step: int):
        critic.eval()
        row = critic_tracking(state_values(critic, delivery, obs, e_states), e_exact)
        critic.train()
        log.append({"gradient_steps": step, "wall_s": fit_s, "loss": loss, **row})

    half = cfg.batch_size // 2
    for step in tqdm(range(cfg.gradient_steps), disable=not progress, desc="critic"):
        if step % cfg.eval_every == 0:
            track(step)
        t0 = time.perf_counter()
        n = cfg.batch_size
        task = rng.integers(0, cfg.train_tasks, n)
        cell = free[rng.integers(0, len(free), n)]
        phase = rng.integers(0, 2, n)
        fuel = rng.integers(1, f_max + 1, n)
        phase[:half], fuel[:half] = 0, f_max  # the start states an assignment reads
        state = drone_states(g.width, cell, fuel, packets[task], dests[task], phase == 1)
        x = torch.from_numpy(encode(state, obs, g.width, g.height, f_max))
        target = torch.from_numpy(values[task, phase, fuel, cell])
        batch_loss = F.mse_loss(critic(x)[:, 0], target)
        optimizer.zero_grad(set_to_none=True)
        batch_loss.backward()
        optimizer.step()
        loss = float(batch_loss.detach())
        fit_s += time.perf_counter() - t0
    track(cfg.gradient_steps)
    critic.eval()
    return CriticResult(cfg, critic, log, fit_s)
