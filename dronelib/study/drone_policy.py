"""The study's drone policy: PPO runs scored exactly, the exact report of any greedy network,
and the upper-bound bench as a sweep.

``study_policy(profile, out_dir)`` is the study's drone policy (PPO seed 0 of
``profiles.ppo_config``), read from ``models/ppo_seed0.pt`` when the file holds that very run,
trained and saved there otherwise; notebooks 05 and 06 both use it. ``load_or_train_ppo(config,
path, scorer)`` is the same for any PPO run: ``make all`` reuses committed networks, and a
corrupt file stops the run (``dronelib.common.io.CorruptFileError``) instead of being replaced.
Every PPO log row carries the exact scores of ``dronelib.learn.diagnostics.exact_scorer``.

``policy_report(network, delivery, n_tasks, seed)`` scores a network's greedy policy exactly on
fixed random tasks: its ratio to the optimum, mean per-task regret, normalized score against the
uniformly random policy, exact success probability, and the regret diagnostics of
``dronelib.solve.analysis.regret_report`` (by phase, task kind and failure mode).

``run_bench`` fits one upper-bound bench config (``learn.bench``) in a sweep; ``bench_runs``
keeps notebook 05's fits, with their logs, under ``models/`` by the same rule as the networks.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from dronelib.common.stats import mean_ci95
from dronelib.env.delivery import DeliveryConfig, single_drone_tasks
from dronelib.learn.bench import BenchConfig, BenchTargets, exact_targets, fit_exact
from dronelib.learn.critic import (
    TRACKING_SEED_OFFSET,
    CriticConfig,
    fit_critic,
    tracking_report,
)
from dronelib.learn.curriculum import EVAL_SEED
from dronelib.learn.diagnostics import exact_scorer
from dronelib.learn.policy import (
    greedy_table,
    load_critic,
    load_or_train,
    load_q_network,
    network_hash,
    save_q_network,
)
from dronelib.learn.ppo import PPOConfig, train_ppo
from dronelib.solve.analysis import regret_report, score_summary
from dronelib.solve.single_drone import SingleDroneModel
from dronelib.study.profiles import bench_configs, critic_config, ppo_config, sizes

FORMAT = "dronelib.ppo/1"
CRITIC_FORMAT = "dronelib.critic/1"


@dataclass
class PPORun:
    """A PPO run as the study uses it: the greedy actor, its log and training wall time."""

    config: PPOConfig
    actor: torch.nn.Module
    log: list[dict]
    wall_s: float
    loaded: bool
    critic: torch.nn.Module | None = None
    """PPO's own critic (the value of its sampling policy), None in a file saved without it."""


def load_or_train_ppo(
    config: PPOConfig, path, delivery: DeliveryConfig | None = None, scorer=None, progress=False
) -> PPORun:
    """The actor (and critic) saved in ``path`` when its stored hash is this run's; else train
    and save (``learn.policy.load_or_train``). A file of another learner (a DQN's) stops with
    ``CorruptFileError`` and is left as it is."""
    delivery = DeliveryConfig() if delivery is None else delivery.with_(n_agents=1)

    def train():
        result = train_ppo(config, delivery, eval_fn=scorer, progress=progress)
        return PPORun(config, result.actor, result.log, result.wall_s, False, result.critic)

    def save(path, run: PPORun):
        save_q_network(
            path,
            run.actor,
            delivery,
            config,
            config.obs,
            critic=run.critic,
            format=FORMAT,
            learner="ppo",
            train_wall_s=run.wall_s,
            log=run.log,
        )

    def read(actor, meta) -> PPORun:
        wall_s = float(meta["train_wall_s"])
        return PPORun(config, actor, meta["log"], wall_s, True, load_critic(path))

    wanted = network_hash(config, delivery)
    what = "PPO actor file"
    keys = ("log", "train_wall_s")
    return load_or_train(path, wanted, "ppo", what, train, save, read, keys)[0]


@dataclass
class CriticRun:
    """The drone policy's critic as the study uses it (``learn.critic.fit_critic``)."""

    config: CriticConfig
    critic: torch.nn.Module
    log: list[dict]
    """``fit_critic``'s rows; the last one's ``corr`` and ``rmse`` track the policy's exact
    values on held-out tasks."""
    wall_s: float
    loaded: bool


def load_or_fit_critic(
    run: PPORun, config: CriticConfig, path, delivery: DeliveryConfig | None = None, progress=False
) -> CriticRun:
    """The critic of ``run``'s greedy actor saved in ``path`` when its hash is this fit's (of
    ``config`` and the actor's run); else fitted and saved there (``learn.policy.load_or_train``).
    A file of another kind stops with ``CorruptFileError`` and is left as it is."""
    delivery = DeliveryConfig() if delivery is None else delivery.with_(n_agents=1)
    fit = {**asdict(config), "actor_hash": network_hash(run.config, delivery)}

    def train() -> CriticRun:
        result = fit_critic(run.actor, delivery, run.config.obs, config, progress=progress)
        return CriticRun(config, result.critic, result.log, result.wall_s, False)

    def save(path, fitted: CriticRun):
        save_q_network(
            path,
            fitted.critic,
            delivery,
            fit,
            run.config.obs,
            format=CRITIC_FORMAT,
            learner="critic",
            outputs=1,
            fit_wall_s=fitted.wall_s,
            log=fitted.log,
        )

    def read(critic, meta) -> CriticRun:
        return CriticRun(config, critic, meta["log"], float(meta["fit_wall_s"]), True)

    wanted, keys = network_hash(fit, delivery), ("log", "fit_wall_s")
    return load_or_train(path, wanted, "critic", "critic file", train, save, read, keys)[0]


def critic_model_path(out_dir, seed: int) -> Path:
    """Where the critic of PPO seed ``seed`` is kept:
    ``<out_dir>/models/ppo_seed<seed>_critic.pt``."""
    return Path(out_dir).resolve() / "models" / f"ppo_seed{int(seed)}_critic.pt"


def critic_tracking_report(actor, critic, delivery, obs: str, config: CriticConfig) -> dict:
    """``learn.critic.tracking_report`` on the fit's held-out tasks (``config.eval_tasks`` of
    seed ``config.seed + TRACKING_SEED_OFFSET``)."""
    seed = config.seed + TRACKING_SEED_OFFSET
    return tracking_report(actor, critic, delivery, obs, config.eval_tasks, seed)


def study_critic(profile: str, out_dir, run: PPORun, seed: int = 0, progress=False) -> CriticRun:
    """The critic of the study's drone policy ``run`` (PPO seed ``seed``): ``critic_config``
    of the ``profile``, kept at ``critic_model_path(out_dir, seed)``."""
    path = critic_model_path(out_dir, seed)
    return load_or_fit_critic(run, critic_config(profile), path, progress=progress)


def ppo_model_path(out_dir, seed: int) -> Path:
    """Where notebook 05 keeps PPO seed ``seed``: ``<out_dir>/models/ppo_seed<seed>.pt``."""
    return Path(out_dir).resolve() / "models" / f"ppo_seed{int(seed)}.pt"


def read_drone_policy(model, critic) -> tuple[torch.nn.Module, dict, torch.nn.Module]:
    """The drone policy's actor, its file's metadata (``"obs"``: the observation kind) and its
    fitted critic, read from ``model`` (``ppo_model_path``) and ``critic``
    (``critic_model_path``), for the benchmarks' command lines. A missing file is a
    FileNotFoundError that names it and the notebook that writes it."""
    model, critic = Path(model), Path(critic)
    if not model.is_file():
        raise FileNotFoundError(f"no drone policy at {model} (run notebook 05 first)")
    if not critic.is_file():
        raise FileNotFoundError(f"no critic at {critic} (run notebook 06 first)")
    actor, _, meta = load_q_network(model)
    return actor, meta, load_q_network(critic, "critic file")[0]


def final_scores(run: PPORun) -> dict:
    """The last log row's exact scores and counters."""
    last = run.log[-1]
    keys = ("env_steps", "updates", "samples", "ratio_to_optimum", "regret_mean")
    return {k: last[k] for k in keys if k in last} | {"train_wall_s": run.wall_s}


def study_policy(profile: str, out_dir, seed: int = 0, progress: bool = False) -> PPORun:
    """The study's drone policy: PPO seed ``seed`` of ``ppo_config(profile)`` on the 10x10 map,
    from ``ppo_model_path(out_dir, seed)`` when it holds that run, else trained (scored exactly
    on notebook 05's level-3 evaluation tasks along the way) and saved there."""
    scorer = exact_scorer(DeliveryConfig(), sizes("05_curriculum", profile).eval_tasks, EVAL_SEED)
    return load_or_train_ppo(
        ppo_config(profile, seed), ppo_model_path(out_dir, seed), scorer=scorer, progress=progress
    )


def policy_report(
    network, delivery: DeliveryConfig, n_tasks: int, seed: int, obs: str = "relative"
) -> dict:
    """The exact scores of ``network``'s greedy policy on ``n_tasks`` random one-drone tasks of
    ``delivery`` (``DeliveryEnv(delivery, n_tasks, seed)``).

    Scalars: ``return_mean`` / ``return_ci95`` (exact expected return, interval over tasks),
    ``optimum_mean``, ``random_mean`` (the uniformly random policy), ``ratio_to_optimum``,
    ``regret_mean`` / ``regret_ci95`` (optimum minus return, per task), ``normalized_score`` =
    (V - V_random) / (V* - V_random), ``success_rate`` and ``optimal_success_rate`` (exact
    probabilities of a delivery), ``n_tasks``; ``diagnostics``: ``regret_report``'s summary;
    ``regret``: the (K,) per-task regrets (for a histogram).
    """
    delivery = delivery.with_(n_agents=1)
    starts, packets, dests = single_drone_tasks(delivery, n_tasks, seed)
    table = greedy_table(network, delivery, packets, dests, obs)
    report = regret_report(delivery, starts, packets, dests, table)
    random_value = SingleDroneModel.of(delivery).uniform_random(packets, dests).start_value(starts)
    scores = score_summary(
        report["value"],
        report["optimum"],
        random_value,
        report["delivered"],
        report["optimal_delivered"],
    )
    return {**scores, "n_tasks": int(n_tasks), "diagnostics": report["summary"]}


def seed_summary(values) -> dict:
    """``{"mean", "ci95", "values"}`` of one number per seed."""
    mean, lo, hi = mean_ci95(values)
    return {"mean": mean, "ci95": [lo, hi], "values": [float(v) for v in values]}


@functools.lru_cache(maxsize=1)
def _bench_targets(train_tasks: int, eval_tasks: int, seed: int) -> BenchTargets:
    # One worker runs several of the bench's fits, which share their tasks: solve them once.
    return exact_targets(BenchConfig(train_tasks=train_tasks, eval_tasks=eval_tasks, seed=seed))


def load_or_fit_bench(
    config: BenchConfig,
    path,
    delivery: DeliveryConfig | None = None,
    targets=None,
    keys: tuple[str, ...] = ("train_wall_s",),
) -> dict:
    """``{"network", "log", "train_wall_s", "loaded"}``: the upper-bound bench fit of ``config``
    on ``delivery`` (the study's map by default), read from ``path`` when the file holds that
    very fit (``network_hash`` of the two), else fitted and saved there with its log
    (``learn.policy.load_or_train``). ``targets``: a callable giving the fit's
    ``exact_targets``, called only when it fits. ``keys``: the metadata a reader needs (``log``
    where the fit's curve is drawn). A file of another learner stops the run, naming it."""
    problem = DeliveryConfig() if delivery is None else delivery  # what the file records

    def fit():
        result = fit_exact(config, delivery, targets=None if targets is None else targets())
        return {"network": result.network, "log": result.log, "train_wall_s": result.wall_s}

    def save(path, fitted):
        save_q_network(
            path,
            fitted["network"],
            problem,
            config,
            obs=config.obs,
            learner="bench",
            train_wall_s=fitted["train_wall_s"],
            log=fitted["log"],
        )

    def read(network, meta):
        return {"network": network, "log": meta.get("log"), "train_wall_s": meta["train_wall_s"]}

    wanted, what = network_hash(config, problem), "bench network file"
    fitted, loaded = load_or_train(path, wanted, "bench", what, fit, save, read, keys)
    return {**fitted, "loaded": loaded}


@dataclass(frozen=True)
class BenchRun:
    """One upper-bound bench fit of a sweep (``run_bench``): its config, and the folder that
    keeps its network and log (``bench_path``), or None to fit it every time."""

    bench: BenchConfig
    models_dir: str | None = None


def bench_path(models_dir, config: BenchConfig) -> Path:
    """Where notebook 05 keeps the bench fit ``config``:
    ``<models_dir>/05_bench_<loss>_<states>_<gradient steps>_seed<seed>.pt``."""
    name = f"05_bench_{config.loss}_{config.states}_{config.gradient_steps}_seed{config.seed}.pt"
    return Path(models_dir) / name


def bench_runs(profile: str, out_dir) -> list[BenchRun]:
    """Notebook 05's bench sweep (``profiles.bench_configs``), kept under ``out_dir/models``."""
    models_dir = str(Path(out_dir).resolve() / "models")
    return [BenchRun(config, models_dir) for config in bench_configs(profile)]


def run_bench(run: BenchRun, seed: int) -> dict:
    """One upper-bound bench fit for ``dronelib.study.sweeps.run_sweep``: ``run.bench`` with
    seed ``seed``, read back from ``run.models_dir`` when it holds that fit. Returns its ``log``
    (exact scores along the fit), ``wall_s`` (fitting only, of the run that made it) and
    ``loaded``. A process solves the exact targets of one (train_tasks, eval_tasks, seed) once."""
    config = dataclasses.replace(run.bench, seed=int(seed))

    def targets():
        return _bench_targets(config.train_tasks, config.eval_tasks, config.seed)

    if run.models_dir is None:
        result = fit_exact(config, targets=targets())
        log, wall_s, loaded = result.log, result.wall_s, False
    else:
        path = bench_path(run.models_dir, config)
        fitted = load_or_fit_bench(config, path, targets=targets, keys=("train_wall_s", "log"))
        log, wall_s, loaded = fitted["log"], fitted["train_wall_s"], fitted["loaded"]
    return {"log": log, "wall_s": wall_s, "final": log[-1], "loaded": loaded}


def bench_cost(run: BenchRun) -> float:
    """Estimated fitting time of ``run`` (arbitrary units: gradient steps x batch size), for
    ``run_sweep(..., cost=bench_cost)``: the bench's long fit then starts first and runs beside
    the short ones instead of alone after them."""
    return float(run.bench.gradient_steps * run.bench.batch_size)


def bench_table(rows: list[dict]) -> list[dict]:
    """One line per bench config of ``run_sweep(configs, seeds, run_bench)`` rows: the loss,
    the states, gradient steps, and over seeds the final exact ratio and regret (mean and 95%
    interval), the mean fitting wall time, and whether every fit was read back from its file."""
    table = []
    for index in sorted({r["config_index"] for r in rows}):
        group = [r for r in rows if r["config_index"] == index]
        first = group[0]
        table.append(
            {
                "loss": first["bench.loss"],
                "states": first["bench.states"],
                "hidden": list(first["bench.hidden"]),
                "gradient_steps": int(first["final"]["gradient_steps"]),
                "ratio_to_optimum": seed_summary([r["final"]["ratio_to_optimum"] for r in group]),
                "regret_mean": seed_summary([r["final"]["regret_mean"] for r in group]),
                "wall_s": float(np.mean([r["wall_s"] for r in group])),
                "seeds": [int(r["seed"]) for r in group],
                "loaded": all(bool(r.get("loaded")) for r in group),
            }
        )
    return table
