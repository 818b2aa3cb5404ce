"""The one rollout loop: run every episode of a batched env to its end under a policy.

Everything that flies a policy uses it: evaluation on fixed task sets, the GA's fitness (with
explicit drift draws), episode recording for figures and widgets, and DQN's greedy returns.

The env is any batched episodic simulator with

- ``batch_size`` and ``t`` ((B,) steps taken), ``horizon`` and ``gamma``;
- ``action_mask()``: (B, ..., A) bool, the allowed actions of each actor (a drone, or a joint
  agent);
- ``done()``: (B,) bool, the episode has terminated;
- ``step(actions, draws=None)`` returning ``reward, terminated, truncated, ...``;
- optionally ``outcome()``: named (B, ...) arrays to keep as they were at each episode's end
  (the delivery env's ``delivered`` and ``picked``), and ``get_state()`` for ``record``.

``DeliveryEnv``, ``RendezvousEnv`` and the training tasks of ``dronelib.learn.tasks`` are such
envs. A policy is any object with ``act(env) -> actions``.

Returns are ``sum_{t<T} gamma^t r_t`` from the start of each episode, the definition of the
exact values in ``dronelib.solve``, so a ratio to the optimum compares like with like.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dronelib.common.checks import check_gamma
from dronelib.env.delivery import DeliveryEnv
from dronelib.env.moves import NOOP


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
    steps: np.ndarray
    """(B,) steps until termination or truncation."""
    outcome: dict
    """The env's ``outcome()`` arrays at each episode's end (empty if it has none)."""
    states: list[dict] | None = None
    """With ``record``: ``env.get_state()`` before the first step and after every step."""
    rewards: np.ndarray | None = None
    """With ``record``: (steps, B) reward of each step, 0 once an episode has ended."""

    @property
    def delivered(self) -> np.ndarray:
        """(B, n) bool: drone delivered its packet (delivery env)."""
        return self.outcome["delivered"]

    @property
    def picked(self) -> np.ndarray:
        """(B, n) bool: drone picked its packet up (delivery env)."""
        return self.outcome["picked"]

    @property
    def success(self) -> np.ndarray:
        """(B,) bool: every drone delivered."""
        return self.delivered.all(axis=1)


def rollout(
    env,
    policy,
    gamma: float | None = None,
    *,
    noise: np.ndarray | None = None,
    streams=None,
    record: bool = False,
) -> Rollout:
    """Run every episode of ``env`` from its current state to its end under ``policy``.

    ``noise`` (T, S, ...) with ``streams`` (B,): episode b takes its drift draws from
    ``noise[t, streams[b]]`` at step t instead of the env's generator (common random numbers:
    the GA compares assignments on the same streams). ``record`` keeps every state and reward.
    """
    gamma = env.gamma if gamma is None else check_gamma(gamma)
    horizon = env.horizon
    if noise is not None:
        streams = np.asarray(streams, np.int64)
        if streams.shape != (env.batch_size,):
            raise ValueError(f"streams must have shape ({env.batch_size},), got {streams.shape}")
        if noise.shape[0] < horizon:
            raise ValueError(f"noise must cover the horizon: shape ({horizon}, streams, ...)")
    returns = np.zeros(env.batch_size)
    running = ~env.done() & (env.t < horizon)
    steps = env.t.copy()
    discount = gamma ** env.t.astype(np.float64)
    outcome = {k: v.copy() for k, v in env.outcome().items()} if hasattr(env, "outcome") else {}
    states = [env.get_state()] if record else None
    rewards = []
    while running.any():
        mask = env.action_mask()
        # The filler is each actor's first allowed action. An actor with one allowed action
        # (a drone that is done) takes it, and the actors of ended episodes take the filler:
        # the env steps every row, but nothing of an episode is counted after its end.
        filler = mask.argmax(axis=-1)
        keep = running.reshape(running.shape + (1,) * (filler.ndim - 1)) & (mask.sum(-1) > 1)
        actions = np.where(keep, policy.act(env), filler)
        if noise is None:
            reward, terminated, truncated = env.step(actions)[:3]
        else:
            draws = noise[np.minimum(env.t, horizon - 1), streams]
            reward, terminated, truncated = env.step(actions, draws=draws)[:3]
        returns += np.where(running, discount * reward, 0.0)
        discount *= gamma
        steps = np.where(running, env.t, steps)
        if outcome:
            now = env.outcome()
            for key, value in outcome.items():
                value[running] = now[key][running]
        if record:
            rewards.append(np.where(running, reward, 0.0))
            states.append(env.get_state())
        running &= ~(terminated | truncated)
    recorded = np.array(rewards).reshape(-1, env.batch_size) if record else None
    return Rollout(returns, steps, outcome, states, recorded)
