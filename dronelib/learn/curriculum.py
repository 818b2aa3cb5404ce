"""Curriculum learning for the single drone (paper Section 5.4), and the saved drone policy.

Three levels on the same map, one network carried from level to level (the one-hot observation
has the same size and there are 5 actions at every level):

1. ``navigate``: go to a cell. The drone starts with its packet (``start_carrying=True``) and
   moves burn no fuel (``fuel_limit=False``): the task is to reach the delivery point.
2. ``deliver``: pick the packet up and deliver it, no fuel limit (``fuel_limit=False``).
3. ``full``: the full problem, with fuel and fuel stations.

Each level is one ``dronelib.dqn.train`` run started from the previous level's network (and
Adam state, ``init_state``). A level ends (promotion) when the greedy success rate on a fixed set
of that level's tasks reaches its threshold, or when its budget of env steps is spent
(``stop_when``); the last level gets whatever is left of the total budget, so a curriculum run
and the plain-DQN baseline (``CurriculumConfig(curriculum=False)``: level 3 only, from scratch)
see exactly the same number of env steps.

Every log row scores the greedy policy on one fixed set of *level-3* tasks (the problem the
curriculum is for) against their exact optimum, whatever level is training: ``return_mean``,
``ratio_to_optimum``, ``success_rate``; plus ``level_success_rate`` / ``level_return`` on the
current level's own tasks (the promotion test); the Q-error probe of
``dronelib.learn.diagnostics.QErrorProbe`` on those level-3 tasks (``q_rmse``, ``q_bias``,
``q_error_sd``, ``greedy_optimal``); and every ``exact_every`` rows (and on the last) the
greedy policy's exact scores ``exact_ratio_to_optimum`` and ``exact_regret_mean``. The rows
of all levels form one table with a ``level`` column and counters (``env_steps``,
``gradient_steps``, ``bellman_updates``, ``wall_s``) summed over the levels, so the switches can
be marked on the learning curve.

``run_curriculum(config: CurriculumRunConfig, seed)`` is the top-level function that
``dronelib.study.sweeps.run_sweep`` sends to worker processes; ``load_or_train_curriculum(config,
path)`` keeps the trained drone policy in a small ``dronelib.learn.policy.save_q_network`` file
(state_dict, the DQN and curriculum configs, the curriculum config's hash, the log) and
retrains only when the config changed (``dronelib.learn.policy.load_or_train``). The study's
own run, with each profile's sizes, is ``dronelib.study.profiles.study_config``.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from dronelib.common.checks import check_bool, check_float, check_int, check_tuple, check_type
from dronelib.common.io import CorruptFileError, to_jsonable
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import check_obs, obs_size
from dronelib.env.moves import N_ACTIONS
from dronelib.learn.diagnostics import QErrorProbe, exact_scorer
from dronelib.learn.dqn import DQNConfig, QNetwork, train
from dronelib.learn.policy import (
    QPolicy,
    check_learner,
    config_hash,
    load_or_train,
    load_q_network,
    save_q_network,
)
from dronelib.learn.tasks import DeliveryTask
from dronelib.solve.taskset import TaskSet

LEVEL_NAMES = ("navigate", "deliver", "full")
EVAL_SEED = 20_240_513
"""Seed of the fixed evaluation tasks (level 3; level i uses EVAL_SEED + i)."""
LEVEL_SEED_STRIDE = 10_000
"""Level i (0-based) trains with DQNConfig seed ``seed + i * LEVEL_SEED_STRIDE``."""
FORMAT = "dronelib.curriculum/1"
STUDY_DQN = DQNConfig(
    total_env_steps=4_000_000,
    num_envs=256,
    hidden=(256, 256),
    lr=5e-4,
    batch_size=256,
    buffer_size=200_000,
    learning_starts=5_000,
    train_every=64,
    target_update_every=1_000,
    double_dqn=True,
    n_step=1,
    prioritized=True,
    per_alpha=0.6,
    eps_decay_fraction=0.3,
    eps_end=0.05,
    eval_every=100_000,
    eval_episodes=0,
)
"""The learner of notebook 05 (full profile), the default of ``CurriculumConfig``."""


def level_configs(base: DeliveryConfig | None = None) -> list[DeliveryConfig]:
    """The three levels on ``base``'s map (default: the 10x10 template), easiest first."""
    base = DeliveryConfig() if base is None else base
    return [
        base.with_(start_carrying=True, fuel_limit=False),
        base.with_(start_carrying=False, fuel_limit=False),
        base.with_(start_carrying=False, fuel_limit=True),
    ]


@dataclass(frozen=True)
class CurriculumConfig:
    """A curriculum run (or, with ``curriculum=False``, the plain-DQN baseline on level 3)."""

    dqn: DQNConfig = STUDY_DQN
    """The learner. Its ``total_env_steps`` is the budget of the whole run (all levels), its
    ``seed`` the run's seed; ``eps_start`` is level 1's (and the baseline's)."""
    curriculum: bool = True
    """False: the baseline, plain DQN on level 3 from scratch for the whole budget."""
    level_steps: tuple[int, ...] = (300_000, 800_000)
    """Most env steps of each level before the last (the last gets the rest of the budget)."""
    thresholds: tuple[float, ...] = (0.9, 0.9)
    """Greedy success rate on a level's tasks that promotes to the next level."""
    level_eps_start: tuple[float, ...] = (0.3, 0.2)
    """Exploration rate at the start of levels 2, 3, ... (it decays as in ``dqn``)."""
    carry_optimizer: bool = True
    """Carry Adam's state to the next level along with the weights."""
    map: str = "delivery_10x10"
    """The map of every level (template name or ASCII text)."""
    obs: str = "onehot"
    """Observation encoding (``dronelib.tasks.DeliveryTask``)."""
    eval_tasks: int = 300
    """Fixed level-3 tasks scored at every log row (against their exact optimum)."""
    level_eval_tasks: int = 200
    """Fixed tasks of the current level for the promotion test."""
    eval_seed: int = EVAL_SEED
    """Seed of the fixed level-3 evaluation tasks (level i's promotion tasks: eval_seed + i)."""
    exact_every: int = 4
    """Log rows between exact scores of the greedy policy on the level-3 evaluation tasks
    (``exact_ratio_to_optimum``, ``exact_regret_mean``: a few seconds each, so not every row;
    the run's last row always has them). Every row has the Q-error probe."""

    def __post_init__(self):
        check_type("dqn", self.dqn, DQNConfig)
        check_bool("curriculum", self.curriculum)
        n = len(LEVEL_NAMES) - 1  # levels before the last
        for name, check, bounds in (
            ("level_steps", check_int, (1,)),
            ("thresholds", check_float, (0.0, math.inf)),  # above 1: never promoted
            ("level_eps_start", check_float, (0.0, 1.0)),
        ):
            object.__setattr__(
                self, name, check_tuple(name, getattr(self, name), n, check, *bounds)
            )
        if self.curriculum and sum(self.level_steps) >= self.dqn.total_env_steps:
            raise ValueError(
                f"the levels before the last must leave env steps to the last one: "
                f"sum(level_steps) = {sum(self.level_steps)} must be < dqn.total_env_steps = "
                f"{self.dqn.total_env_steps}"
            )
        check_bool("carry_optimizer", self.carry_optimizer)
        check_obs(self.obs)
        check_int("eval_tasks", self.eval_tasks, 1)
        check_int("level_eval_tasks", self.level_eval_tasks, 1)
        check_int("eval_seed", self.eval_seed, 0)
        check_int("exact_every", self.exact_every, 1)

    def with_(self, **changes) -> CurriculumConfig:
        """A copy with some fields changed; ``dqn`` may be a dict of DQNConfig changes."""
        if isinstance(changes.get("dqn"), dict):
            changes["dqn"] = dataclasses.replace(self.dqn, **changes["dqn"])
        return dataclasses.replace(self, **changes)

    def levels(self) -> list[DeliveryConfig]:
        """The delivery problems this run trains on, in order (level 3 alone for the baseline)."""
        configs = level_configs(DeliveryConfig(self.map))
        return configs if self.curriculum else configs[-1:]

    def level_numbers(self) -> list[int]:
        """1-based level numbers of ``levels()``."""
        return [1, 2, 3] if self.curriculum else [3]

    def to_dict(self) -> dict:
        return to_jsonable(asdict(self))

    def hash(self) -> str:
        """``learn.policy.config_hash`` of the whole config: the hash its saved policy keeps."""
        return config_hash(self.to_dict())


@dataclass
class CurriculumResult:
    """A finished curriculum (or baseline) run: one log over all levels and the network."""

    config: CurriculumConfig
    log: list[dict]
    """Rows of every level: ``level``, ``level_name``, counters summed over the levels."""
    q_network: torch.nn.Module
    wall_s: float
    switches: list[dict]
    """Where each level after the first started: level, env_steps, bellman_updates, wall_s."""
    level_results: list = field(default_factory=list, repr=False)
    """The ``TrainResult`` of each level (empty for a loaded result)."""
    loaded: bool = False
    """True when ``load_or_train_curriculum`` read the network from a file instead of training
    it."""

    @property
    def final(self) -> dict:
        return self.log[-1]

    @property
    def bellman_updates(self) -> int:
        return int(self.log[-1]["bellman_updates"])


# ------------------------------------------------------------------------------ training
def _score(tasks: TaskSet, delivery: DeliveryConfig, obs: str, q_network) -> dict:
    return tasks.evaluate(QPolicy(q_network, delivery, obs), optimal=False)


def promoted(row: dict, threshold: float) -> bool:
    """The promotion rule: the level's greedy success rate reached ``threshold``."""
    value = row.get("level_success_rate")
    return value is not None and value >= threshold


def level_dqn_configs(config: CurriculumConfig, used: list[int] | None = None) -> list[DQNConfig]:
    """The DQNConfig of each level: its budget, seed and starting epsilon.

    ``used``: env steps the earlier levels actually took (default: their full budgets); the
    last level gets ``dqn.total_env_steps`` minus them.
    """
    base, n = config.dqn, len(config.levels())
    if n == 1:
        return [base]
    used = list(config.level_steps) if used is None else list(used)
    budgets = [*config.level_steps, base.total_env_steps - sum(used[: n - 1])]
    eps = [base.eps_start, *config.level_eps_start]
    return [
        dataclasses.replace(
            base,
            total_env_steps=int(budgets[i]),
            seed=base.seed + i * LEVEL_SEED_STRIDE,
            eps_start=float(eps[i]),
            eps_end=min(base.eps_end, float(eps[i])),
        )
        for i in range(n)
    ]


def train_curriculum(
    config: CurriculumConfig, progress: bool = False, train_fn=train
) -> CurriculumResult:
    """Train through the levels of ``config`` (or the baseline); see the module docstring.

    ``train_fn`` is ``dronelib.dqn.train`` (the tests pass a spy).
    """
    levels, numbers = config.levels(), config.level_numbers()
    target = levels[-1]
    target_tasks = TaskSet(target, config.eval_tasks, seed=config.eval_seed)
    # Exact yardsticks on the same level-3 tasks: the greedy policy's exact return, and the
    # network's error against Q* on the states it visits.
    exact = exact_scorer(target, config.eval_tasks, config.eval_seed, config.obs)
    probe = QErrorProbe(target, config.eval_tasks, config.eval_seed, config.obs)
    calls = itertools.count()
    log: list[dict] = []
    switches: list[dict] = []
    results = []
    used: list[int] = []
    state = None
    offset = dict(env_steps=0, gradient_steps=0, bellman_updates=0, episodes=0, wall_s=0.0)
    for i, (delivery, number) in enumerate(zip(levels, numbers, strict=True)):
        dqn_cfg = level_dqn_configs(config, used)[i]
        last = i == len(levels) - 1
        if last:
            level_tasks = target_tasks
        else:
            level_tasks = TaskSet(delivery, config.level_eval_tasks, seed=config.eval_seed + number)

        def eval_fn(q, delivery=delivery, level_tasks=level_tasks, last=last):
            scores = _score(target_tasks, target, config.obs, q)
            own = scores if last else _score(level_tasks, delivery, config.obs, q)
            row = {
                "return_mean": scores["return_mean"],
                "ratio_to_optimum": scores["ratio_to_optimum"],
                "success_rate": scores["success_rate"],
                "level_return": own["return_mean"],
                "level_success_rate": own["success_rate"],
                **probe(q),
            }
            if next(calls) % config.exact_every == 0:
                row.update({f"exact_{k}": v for k, v in exact(q).items()})
            return row

        stop_when = None if last else functools.partial(promoted, threshold=config.thresholds[i])
        if i > 0:
            switches.append({"level": number, **{k: offset[k] for k in offset if k != "episodes"}})
        result = train_fn(
            dqn_cfg,
            functools.partial(DeliveryTask, delivery, obs=config.obs),
            eval_fn=eval_fn,
            progress=progress,
            init_state=state,
            stop_when=stop_when,
        )
        results.append(result)
        for row in result.log:
            merged = dict(row, level=number, level_name=LEVEL_NAMES[number - 1])
            for key, value in offset.items():
                merged[key] = value + row[key]
            merged["level_env_steps"] = row["env_steps"]
            log.append(merged)
        end = result.log[-1]
        used.append(int(end["env_steps"]))
        for key in offset:
            offset[key] += end[key]
        state = {
            "q": {k: v.detach().clone() for k, v in result.q_network.state_dict().items()},
            "optimizer": result.optimizer_state if config.carry_optimizer else None,
        }
    if "exact_ratio_to_optimum" not in log[-1]:
        log[-1].update({f"exact_{k}": v for k, v in exact(results[-1].q_network).items()})
    return CurriculumResult(
        config=config,
        log=log,
        q_network=results[-1].q_network,
        wall_s=offset["wall_s"],  # training time, all levels, evaluations excluded
        switches=switches,
        level_results=results,
    )


# -------------------------------------------------------------------------- saved policy
def policy_path(out_dir, name: str = "curriculum", seed: int = 0) -> Path:
    """Where notebook 05 keeps a DQN run: ``<out_dir>/models/dqn_<name>_seed<seed>.pt``
    (``name``: "curriculum" or "plain"). The study's drone policy is PPO's
    (``dronelib.study.drone_policy.study_policy``)."""
    return Path(out_dir).resolve() / "models" / f"dqn_{name}_seed{int(seed)}.pt"


def build_network(config: CurriculumConfig) -> torch.nn.Module:
    """An untrained network of the shape ``config`` trains (one drone, 5 actions)."""
    delivery = DeliveryConfig(config.map)
    g = delivery.grid
    obs_dim = obs_size(config.obs, g.width, g.height, delivery.f_max)
    return QNetwork(obs_dim, N_ACTIONS, config.dqn.hidden)


def save_policy(path, result: CurriculumResult) -> dict:
    """Write the final network with ``dronelib.learn.policy.save_q_network`` (so that
    ``load_q_network`` reads it too), adding the curriculum config, its hash as the file's
    ``config_hash``, the training wall time, Bellman updates, switches and log."""
    config = result.config
    return save_q_network(
        path,
        result.q_network,
        config.levels()[-1],
        config.dqn,
        config.obs,
        config_hash=config.hash(),
        format=FORMAT,
        learner=LEARNER,
        curriculum=config.to_dict(),
        train_wall_s=float(result.wall_s),
        bellman_updates=result.bellman_updates,
        switches=to_jsonable(result.switches),
        log=to_jsonable(result.log),
    )


POLICY_FILE = "drone policy (save_policy file)"
POLICY_HINT = (
    "it was left as it is; to retrain the policy on purpose, delete the file or move it away "
    "and run again"
)
LEARNER = "curriculum DQN"
"""The ``learner`` a curriculum's policy file names (``learn.policy.check_learner``)."""
_POLICY_META = ("log", "train_wall_s", "switches")


def read_policy(path) -> tuple[torch.nn.Module, dict]:
    """The network saved by ``save_policy`` (eval mode) and its metadata.

    A missing file raises FileNotFoundError; a truncated, empty or garbage file, one of another
    learner, or one without the curriculum's metadata, raises ``CorruptFileError`` naming the
    path.
    """
    net, _, meta = load_q_network(path, POLICY_FILE, POLICY_HINT)
    check_learner(path, meta, LEARNER, POLICY_FILE)
    missing = [key for key in _POLICY_META if key not in meta]
    if missing:
        raise CorruptFileError(path, POLICY_FILE, f"its metadata lacks {missing}", POLICY_HINT)
    return net, meta


def load_or_train_curriculum(
    config: CurriculumConfig, path, progress: bool = False
) -> CurriculumResult:
    """The policy saved in ``path`` when its stored hash is ``config.hash()``; otherwise train
    it with ``train_curriculum`` and save it there (``learn.policy.load_or_train``: another
    config's file is replaced with a warning; an unreadable file, or another learner's, stops
    the run with ``CorruptFileError`` naming it and is left as it is)."""

    def read(net, meta) -> CurriculumResult:
        return CurriculumResult(
            config=config,
            log=meta["log"],
            q_network=net,
            wall_s=meta["train_wall_s"],
            switches=meta["switches"],
            loaded=True,
        )

    result, _ = load_or_train(
        path,
        config.hash(),
        LEARNER,
        POLICY_FILE,
        train=lambda: train_curriculum(config, progress=progress),
        save=save_policy,
        read=read,
        keys=_POLICY_META,
        hint=POLICY_HINT,
    )
    return result


# ----------------------------------------------------------------------------- sweeps
@dataclass(frozen=True)
class CurriculumRunConfig:
    """One run of a curriculum sweep (``run_curriculum``)."""

    curriculum: CurriculumConfig
    """The run (or the baseline); its ``dqn.seed`` is replaced by the sweep's seed."""
    out_dir: str | None = None
    """Where ``models/`` is: every seed's run goes through ``load_or_train_curriculum`` into
    ``policy_path(out_dir, name, seed)``, so it is read from there when the file holds this very
    config (None: every run trains and nothing is saved)."""
    name: str = "curriculum"
    """The run's name in its file name (``policy_path``)."""

    def __post_init__(self):
        check_type("curriculum", self.curriculum, CurriculumConfig)
        if self.out_dir is not None:
            check_type("out_dir", self.out_dir, str)
        check_type("name", self.name, str)
        if not self.name.isidentifier():
            raise ValueError(f"name must be letters, digits and underscores, got {self.name!r}")


def run_curriculum(config: CurriculumRunConfig, seed: int) -> dict:
    """One run for ``dronelib.study.sweeps.run_sweep``: ``config.curriculum`` with seed ``seed``.

    Returns ``log``, ``switches``, ``wall_s``, ``loaded``, ``final`` (the last row),
    ``curriculum_hash`` and the network's ``state_dict`` (CPU tensors, small).
    """
    cfg = config.curriculum.with_(dqn={"seed": int(seed)})
    if config.out_dir is not None:
        result = load_or_train_curriculum(cfg, policy_path(config.out_dir, config.name, seed))
    else:
        result = train_curriculum(cfg)
    return {
        "log": result.log,
        "switches": result.switches,
        "wall_s": result.wall_s,
        "loaded": result.loaded,
        "final": result.log[-1],
        "curriculum_hash": cfg.hash(),
        "state_dict": {k: v.detach().cpu() for k, v in result.q_network.state_dict().items()},
    }
