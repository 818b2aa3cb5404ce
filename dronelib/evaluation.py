"""Rolling out policies on the batched delivery env: discounted returns and success rates.

A policy is any object with ``act(env) -> (B, n) actions``. Returns use the same definition as
the exact values in ``dronelib.exact``: ``sum_{t<T} gamma^t r_t`` from the start state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .delivery import DeliveryEnv
from .moves import NOOP, UP


class RandomPolicy:
    """Uniformly random allowed actions (a move while active, else do-nothing)."""

    def __init__(self, seed=None):
        self.rng = np.random.default_rng(seed)

    def act(self, env: DeliveryEnv) -> np.ndarray:
        moves = self.rng.integers(1, 5, size=env.cell.shape)
        return np.where(env.active(), moves, NOOP)


@dataclass
class Rollout:
    """Per-episode outcome of ``rollout``."""

    returns: np.ndarray
    """(B,) discounted return."""
    delivered: np.ndarray
    """(B, n) bool: drone delivered its packet."""
    picked: np.ndarray
    """(B, n) bool: drone picked its packet up."""
    steps: np.ndarray
    """(B,) steps until termination or truncation."""

    @property
    def success(self) -> np.ndarray:
        """(B,) bool: every drone delivered."""
        return self.delivered.all(axis=1)


def rollout(env: DeliveryEnv, policy, gamma: float | None = None) -> Rollout:
    """Run every episode of ``env`` from its current state to its end under ``policy``."""
    gamma = env.config.gamma if gamma is None else gamma
    returns = np.zeros(env.batch_size)
    running = ~env.done() & (env.t < env.config.horizon)
    steps = env.t.copy()
    discount = gamma ** env.t.astype(np.float64)
    delivered, picked = env.delivered.copy(), env.picked.copy()
    while running.any():
        # Ended episodes are stepped too (the env steps every row): their still-active drones
        # get a legal filler move (up), and nothing of theirs is recorded after their end.
        actions = np.where(running[:, None], policy.act(env), UP)
        actions = np.where(env.active(), actions, NOOP)
        reward, terminated, truncated, _ = env.step(actions)
        returns += np.where(running, discount * reward, 0.0)
        discount *= gamma
        steps = np.where(running, env.t, steps)
        delivered[running], picked[running] = env.delivered[running], env.picked[running]
        running &= ~(terminated | truncated)
    return Rollout(returns, delivered, picked, steps)
