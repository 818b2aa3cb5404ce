"""Fixed task sets: the same random episodes, with the same random draws, for every policy
scored on them, next to their exact optimum."""

from __future__ import annotations

from dronelib.common.checks import check_int
from dronelib.common.stats import mean_ci95
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.rollout import Rollout, rollout
from dronelib.solve.exact import task_values
from dronelib.solve.table_policy import exact_policy


def _as_policy(policy, env: DeliveryEnv):
    """A policy object; a factory such as ``exact_policy`` is called with the env first."""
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
        self.config, self.seed = config, seed
        self.env = DeliveryEnv(config, check_int("n_tasks", n_tasks, 1), seed)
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
            self._optimal = self.rollout(exact_policy)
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
    factory called with the reset env, e.g. ``exact_policy``."""
    return TaskSet(config, n_tasks, seed).evaluate(policy)
