"""The experiments of notebook 03: prioritized replay on the rendezvous (Fig. 10) and DQN+PER on
single-drone 10x10 delivery (Fig. 12a), with the aggregation the notebook shows.

- ``run_rendezvous_dqn(config, seed)``: one DQN run on the 2-agent 5x5 rendezvous, scored on a
  fixed set of start states shared by every run; top level, so ``dronelib.sweeps.run_sweep``
  can send it to worker processes.
- ``curve_band``: mean curve and 95% band over seeds on a common x grid.
- ``steps_to_threshold`` / ``summarize_steps``: the first logged point where a curve reaches a
  threshold (95% of the exact optimum in the notebook), per run and per config over seeds.
- ``trend_verdict``: the rule that turns steps-to-threshold by alpha into a verdict on C3.
- ``train_single_agent``: DQN on one-drone delivery, scored during training by ``QPolicy`` on
  a fixed ``TaskSet`` against the exact optimum of those tasks.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy import stats

from dronelib.common.stats import mean_ci95
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.tabular import Rendezvous
from dronelib.learn.dqn import DQNConfig, TrainResult, greedy_returns, train
from dronelib.learn.policy import QPolicy
from dronelib.learn.tasks import DeliveryTask, RendezvousTask
from dronelib.solve.taskset import TaskSet
from dronelib.solve.value_iteration import value_iteration

RENDEZVOUS_EVAL_SEED = 1_000_003
"""Seed of the rendezvous evaluation starts (the same for every run, alpha and seed)."""
RUN_KEYS = ("eval_tasks", "eval_seed", "n_agents")
"""Keys of a ``run_rendezvous_dqn`` config that are not DQNConfig fields."""


# ---------------------------------------------------------------------------- rendezvous
@functools.cache
def _rendezvous_values(n_agents: int) -> np.ndarray:
    return value_iteration(Rendezvous(n_agents=n_agents).table())[0]


def rendezvous_eval_task(n_tasks: int, seed: int = RENDEZVOUS_EVAL_SEED, n_agents: int = 2):
    """A fresh evaluation task: the same starts (and slip draws) for the same arguments."""
    return RendezvousTask(Rendezvous(n_agents=n_agents), batch_size=n_tasks, seed=seed)


def rendezvous_optimum(n_tasks: int, seed: int = RENDEZVOUS_EVAL_SEED, n_agents: int = 2):
    """Mean exact optimal value V* over the start states of ``rendezvous_eval_task``."""
    task = rendezvous_eval_task(n_tasks, seed, n_agents)
    return float(_rendezvous_values(n_agents)[task.joint_states()].mean())


def run_rendezvous_dqn(config: dict, seed: int) -> dict:
    """Train one DQN on the n-agent (default 2) 5x5 rendezvous and return its learning curve.

    ``config``: DQNConfig fields (``seed`` is the argument's), plus optionally ``eval_tasks``
    (default 1000) and ``eval_seed`` (default ``RENDEZVOUS_EVAL_SEED``) of the fixed evaluation
    starts, and ``n_agents`` (default 2). Each log row gets ``greedy_return``: the mean
    discounted return of greedy rollouts from those starts. Returns ``log`` (the rows),
    ``optimum`` (mean V* over the same starts) and ``wall_s``.
    """
    config = dict(config)
    n_tasks = int(config.pop("eval_tasks", 1000))
    eval_seed = int(config.pop("eval_seed", RENDEZVOUS_EVAL_SEED))
    n_agents = int(config.pop("n_agents", 2))
    config.pop("seed", None)
    cfg = DQNConfig(**config, seed=int(seed))
    problem = Rendezvous(n_agents=n_agents)

    def eval_fn(q_network):
        task = rendezvous_eval_task(n_tasks, eval_seed, n_agents)
        return {"greedy_return": float(greedy_returns(q_network, task, cfg.gamma).mean())}

    result = train(cfg, functools.partial(RendezvousTask, problem), eval_fn=eval_fn, progress=False)
    return {
        "log": result.log,
        "optimum": rendezvous_optimum(n_tasks, eval_seed, n_agents),
        "wall_s": result.wall_s,
    }


# --------------------------------------------------------------------------- aggregation
def curve_band(logs: list[list[dict]], x: str, y: str, grid=None) -> dict:
    """Mean of ``y`` over runs, with its 95% t-interval, on a common grid of ``x``.

    Each run's curve is interpolated linearly onto ``grid`` (default: the x values of the
    first run, clipped to the range every run covers). Returns ``x``, ``mean``, ``lo``, ``hi``
    (arrays) and ``n`` (runs).
    """
    if not logs:
        raise ValueError("curve_band needs at least one run")
    xs = [np.array([row[x] for row in log], np.float64) for log in logs]
    ys = [np.array([row[y] for row in log], np.float64) for log in logs]
    if grid is None:
        lo, hi = max(v[0] for v in xs), min(v[-1] for v in xs)
        grid = xs[0][(xs[0] >= lo) & (xs[0] <= hi)]
    grid = np.asarray(grid, np.float64)
    values = np.stack([np.interp(grid, xv, yv) for xv, yv in zip(xs, ys, strict=True)])
    mean = values.mean(axis=0)
    n = len(logs)
    if n > 1:
        half = stats.t.ppf(0.975, n - 1) * values.std(axis=0, ddof=1) / math.sqrt(n)
    else:
        half = np.zeros_like(mean)
    return {"x": grid, "mean": mean, "lo": mean - half, "hi": mean + half, "n": n}


def steps_to_threshold(
    log: list[dict], threshold: float, y: str = "greedy_return", keys=("env_steps",)
) -> dict | None:
    """The ``keys`` counters of the first log row whose ``y`` is >= ``threshold``; None if none."""
    for row in log:
        value = row.get(y)
        if value is not None and np.isfinite(value) and value >= threshold:
            return {k: row[k] for k in keys}
    return None


def _stats(values: list) -> dict:
    reached = [v for v in values if v is not None]
    out = {"values": values, "n_reached": len(reached), "n_seeds": len(values)}
    if reached:
        mean, lo, hi = mean_ci95(reached)
        out.update(mean=mean, ci95=[lo, hi])
    else:
        out.update(mean=None, ci95=None)
    return out


def summarize_steps(
    logs_by_key: dict, threshold, y: str = "greedy_return", keys=("env_steps", "bellman_updates")
) -> dict:
    """Per config key (e.g. alpha): for each counter in ``keys``, the per-seed steps to
    ``threshold`` (None where a run never reached it), their mean and 95% interval over the
    runs that reached it, ``n_reached`` and ``n_seeds``. ``threshold`` is a number or a dict
    of numbers by config key."""
    out = {}
    for key, logs in logs_by_key.items():
        level = threshold[key] if isinstance(threshold, dict) else threshold
        hits = [steps_to_threshold(log, level, y, keys) for log in logs]
        out[key] = {k: _stats([None if h is None else h[k] for h in hits]) for k in keys}
    return out


def trend_verdict(summary: dict, counter: str, budget: float) -> dict:
    """The C3 rule: does the number of steps to the threshold fall as alpha goes 0 -> 1?

    Runs that never reach the threshold count as ``budget`` (a lower bound on their true
    steps). Two tests on the per-seed steps of ``summary[alpha][counter]``:

    - slope: the least-squares slope of steps against alpha, with its 95% t-interval;
    - ends: the 95% interval of alpha = 1 lies entirely below that of alpha = 0 (the last and
      first keys of ``summary``).

    ``reproduced`` when both hold (slope < 0 beyond its interval, and the ends separated);
    ``partly`` when one of them holds, or when some alpha > 0 is separated below alpha = 0;
    ``not reproduced`` otherwise. Returns the verdict and the numbers behind it.
    """
    alphas = list(summary)
    filled = {
        a: [budget if v is None else float(v) for v in summary[a][counter]["values"]]
        for a in alphas
    }
    xs = np.concatenate([[float(a)] * len(filled[a]) for a in alphas])
    ys = np.concatenate([filled[a] for a in alphas])
    if np.ptp(ys) == 0:  # every run the same (e.g. none reached): no trend, no spread
        slope, slope_ci = 0.0, [0.0, 0.0]
    else:
        fit = stats.linregress(xs, ys)
        half = stats.t.ppf(0.975, len(xs) - 2) * fit.stderr
        slope, slope_ci = float(fit.slope), [fit.slope - half, fit.slope + half]
    ci = {a: mean_ci95(filled[a]) for a in alphas}  # (mean, lo, hi), censored as the budget
    first, last = alphas[0], alphas[-1]
    ends = ci[last][2] < ci[first][1]
    slope_down = slope_ci[1] < 0
    some_faster = [a for a in alphas[1:] if ci[a][2] < ci[first][1]]
    if slope_down and ends:
        verdict = "reproduced"
    elif slope_down or ends or some_faster:
        verdict = "partly"
    else:
        verdict = "not reproduced"
    return {
        "verdict": verdict,
        "slope": slope,
        "slope_ci95": slope_ci,
        "ends_separated": bool(ends),
        "faster_than_uniform": some_faster,
        "mean_censored": {a: ci[a][0] for a in alphas},
        "ci95_censored": {a: [ci[a][1], ci[a][2]] for a in alphas},
        "ratio_last_first": ci[last][0] / ci[first][0],
    }


# ------------------------------------------------------------------- single-drone delivery
def train_single_agent(
    config: DQNConfig,
    delivery: DeliveryConfig,
    eval_tasks: TaskSet,
    obs: str = "onehot",
    progress: bool = False,
    log_dir=None,
) -> TrainResult:
    """DQN on one-drone delivery; every log row scores the greedy ``QPolicy`` on ``eval_tasks``
    (``return_mean``, ``ratio_to_optimum``, ``success_rate`` against their exact optimum)."""
    if delivery.n_agents != 1:
        raise ValueError(f"train_single_agent trains one drone, got n_agents={delivery.n_agents}")

    def eval_fn(q_network):
        scores = eval_tasks.evaluate(QPolicy(q_network, delivery, obs), optimal=False)
        return {k: scores[k] for k in ("return_mean", "ratio_to_optimum", "success_rate")}

    make_task = functools.partial(DeliveryTask, delivery, obs=obs)
    return train(config, make_task, eval_fn=eval_fn, log_dir=log_dir, progress=progress)


def ratio_ci95(values, optimum, n_boot: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """``mean(values) / mean(optimum)`` over paired tasks, with a 95% percentile bootstrap
    interval (tasks resampled with their pairs; seeded, so the interval is reproducible)."""
    values, optimum = np.asarray(values, np.float64), np.asarray(optimum, np.float64)
    if values.shape != optimum.shape or values.ndim != 1 or values.size == 0:
        raise ValueError("values and optimum must be 1-D arrays of the same, non-zero length")
    ratio = float(values.mean() / optimum.mean())
    idx = np.random.default_rng(seed).integers(0, values.size, size=(n_boot, values.size))
    boot = values[idx].mean(axis=1) / optimum[idx].mean(axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return ratio, float(lo), float(hi)
