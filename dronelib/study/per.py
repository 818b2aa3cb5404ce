"""The experiments of notebook 03: prioritized replay on the rendezvous (Fig. 10) and DQN+PER on
single-drone 10x10 delivery (Fig. 12a), with the rules the notebook applies.

The rendezvous runs are ``dronelib.study.rendezvous.sweep_rendezvous`` (scored exactly, column
``exact_return``) and their curves and steps to 95% of the optimum
come from ``dronelib.study.curves``; this module adds:

- ``alpha_configs``: Fig. 10's runs of one setting of ``rendezvous.TUNING_SPACE``, one per
  alpha, and ``alpha_summary``: their steps to 95% of V* and the trend verdict.
- ``trend_verdict`` (from ``study.claims``, where the claim rules live): steps-to-threshold by
  alpha into a verdict on C3.
- ``train_single_agent``: DQN on one-drone delivery, scored during training by ``QPolicy`` on
  a fixed ``TaskSet`` against the exact optimum of those tasks; ``load_or_train_single_agent``
  keeps that run (network, log, training time) in a file and reads it back when the config,
  the problem and the evaluation tasks are the same.
- ``ratio_ci95``: a ratio of paired means with its bootstrap interval (the C5 rule's number).
- ``C5_SPACE``, ``d10_config``, ``SingleAgentRun`` / ``run_single_agent`` and
  ``load_or_tune_single_agent``: C5's tuning protocol over the knobs Fig. 12a leaves open, its
  trials run in worker processes and its record kept beside the models, so that ``make all``
  reuses it as it reuses the networks; ``pool_seeds``: the seeds' scores as C5's rule takes
  them.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronelib.common.stats import mean_ci95
from dronelib.env.delivery import DeliveryConfig
from dronelib.learn.curriculum import STUDY_DQN
from dronelib.learn.dqn import DQNConfig, TrainResult, train
from dronelib.learn.policy import (
    QPolicy,
    greedy_policy_values,
    load_or_train,
    network_hash,
    save_q_network,
)
from dronelib.learn.tasks import DeliveryTask
from dronelib.solve.taskset import TaskSet
from dronelib.study.claims import trend_verdict
from dronelib.study.curves import summarize_steps
from dronelib.study.rendezvous import RendezvousConfig, dqn_changes
from dronelib.study.tuning import TuningProtocol, check_knobs, load_or_tune, trial_scores

# ------------------------------------------------------------------------------ rendezvous
ALPHAS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
"""The PER exponents of Fig. 10."""


def alpha_configs(settings: dict, alphas, total_env_steps: int, eval_every: int) -> list:
    """Fig. 10's runs of one setting of ``rendezvous.TUNING_SPACE``: one ``RendezvousConfig``
    per alpha, in order. Every run uses the prioritized buffer (alpha 0, every priority 1, is
    uniform replay through the same code path) with beta annealed from 0.4 to 1; 32 episodes
    stepped together, one hidden layer of 64, double DQN, scored exactly every ``eval_every``
    env steps."""
    base = RendezvousConfig().with_(
        dqn=dict(
            total_env_steps=total_env_steps,
            num_envs=32,
            hidden=(64,),
            lr=1e-3,
            learning_starts=500,
            double_dqn=True,
            prioritized=True,
            per_beta0=0.4,
            eval_every=eval_every,
            eval_episodes=0,  # scored exactly instead (exact_return)
            **dqn_changes(settings),
        )
    )
    return [base.with_(dqn={"per_alpha": float(alpha)}) for alpha in alphas]


def alpha_summary(rows: list[dict], alphas) -> dict:
    """A Fig. 10 sweep's numbers (config ``i`` is ``alphas[i]``): ``logs`` by alpha, ``v_star``
    (mean V* over the starts), ``threshold`` (95% of it), ``steps`` (``summarize_steps`` of
    ``exact_return``), ``budget`` (Bellman updates of a run) and ``trend``
    (``trend_verdict`` on the Bellman updates, not reached = budget)."""
    failed = [r["error"] for r in rows if r["status"] != "ok"]
    if failed:
        raise RuntimeError(f"a PER run failed:\n{failed[0]}")
    logs = {a: [r["log"] for r in rows if r["config_index"] == i] for i, a in enumerate(alphas)}
    v_star = rows[0]["optimum"]
    steps = summarize_steps(logs, 0.95 * v_star, "exact_return")
    budget = logs[alphas[0]][0][-1]["bellman_updates"]
    return {
        "logs": logs,
        "v_star": v_star,
        "threshold": 0.95 * v_star,
        "steps": steps,
        "budget": budget,
        "trend": trend_verdict(steps, "bellman_updates", budget=budget),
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


def load_or_train_single_agent(
    config: DQNConfig,
    delivery: DeliveryConfig,
    eval_tasks: TaskSet,
    path,
    obs: str = "onehot",
    progress: bool = False,
) -> tuple[TrainResult, bool]:
    """``(train_single_agent(...), False)``, saved to ``path`` with its log and training time;
    or ``(the saved run, True)`` when ``path`` holds a run of this very config, problem,
    observation and evaluation tasks (``learn.policy.load_or_train``: a readable file of another
    run of this learner is retrained and replaced, logged; a corrupt one, or one of another
    learner, PPO's, stops with ``CorruptFileError`` naming it and is left as it is)."""
    tasks = [eval_tasks.n_tasks, eval_tasks.seed]

    def train():
        return train_single_agent(config, delivery, eval_tasks, obs=obs, progress=progress)

    def save(path, result: TrainResult):
        save_q_network(
            path,
            result.q_network,
            delivery,
            config,
            obs,
            config_hash=wanted,
            eval_tasks=tasks,
            log=result.log,
            train_wall_s=result.wall_s,
        )

    def read(net, meta) -> TrainResult:
        return TrainResult(config, meta["log"], net, float(meta["train_wall_s"]))

    wanted = network_hash(config, delivery, obs=obs, eval_tasks=tasks)
    what, keys = "single-agent DQN file", ("log", "train_wall_s")
    return load_or_train(path, wanted, "DQN", what, train, save, read, keys)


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


# ------------------------------------------------------------------ C5: tuned and seeded
C5_SPACE = {"lr": (5e-4, 1.5e-3), "target_update_every": (1000, 250)}
"""The knobs of Fig. 12a's DQN+PER that the tuning protocol tries (the paper gives none): Adam's
learning rate and the gradient steps between target updates. The first value of each is
notebook 03's former hand-set choice (``C5_HAND_SET``). The replay ratio stays fixed: it sets
the training time, which the budget holds the same for every trial."""

C5_HAND_SET = {k: v[0] for k, v in C5_SPACE.items()}
"""Notebook 03's former C5 settings, set by hand."""


def d10_config(settings: dict, total_env_steps: int, eval_every: int) -> DQNConfig:
    """Fig. 12a's DQN+PER on one 10x10 drone: the study's 10x10 learner
    (``learn.curriculum.STUDY_DQN``: hidden (256, 256), batch 256, PER alpha 0.6 with beta from
    0.4, double DQN, one-step targets, 256 episodes stepped together, one gradient step per 64
    env steps, epsilon 1 -> 0.05 over 30% of the run) with one setting of ``C5_SPACE``, scored
    by the caller's evaluation (no default episodes). Seed 0; runs replace it."""
    check_knobs(settings, C5_SPACE)
    return dataclasses.replace(
        STUDY_DQN,
        total_env_steps=total_env_steps,
        eval_every=eval_every,
        eval_episodes=0,
        **settings,
    )


def model_name(settings: dict, seed: int) -> str:
    """The file name of one reported C5 run under ``models/``."""
    parts = "_".join(
        f"{k}{v:g}" if isinstance(v, float) else f"{k}{v}" for k, v in settings.items()
    )
    return f"03_per_c5_{parts}_seed{int(seed)}.pt"


@dataclass(frozen=True)
class SingleAgentRun:
    """One C5 run for ``study.sweeps.run_sweep``: ``dqn`` on one drone (its seed replaced by
    the sweep's), scored exactly on ``n_tasks`` tasks drawn with ``tasks_seed``."""

    dqn: DQNConfig
    delivery: DeliveryConfig
    n_tasks: int
    tasks_seed: int
    models_dir: str | None = None
    """Where the run is kept and read back (``load_or_train_single_agent``, file
    ``model_name``); None: trained and not kept (a tuning trial)."""
    settings: dict | None = None
    """The ``C5_SPACE`` setting of ``dqn`` (names its file)."""


def run_single_agent(run: SingleAgentRun, seed: int) -> dict:
    """Train (or load) ``run`` with ``seed`` and score its greedy policy on its tasks: exactly
    (``values``, per task; ``exact_ratio``: their mean over the mean optimum) and by one
    rollout per task (``rollout``: return mean and interval, success rates). Also the ``log``,
    ``wall_s`` (training), ``loaded`` and the final counters."""
    config = dataclasses.replace(run.dqn, seed=int(seed))
    tasks = TaskSet(run.delivery, n_tasks=run.n_tasks, seed=run.tasks_seed)
    if run.models_dir is None:
        result, loaded = train_single_agent(config, run.delivery, tasks), False
    else:
        path = Path(run.models_dir) / model_name(run.settings or {}, seed)
        result, loaded = load_or_train_single_agent(config, run.delivery, tasks, path)
    env0 = tasks.reset()
    values = greedy_policy_values(
        result.q_network,
        run.delivery,
        env0.cell[:, 0],
        env0.task_packet[:, 0],
        env0.task_dest[:, 0],
    )
    rollout = tasks.evaluate(QPolicy(result.q_network, run.delivery))
    last = result.log[-1]
    return {
        "values": np.asarray(values, np.float64).tolist(),
        "optimum": np.asarray(tasks.values, np.float64).tolist(),
        "exact_ratio": float(np.mean(values) / tasks.values.mean()),
        "optimum_mean": float(tasks.values.mean()),
        "rollout": {
            k: rollout[k]
            for k in ("return_mean", "return_ci95", "success_rate", "optimal_success_rate")
        },
        "log": result.log,
        "wall_s": float(result.wall_s),
        "loaded": bool(loaded),
        "env_steps": int(last["env_steps"]),
        "bellman_updates": int(last["bellman_updates"]),
    }


def load_or_tune_single_agent(protocol: TuningProtocol, make_run, path, run_sweep_fn):
    """``(record, loaded)``: C5's tuning record through ``tuning.load_or_tune`` at ``path``:
    ``run_sweep_fn(runs, tuning_seeds, run_single_agent)``'s rows scored by ``exact_ratio``,
    unless ``path`` holds the record of this very protocol and these trial runs.
    ``make_run(settings)`` gives a trial's ``SingleAgentRun``."""
    trials = protocol.trials()
    runs = [make_run(settings) for settings in trials]
    described = {
        "runs": [
            {"dqn": dataclasses.asdict(r.dqn), "n_tasks": r.n_tasks, "tasks": r.tasks_seed}
            for r in runs
        ],
        "delivery": {
            f.name: getattr(runs[0].delivery, f.name)
            for f in dataclasses.fields(runs[0].delivery)
            if f.init
        },
    }

    def tune():
        rows = run_sweep_fn(runs, list(protocol.tuning_seeds), run_single_agent)
        n = len(protocol.tuning_seeds)
        return protocol.record(
            trial_scores(rows, len(trials), n, lambda r: r["exact_ratio"], protocol.claim)
        )

    return load_or_tune(protocol, described, path, tune)


def pool_seeds(per_seed: list[dict]) -> dict:
    """C5's numbers over the reported seeds (``run_single_agent`` rows): ``value``, ``ratio``
    and ``rollout_return`` as (mean, lo, hi), a t-interval over seeds with two or more (the
    seeds, not the tasks, are what varies most), and with one seed the intervals over its tasks
    (``ratio`` by ``ratio_ci95``); the success rates, Bellman updates and training seconds
    (means over seeds)."""
    values = np.array([r["values"] for r in per_seed], np.float64)  # (seeds, tasks)
    optimum = per_seed[0]["optimum_mean"]
    if len(per_seed) == 1:
        only = per_seed[0]
        value = mean_ci95(values[0])
        rollout = (only["rollout"]["return_mean"], *only["rollout"]["return_ci95"])
        ratio = ratio_ci95(values[0], only["optimum"])
    else:
        value = mean_ci95(values.mean(axis=1))
        ratio = mean_ci95([r["exact_ratio"] for r in per_seed])
        rollout = mean_ci95([r["rollout"]["return_mean"] for r in per_seed])
    return {
        "value": [float(v) for v in value],
        "ratio": [float(v) for v in ratio],
        "rollout_return": [float(v) for v in rollout],
        "success_rate": float(np.mean([r["rollout"]["success_rate"] for r in per_seed])),
        "optimal_success_rate": float(per_seed[0]["rollout"]["optimal_success_rate"]),
        "optimum_mean": float(optimum),
        "bellman_updates": float(np.mean([r["bellman_updates"] for r in per_seed])),
        "train_wall_s": float(np.mean([r["wall_s"] for r in per_seed])),
        "n_seeds": len(per_seed),
    }
