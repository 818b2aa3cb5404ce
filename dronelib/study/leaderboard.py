"""Notebook 08's leaderboard: the study's learners, two peers, heuristics and the references,
each scored exactly on the published suites (``dronelib.benchmark``), with its training budget
and wall time beside it.

Rows of one suite (``leaderboard``), every figure exact (``benchmark.score``: the policy's
greedy table evaluated by backward induction on the suite's tasks):

- **references**: the exact optimum (ratio 1 by definition) and the uniformly random policy
  (its exact values ship with the suite);
- **heuristics** (``benchmark.heuristics``): shortest path, and shortest path with a detour to
  a fuel station when the fuel left cannot cover the path; no training;
- **the study's networks**, read from the committed ``models/`` (``study_networks``): the
  DQN+PER of notebook 03 (C5's tuned settings), notebook 05's curriculum DQN and plain DQN
  (C8's tuned settings for each arm), its masked PPO (the drone policy), and on 5x5 the plain
  DQN that notebook 04 decomposes. Each seed's file is scored; the row is the mean over seeds
  with a t-interval over seeds (the seeds, not the tasks, vary most); budget and wall time are
  read from the files;
- **the upper-bound bench** (``learn.bench.fit_exact``): the study's network fitted by
  classification onto the exact optimal moves of training tasks (supervised, so no env steps);
- **peers** (``PeerConfig``): Stable-Baselines3's DQN with notebook 03's C5 settings
  (``study.sb3_anchor.sb3_dqn_kwargs``, the study's tuning protocol), and sb3-contrib's
  MaskablePPO with its documented defaults, both on the Gymnasium face (``DeliveryGymEnv``,
  relative observation) with the budget the profile gives.

The bench and the peers are kept under ``models/`` (``08_<learner>_<suite>_seed<s>``) with the
hash of their config, and read back when it matches (``load_or_fit``): ``make all`` trains none
of them twice.
"""

from __future__ import annotations

import dataclasses
import json
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronelib.benchmark import score, suite
from dronelib.benchmark.heuristics import HEURISTICS, shortest_path_policy
from dronelib.common.checks import check_choice, check_int
from dronelib.common.io import CorruptFileError, load_torch, read_json, write_json_atomically
from dronelib.common.stats import mean_ci95
from dronelib.learn.bench import BenchConfig
from dronelib.learn.policy import config_hash, load_or_train
from dronelib.study.curriculum import ARMS, run_name
from dronelib.study.drone_policy import load_or_fit_bench as fit_bench
from dronelib.study.per import d10_config, model_name
from dronelib.study.sb3_anchor import sb3_dqn_kwargs
from dronelib.study.sweeps import run_sweep
from dronelib.study.tuning import check_record

PEERS = ("sb3_dqn", "maskable_ppo")
"""The outside learners (``PeerConfig.algo``)."""


# ------------------------------------------------------------------ the study's networks
def _chosen(path: Path, what: str) -> dict:
    saved = read_json(path, what)
    try:
        return check_record(saved.get("record"), f"{path}'s record")["chosen"]
    except ValueError as error:
        raise CorruptFileError(path, what, str(error)) from error


def study_networks(suite_name: str, models_dir, seeds=(0, 1, 2)) -> dict[str, dict]:
    """The committed networks of the study scored on ``suite_name``: learner -> ``{"files",
    "settings"}``; the tuned runs' files are found through their tuning records."""
    models = Path(models_dir)
    files = {}
    if suite(suite_name).map == "delivery_10x10":
        c5 = _chosen(models / "03_per_c5_tuning.json", "C5 tuning record")
        files["DQN+PER (notebook 03, C5)"] = (
            [models / model_name(c5, s) for s in seeds],
            f"C5's tuning protocol: {c5}",
        )
        for arm in ARMS:
            chosen = _chosen(models / f"05_c8_tuning_{arm}.json", f"C8 {arm} tuning record")
            files[f"{arm} DQN (notebook 05, C8)"] = (
                [models / f"dqn_{run_name(arm, chosen)}_seed{s}.pt" for s in seeds],
                f"C8's tuning protocol ({arm} arm): {chosen}",
            )
        files["masked PPO, the drone policy (notebook 05)"] = (
            [models / f"ppo_seed{s}.pt" for s in seeds],
            "chosen at equal training time on a tuning seed (benchmarks/ppo_levers.py)",
        )
    else:
        files["plain DQN (notebook 04's 5x5 base)"] = (
            [models / f"dqn_plain5x5_seed{s}.pt" for s in seeds],
            "the study's DQN (learn.curriculum.STUDY_DQN), set by hand",
        )
    for paths, _ in files.values():
        for path in paths:
            if not path.is_file():
                raise FileNotFoundError(
                    f"{path}: the leaderboard scores the study's committed networks; restore it "
                    "(git checkout models/) or run its notebook in the full profile"
                )
    return {k: {"files": v[0], "settings": v[1]} for k, v in files.items()}


def _budget(path: Path) -> tuple[float | None, int | None]:
    meta = load_torch(path, "study network file", keys=("meta",))["meta"]
    log = meta.get("log") or []
    steps = log[-1].get("env_steps") if log else meta["dqn_config"].get("total_env_steps")
    wall = meta.get("train_wall_s")
    return (None if wall is None else float(wall)), (None if steps is None else int(steps))


# ------------------------------------------------------------------------------ peers
@dataclass(frozen=True)
class PeerConfig:
    """One outside learner trained on the Gymnasium face of a suite's map."""

    algo: str
    """``"sb3_dqn"`` (SB3's DQN) or ``"maskable_ppo"`` (sb3-contrib's MaskablePPO)."""
    suite: str
    """The suite whose map and constants it trains on (``benchmark.SUITES``)."""
    env_steps: int
    """Training budget in env steps (the ``total_timesteps`` SB3 is given). SB3 trains whole
    rollouts, so a run may take more: ``load_or_train_peer`` reports the count it took."""
    dqn_settings: tuple = ()
    """For ``sb3_dqn``: C5's chosen settings as ``(name, value)`` pairs (``per.C5_SPACE``),
    applied to the study's 10x10 DQN (``per.d10_config``) and mapped onto SB3's arguments."""
    seed: int = 0
    """Seeds the model and the envs."""
    n_envs: int = 8
    """Envs MaskablePPO steps together (``make_vec_env``); the DQN steps the study's 256."""
    obs: str = "relative"
    """The observation of the Gymnasium face."""

    def __post_init__(self):
        check_choice("algo", self.algo, PEERS)
        suite(self.suite)
        check_int("env_steps", self.env_steps, 1)
        check_int("seed", self.seed, 0)
        check_int("n_envs", self.n_envs, 1)
        if self.algo == "sb3_dqn" and not self.dqn_settings:
            raise ValueError("dqn_settings: sb3_dqn takes C5's chosen settings, got none")

    def dqn_config(self):
        """The study's DQNConfig whose settings SB3's DQN takes (``dqn_settings``)."""
        return d10_config(dict(self.dqn_settings), self.env_steps, self.env_steps)

    def n_vector_envs(self) -> int:
        return self.dqn_config().num_envs if self.algo == "sb3_dqn" else self.n_envs

    def kwargs(self) -> dict:
        """What the learner's constructor is given besides the env, policy and seed."""
        return sb3_dqn_kwargs(self.dqn_config()) if self.algo == "sb3_dqn" else {}

    def settings(self) -> str:
        """How its settings were chosen, for the leaderboard."""
        if self.algo == "sb3_dqn":
            return f"notebook 03's C5 tuning protocol ({dict(self.dqn_settings)}), mapped onto SB3"
        return "sb3-contrib's documented defaults"

    def label(self) -> str:
        return "SB3 DQN" if self.algo == "sb3_dqn" else "sb3-contrib MaskablePPO"

    def hash(self) -> str:
        return config_hash({"peer": dataclasses.asdict(self), "kwargs": self.kwargs()})

    def name(self) -> str:
        """Its files' stem under ``models/``."""
        return f"08_{self.algo}_{self.suite}_seed{self.seed}"


def _train_peer(config: PeerConfig, path: Path) -> float:
    from stable_baselines3.common.env_util import make_vec_env

    from dronelib.env.adapters import DeliveryGymEnv

    if config.algo == "sb3_dqn":
        from stable_baselines3 import DQN as Algo
    else:
        from sb3_contrib import MaskablePPO as Algo
    env = make_vec_env(
        DeliveryGymEnv,
        n_envs=config.n_vector_envs(),
        seed=config.seed,
        env_kwargs={"config": suite(config.suite).config, "obs": config.obs},
    )
    model = Algo("MlpPolicy", env, seed=config.seed, device="cpu", verbose=0, **config.kwargs())
    start = time.perf_counter()
    model.learn(total_timesteps=config.env_steps)
    wall_s = time.perf_counter() - start
    model.save(str(path))
    return wall_s


def trained_env_steps(model: Path) -> int:
    """The env steps an SB3 model saved at ``model`` trained on: its ``num_timesteps``, kept in
    the archive's ``data`` member (SB3's save format), so no model is rebuilt to read it."""
    try:
        with zipfile.ZipFile(model) as archive:
            steps = json.loads(archive.read("data"))["num_timesteps"]
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as error:
        what = f"its num_timesteps is unreadable ({error})"
        raise CorruptFileError(model, "SB3 model", what) from error
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise CorruptFileError(model, "SB3 model", f"its num_timesteps is {steps!r}")
    return steps


def load_or_train_peer(config: PeerConfig, models_dir) -> dict:
    """``{"model", "train_wall_s", "env_steps", "loaded"}``: ``config``'s model (``<name>.zip``)
    and the env steps it trained on (``trained_env_steps``: whole rollouts, so at least
    ``config.env_steps``), read back
    when its record ``<name>.json`` holds this config's hash, else trained and saved
    (``learn.policy.load_or_train``: a record of another config is replaced with a warning; a
    broken one, one of another learner, or one whose model is missing stops the run, naming
    it)."""
    models = Path(models_dir)
    models.mkdir(parents=True, exist_ok=True)
    model, side = models / f"{config.name()}.zip", models / f"{config.name()}.json"
    what = "peer model record"

    def load(path, what, hint):
        return model, read_json(path, what, hint=hint)

    def read(model, meta):
        wall_s = meta["train_wall_s"]
        if not isinstance(wall_s, int | float) or isinstance(wall_s, bool):
            raise CorruptFileError(side, what, "its train_wall_s is not a number")
        if not model.is_file():
            hint = "move the record away to train the peer again"
            raise CorruptFileError(side, what, f"the model it records, {model}, is missing", hint)
        return {
            "model": model,
            "train_wall_s": float(wall_s),
            "env_steps": trained_env_steps(model),
        }

    def train():
        wall_s = _train_peer(config, model)
        return {"model": model, "train_wall_s": wall_s, "env_steps": trained_env_steps(model)}

    def save(path, run):
        record = {
            "learner": config.algo,
            "config_hash": config.hash(),
            "config": dataclasses.asdict(config),
            "kwargs": config.kwargs(),
            "train_wall_s": run["train_wall_s"],
        }
        write_json_atomically(path, record)

    keys = ("train_wall_s",)
    peer, loaded = load_or_train(
        side, config.hash(), config.algo, what, train, save, read, keys, load=load
    )
    return {**peer, "loaded": loaded}


# ------------------------------------------------------------------------------ bench
def load_or_fit_bench(config: BenchConfig, suite_name: str, models_dir) -> dict:
    """``{"network", "train_wall_s", "loaded", ...}``: the upper-bound bench of ``config`` on
    the suite's map, kept in ``models_dir/08_bench_<suite>_seed<s>.pt``
    (``drone_policy.load_or_fit_bench``). A file of another learner stops the run, naming it."""
    path = Path(models_dir) / f"08_bench_{suite_name}_seed{config.seed}.pt"
    return fit_bench(config, path, suite(suite_name).config)


# -------------------------------------------------------------------------------- rows
def _timed_score(*args, **kwargs) -> dict:
    """``score``'s report with ``score_s``, the seconds it took (tabulating the policy and the
    backward induction; the optima are read from the suite)."""
    start = time.perf_counter()
    report = score(*args, **kwargs)
    return {**report, "score_s": time.perf_counter() - start}


@dataclass(frozen=True)
class ScoreJob:
    """One ``benchmark.score`` call of a leaderboard row, as ``run_score`` takes it in a worker
    process: what it needs to build the policy there, picklable."""

    suite: str
    policy: object
    """A saved model's path (a study network or a peer's SB3 zip), a network (the bench), or
    with ``heuristic`` the ``(name, value)`` pairs of ``shortest_path_policy``'s arguments."""
    obs: str | None = None
    algo: str | None = None
    first: int | None = None
    heuristic: bool = False


def run_score(job: ScoreJob, seed: int = 0) -> dict:
    """``{"report": ...}``: ``_timed_score`` of ``job`` (``run_sweep``'s run function; ``seed``
    is unused, since scoring draws nothing)."""
    policy = job.policy
    if job.heuristic:
        policy = shortest_path_policy(suite(job.suite).config, **dict(job.policy))
    return {"report": _timed_score(policy, job.suite, job.obs, job.algo, first=job.first)}


def _row(suite_name, learner, kind, reports, settings, train_wall_s, env_steps) -> dict:
    """One ``LeaderboardRow`` from the ``score`` reports of a learner's seeds: with one report
    its intervals are over the tasks, with several a t-interval over the seeds' means."""
    ratios = [r["ratio_to_optimum"] for r in reports]
    regrets = [r["regret_mean"] for r in reports]
    if len(reports) == 1:
        ratio_ci = [ratios[0], ratios[0]]
        regret_ci = list(reports[0]["regret_ci95"])
    else:
        ratio_ci = list(mean_ci95(ratios)[1:])
        regret_ci = list(mean_ci95(regrets)[1:])
    success = [r["success_rate"] for r in reports]
    return {
        "suite": suite_name,
        "learner": learner,
        "kind": kind,
        "ratio_to_optimum": float(np.mean(ratios)),
        "ratio_ci95": [float(v) for v in ratio_ci],
        "regret_mean": float(np.mean(regrets)),
        "regret_ci95": [float(v) for v in regret_ci],
        "normalized_score": float(np.mean([r["normalized_score"] for r in reports])),
        "success_rate": None if None in success else float(np.mean(success)),
        "seeds": len(reports),
        "n_tasks": int(reports[0]["n_tasks"]),
        "train_wall_s": None if train_wall_s is None else float(train_wall_s),
        "env_steps": None if env_steps is None else int(env_steps),
        "settings": settings,
        "score_s": float(np.mean([r.get("score_s", 0.0) for r in reports])),
    }


def reference_rows(suite_name: str, first: int | None = None) -> list[dict]:
    """The exact optimum and the uniformly random policy, from the suite's shipped exact
    references (the random policy's probability of a delivery is not among them: None)."""
    s = suite(suite_name)
    n = s.n_tasks if first is None else first
    optimum = s.optima()[:n]
    rows = []
    for learner, values, success, normalized in (
        ("exact optimum", optimum, float(s.optimal_success()[:n].mean()), 1.0),
        ("uniformly random", s.random_values()[:n], None, 0.0),
    ):
        _, lo, hi = mean_ci95(optimum - values)
        report = {
            "ratio_to_optimum": float(values.mean() / optimum.mean()),
            "regret_mean": float((optimum - values).mean()),
            "regret_ci95": [lo, hi],
            "normalized_score": normalized,
            "success_rate": success,
            "n_tasks": n,
        }
        rows.append(_row(suite_name, learner, "reference", [report], "exact", None, None))
    return rows


def leaderboard(
    suite_name: str,
    study_models_dir,
    models_dir,
    peer_steps: int,
    bench: BenchConfig,
    first: int | None = None,
    seeds=(0, 1, 2),
    progress=None,
    peer_envs: int = PeerConfig.n_envs,
) -> list[dict]:
    """Every row of one suite (module docstring), best first. ``study_models_dir`` holds the
    study's committed networks and tuning records; ``models_dir`` is where the bench and the
    peers are kept; ``peer_envs``: MaskablePPO's ``PeerConfig.n_envs``; ``first`` scores only
    the suite's first tasks (the smoke profile);
    ``progress`` (e.g. ``tqdm``) wraps the loop that reads back (or trains) each learner, and
    turns on the bar of the scoring sweep (``run_sweep``, one ``run_score`` per policy)."""
    suite(suite_name)  # a ValueError names the suites
    c5 = _chosen(Path(study_models_dir) / "03_per_c5_tuning.json", "C5 tuning record")
    learners = [("heuristic", name, kw) for name, kw in HEURISTICS.items()]
    learners += [
        ("study", name, entry)
        for name, entry in study_networks(suite_name, study_models_dir, seeds).items()
    ]
    learners.append(("bench", "upper-bound bench (supervised on exact Q*)", bench))
    learners += [
        (
            "peer",
            algo,
            PeerConfig(algo, suite_name, peer_steps, tuple(c5.items()))
            if algo == "sb3_dqn"
            else PeerConfig(algo, suite_name, peer_steps, n_envs=peer_envs),
        )
        for algo in PEERS
    ]
    # The bench and the peers are read back (or trained) here, one after the other; then every
    # policy is scored, two at a time on this machine's two cores (``run_sweep``).
    entries, jobs = [], []
    for kind, name, what in progress(learners, desc=suite_name) if progress else learners:
        if kind == "heuristic":
            policies = [ScoreJob(suite_name, tuple(what.items()), "raw", heuristic=True)]
            entry = (name, kind, "no training", None, None)
        elif kind == "study":
            policies = [ScoreJob(suite_name, str(path)) for path in what["files"]]
            budgets = [_budget(path) for path in what["files"]]
            wall = None if budgets[0][0] is None else float(np.mean([b[0] for b in budgets]))
            entry = (name, kind, what["settings"], wall, budgets[0][1])
        elif kind == "bench":
            fitted = load_or_fit_bench(what, suite_name, models_dir)
            policies = [ScoreJob(suite_name, fitted["network"], what.obs)]
            settings = f"{what.gradient_steps:,} Adam steps of {what.batch_size} uniform states"
            entry = (name, kind, settings, fitted["train_wall_s"], None)
        else:
            trained = load_or_train_peer(what, models_dir)
            algo = "dqn" if what.algo == "sb3_dqn" else "maskable_ppo"
            policies = [ScoreJob(suite_name, str(trained["model"]), what.obs, algo)]
            wall, steps = trained["train_wall_s"], trained["env_steps"]
            entry = (what.label(), kind, what.settings(), wall, steps)
        entries.append((entry, len(policies)))
        jobs += [dataclasses.replace(job, first=first) for job in policies]
    scored = run_sweep(jobs, [0], run_score, progress=bool(progress))
    failed = [row for row in scored if row["status"] != "ok"]
    if failed:
        raise RuntimeError(f"scoring a {suite_name} policy failed:\n{failed[0]['error']}")
    reports = iter(row["report"] for row in scored)
    rows = reference_rows(suite_name, first)
    for (learner, kind, settings, wall, steps), count in entries:
        mine = [next(reports) for _ in range(count)]
        rows.append(_row(suite_name, learner, kind, mine, settings, wall, steps))
    return sorted(rows, key=lambda r: -r["ratio_to_optimum"])
