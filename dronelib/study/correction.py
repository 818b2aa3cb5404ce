"""Notebook 04's runs and summaries: deep correction on 5x5 (Fig. 11) and 10x10 (Fig. 12b).

Each correction sits on one of three bases (``BASE_KINDS``), each a single-drone ``Q``:

- ``"exact"``, the oracle: the exact ``Q*`` (``learn.exact_q.TabularQ.optimal``). Its
  decomposition *is* the joint optimum, so a correction on it must keep it.
- ``"dqn"``, the paper's base: a single-drone DQN. On 5x5 it is trained here
  (``CurriculumConfig(curriculum=False, map="delivery_5x5")``, kept under
  ``models/dqn_plain5x5_seed<s>.pt``); on 10x10 it is notebook 05's curriculum DQN,
  ``models/dqn_curriculum_seed<s>.pt``.
- ``"ppo"``, a strong base on 10x10: the exact ``Q^pi`` of the study's drone policy (PPO's
  greedy actor, ``models/ppo_seed<s>.pt``; ``TabularQ.of_policy``). PPO keeps no
  Q-function, and its logits are not values; policy evaluation on the single-drone model gives
  the policy's own values without a fitted critic's error. PPO is trained on 10x10 only.

Correction seed s sits on base seed ``s % BASE_SEEDS``. The L2 coefficient on delta, and the
trust-region margin of the scored policy, are chosen by ``tuning_record`` over
``DELTA_L2_SPACE`` x ``MARGIN_SPACE`` (``tuning_protocol``) on tuning seeds that are not the
reported ones.
Every setting (``settings``) is a ``CorrectionRunConfig``; ``sweep_corrections`` trains each
setting's seeds as one lockstep stack (``CorrectionStack``) in a worker process, ``run_any``
runs the 5x5 base networks, and ``setting_summary`` turns one setting's runs into the numbers
of the results file.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dronelib.common.checks import check_choice, check_int, check_type
from dronelib.common.io import CorruptFileError, atomic_write, load_torch
from dronelib.common.stats import mean_ci95
from dronelib.env.encoders import obs_size
from dronelib.env.moves import N_ACTIONS
from dronelib.learn.correction import (
    CORRECTION_DQN,
    DELTA_L2,
    JOINT_DQN,
    CorrectionConfig,
    decomposition_scores,
    evaluation_tasks,
    margin_key,
    train_correction,
    train_corrections,
)
from dronelib.learn.curriculum import (
    STUDY_DQN,
    CurriculumConfig,
    CurriculumRunConfig,
    policy_path,
    read_policy,
    run_curriculum,
)
from dronelib.learn.exact_q import TabularQ
from dronelib.learn.policy import config_hash, load_or_train, load_q_network
from dronelib.study.curves import steps_to_threshold
from dronelib.study.profiles import CorrectionSizes
from dronelib.study.profiles import sizes as profile_sizes
from dronelib.study.sweeps import run_stacked_sweep
from dronelib.study.tuning import TuningProtocol

BASE_5X5 = "plain5x5"
"""The 5x5 base networks' name in ``models/dqn_<name>_seed<s>.pt``."""
BASE_10X10 = "curriculum"
"""Notebook 05's curriculum DQN, the base of the 10x10 corrections."""
BASE_KINDS = ("exact", "dqn", "ppo")
"""The bases a correction sits on (module docstring)."""
BASE_LABELS = {"exact": "exact Q* (oracle)", "dqn": "DQN (the paper's base)", "ppo": "PPO's Q^pi"}
BASE_SEEDS = 3
"""Base networks per kind (the committed models hold seeds 0-2)."""
DELTA_L2_SPACE = (0.0, 0.001, 0.01, 0.1, 1.0)
"""The L2 coefficients the tuning sweep tries (per joint action, ``learn.correction.CorrectedQ``;
with 3 drones, 0.008 is a mean-over-actions coefficient of 1)."""
MARGIN_SPACE = (0.0, 0.01, 0.03, 0.1)
"""The trust-region margins the tuning sweep scores (``learn.correction.TrustRegionPolicy``;
0: the plain greedy policy)."""
PAPER_UPDATES = {3: 2e6, 5: 3.5e7}
"""The paper's Bellman updates to convergence on 10x10 (C6: < 2e6 with 3 drones; C7: about
3.5e7 with 5)."""


@dataclass(frozen=True)
class CorrectionRunConfig:
    """One run of notebook 04's sweep (``run_correction``)."""

    correction: CorrectionConfig
    """The run; its ``dqn.seed`` is replaced by the sweep's seed."""
    base: str | None = None
    """The base's file with ``{seed}`` for its seed: a ``save_policy`` file (``"dqn"``) or a
    PPO file (``"ppo"``); None for the exact base and the joint baseline."""
    base_kind: str = "dqn"
    """One of ``BASE_KINDS`` (unused by the joint baseline)."""

    def __post_init__(self):
        check_type("correction", self.correction, CorrectionConfig)
        check_choice("base_kind", self.base_kind, BASE_KINDS)
        joint = self.correction.method == "joint"
        if self.base is not None:
            check_type("base", self.base, str)
            if "{seed}" not in self.base:
                raise ValueError(f"base must contain '{{seed}}', got {self.base!r}")
        needs_file = not joint and self.base_kind != "exact"
        if (self.base is not None) != needs_file:
            raise ValueError(
                "base is the file of a 'dqn' or 'ppo' base; it is None for base_kind='exact' "
                "and for method='joint'"
            )

    def base_path(self, seed: int) -> Path:
        return Path(self.base.replace("{seed}", str(int(seed) % BASE_SEEDS)))

    def single(self, seed: int):
        """The frozen single-drone ``Q`` of run seed ``seed`` (None for the joint baseline).

        A missing base file raises FileNotFoundError naming it and the notebook that makes it.
        """
        if self.correction.method == "joint":
            return None
        # One drone's problem: the 3- and 5-drone runs of a worker share its solved tasks.
        delivery = self.correction.delivery().with_(n_agents=1)
        if self.base_kind == "exact":
            return _tabular(delivery, self.correction.obs)
        path = self.base_path(seed)
        if not path.exists():
            raise FileNotFoundError(
                f"the base network {path} is missing: notebook 04 trains the 5x5 ones and "
                "notebook 05 the 10x10 curriculum DQN (models/dqn_curriculum_seed<s>.pt) and "
                "PPO (models/ppo_seed<s>.pt)"
            )
        if self.base_kind == "ppo":
            return _tabular(delivery, self.correction.obs, path)
        return read_policy(path)[0]


@functools.lru_cache(maxsize=8)
def _tabular(delivery, obs: str, ppo_file: Path | None = None) -> TabularQ:
    """An exact base, kept per process: the runs of one sweep worker share its solved tasks."""
    if ppo_file is None:
        return TabularQ.optimal(delivery, obs)
    actor, _, _ = load_q_network(ppo_file)
    return TabularQ.of_policy(actor, delivery, obs)


_DECOMPOSITIONS: dict = {}
"""``decomposition_scores`` per (base, its file's size and time, evaluation tasks), kept per
process: the runs of one worker on the same base and tasks (every oracle run, and seeds s and
s + BASE_SEEDS) share one exact scoring of it."""


def _prepared(config: CorrectionRunConfig, seed: int) -> tuple:
    """``(correction config with seed, its base, its decomposition's scores or None)`` of one
    run; the scores are kept per process (``_DECOMPOSITIONS``)."""
    cfg = config.correction.with_(dqn={"seed": int(seed)})
    single = config.single(seed)
    if cfg.method == "joint":
        return cfg, single, None
    file = None
    if config.base is not None:
        stat = config.base_path(seed).stat()
        file = (str(config.base_path(seed).resolve()), stat.st_size, stat.st_mtime_ns)
    delivery = cfg.delivery()
    key = (config.base_kind, file, delivery, cfg.obs, cfg.eval_tasks, cfg.eval_seed)
    if key not in _DECOMPOSITIONS:
        tasks = evaluation_tasks(delivery, cfg.eval_tasks, cfg.eval_seed)
        _DECOMPOSITIONS[key] = decomposition_scores(single, cfg, tasks)
    return cfg, single, dict(_DECOMPOSITIONS[key])


def run_correction(config: CorrectionRunConfig, seed: int) -> dict:
    """One correction (or joint-DQN) run for ``dronelib.study.sweeps.run_sweep``: the result of
    ``learn.correction.train_correction`` with seed ``seed``, on its base (``single``)."""
    cfg, single, decomposition = _prepared(config, seed)
    return train_correction(cfg, single, decomposition=decomposition)


@dataclass(frozen=True)
class CorrectionStack:
    """The seeds of one run config, trained in lockstep by ``run_correction_stack``."""

    run: CorrectionRunConfig
    seeds: tuple[int, ...]
    kept: str | None = None
    """The file that keeps the stack's runs (their logs, scores and networks), read back while
    it holds this very stack (``stack_hash``); None: trained every time."""

    def __post_init__(self):
        check_type("run", self.run, CorrectionRunConfig)
        if not self.seeds:
            raise ValueError("a stack needs at least one seed")
        for i, s in enumerate(self.seeds):
            check_int(f"seeds[{i}]", s, 0)
        if self.kept is not None:
            check_type("kept", self.kept, str)


KEPT_LEARNER = "deep-correction stack"
"""The ``learner`` a kept stack's file records (``learn.policy.load_or_train``)."""
KEPT_WHAT = "kept deep-correction runs (models/04_correction_<setting>.pt)"


def stack_hash(stack: CorrectionStack) -> str:
    """The config hash a kept stack's file must hold to be read back: of the correction config,
    the base's kind, the SHA-256 of each seed's base file (a retrained base retrains the
    corrections on it) and the seeds."""
    run = stack.run
    bases = []
    if run.base is not None:
        for seed in stack.seeds:
            path = run.base_path(seed)
            if not path.exists():
                run.single(seed)  # raises the FileNotFoundError that names the notebook
            bases.append(hashlib.sha256(path.read_bytes()).hexdigest())
    return config_hash(
        {
            "correction": run.correction.to_dict(),
            "base_kind": run.base_kind,
            "bases": bases,
            "seeds": [int(s) for s in stack.seeds],
        }
    )


def _train_stack(stack: CorrectionStack) -> list[dict]:
    prepared = [_prepared(stack.run, s) for s in stack.seeds]
    cfgs, singles, decompositions = (list(part) for part in zip(*prepared, strict=True))
    if stack.run.base is not None:  # one object per base file: its runs share their start
        first = {}
        paths = [stack.run.base_path(s) for s in stack.seeds]
        singles = [
            first.setdefault(path, single) for path, single in zip(paths, singles, strict=True)
        ]
    return train_corrections(cfgs, singles, decompositions=decompositions)


def _read_kept(path: Path, what: str, hint: str) -> tuple[list, dict]:
    data = load_torch(path, what, keys=("meta", "runs"), hint=hint)
    meta, runs = data["meta"], data["runs"]
    if not isinstance(meta, dict) or not isinstance(runs, list):
        raise CorruptFileError(path, what, "its meta is not a dict or its runs not a list", hint)
    return runs, meta


def run_correction_stack(stack: CorrectionStack, seed: int = 0) -> dict:
    """The runs of ``stack`` in lockstep (``learn.correction.train_corrections``); ``seed`` is
    unused (each run has its own). Returns ``{"runs": [...]}``, one ``run_correction`` result
    per seed, in order, with ``loaded`` (whether it was read back from ``stack.kept``); each
    run's ``wall_s`` is the stack's training clock, as trained.

    With ``stack.kept``, the study's rule for saved runs (``learn.policy.load_or_train``): the
    file's runs when it holds this stack's hash, else the stack is trained and saved there (a
    file of another stack is replaced, logged; a corrupt one stops the run, naming it)."""
    if stack.kept is None:
        return {"runs": [{**r, "loaded": False} for r in _train_stack(stack)]}
    wanted = stack_hash(stack)

    def save(path: Path, runs: list[dict]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"learner": KEPT_LEARNER, "config_hash": wanted, "seeds": list(stack.seeds)}
        saved = {"meta": meta, "runs": runs}
        atomic_write(path, lambda f: torch.save(saved, f), binary=True)

    runs, loaded = load_or_train(
        stack.kept,
        wanted,
        KEPT_LEARNER,
        KEPT_WHAT,
        train=lambda: _train_stack(stack),
        save=save,
        read=lambda runs, meta: runs,
        load=_read_kept,
    )
    if len(runs) != len(stack.seeds):
        raise CorruptFileError(stack.kept, KEPT_WHAT, f"it holds {len(runs)} runs, not one a seed")
    return {"runs": [{**r, "loaded": loaded} for r in runs]}


def sweep_corrections(runs, seeds, executor=None, progress: bool = True, kept=None) -> list[dict]:
    """``run_sweep(runs, seeds, run_correction)``'s rows, in its order, each config's seeds
    trained as one stack (``run_correction_stack``) in a worker process, the costliest stacks
    first (``run_cost``). ``kept``: None, or one file (or None) per config where its stack's
    runs are kept and read back (``CorrectionStack.kept``). A stack that fails marks each of
    its runs ``status="error"`` with its traceback."""
    runs, seeds = list(runs), [int(s) for s in seeds]
    for i, run in enumerate(runs):
        check_type(f"runs[{i}]", run, CorrectionRunConfig)
    kept = [None] * len(runs) if kept is None else list(kept)
    if len(kept) != len(runs):
        raise ValueError(f"kept must give one file (or None) per run: {len(runs)}, got {len(kept)}")
    stacks = [
        CorrectionStack(run, tuple(seeds), None if path is None else str(path))
        for run, path in zip(runs, kept, strict=True)
    ]
    pairs = [[(i, s) for s in seeds] for i in range(len(runs))]
    return run_stacked_sweep(
        runs,
        seeds,
        stacks,
        pairs,
        run_correction_stack,
        executor=executor,
        progress=progress,
        cost=run_cost,
    )


ROUND_OVERHEAD_S = 0.006
"""Seconds a stack's gradient round spends beside its arithmetic (acting, replay, the calls
of autograd and Adam), one thread: ``run_cost``'s fit to notebook 04's stacks
(``docs/performance.md``)."""
FLOPS_PER_S = 45e9
"""A stack's arithmetic rate on one thread of this machine (the same fit)."""


def run_cost(config) -> float:
    """Estimated training seconds of a sweep's config on one thread (``CorrectionStack``: all
    its seeds; ``CorrectionRunConfig``: one run), for ``run_sweep(cost=...)``: the costliest
    start first, so that no worker is left with a long one at the end. A gradient round costs
    ``ROUND_OVERHEAD_S`` plus its arithmetic at ``FLOPS_PER_S``: delta's forward and backward
    on the batch (three passes' worth) and two forwards on the next states, of every run."""
    if isinstance(config, CorrectionStack):
        if config.kept is not None and _kept_is_current(config):
            return 0.0  # read back, not trained
        return _training_seconds(config.run.correction, len(config.seeds))
    if isinstance(config, CorrectionRunConfig):
        return _training_seconds(config.correction, 1)
    return 0.0


def _kept_is_current(stack: CorrectionStack) -> bool:
    """Whether ``stack.kept`` holds this stack's runs (a missing or unreadable file: no)."""
    try:
        meta = load_torch(stack.kept, KEPT_WHAT, keys=("meta",))["meta"]
        return isinstance(meta, dict) and meta.get("config_hash") == stack_hash(stack)
    except (OSError, CorruptFileError):
        return False


def _training_seconds(correction: CorrectionConfig, runs: int) -> float:
    dqn, delivery = correction.dqn, correction.delivery()
    g = delivery.grid
    per_drone = obs_size(correction.obs, g.width, g.height, delivery.f_max)
    widths = [correction.n_agents * per_drone, *dqn.hidden, N_ACTIONS**correction.n_agents]
    macs = sum(a * b for a, b in zip(widths[:-1], widths[1:], strict=False))
    rounds = max(dqn.total_env_steps - dqn.learning_starts, 0) / dqn.train_every
    flops = 2 * 5 * runs * dqn.batch_size * macs
    return rounds * dqn.gradient_steps * (ROUND_OVERHEAD_S + flops / FLOPS_PER_S)


def run_any(config, seed: int) -> dict:
    """The notebook's one run function: a base DQN (``CurriculumRunConfig``) or a correction
    run (``CorrectionRunConfig``)."""
    if isinstance(config, CurriculumRunConfig):
        return run_curriculum(config, seed)
    if isinstance(config, CorrectionRunConfig):
        return run_correction(config, seed)
    raise TypeError(
        f"config must be a CurriculumRunConfig or a CorrectionRunConfig, got {type(config)!r}"
    )


# ----------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class Setting:
    """One curve of Fig. 11 or Fig. 12b."""

    key: str
    """Its name in the results file: ``<map>_n<drones>``, then ``_oracle`` (exact base),
    ``_ppo`` (PPO's base), ``_joint`` (the joint baseline) or ``_lr1e-4``; none for the DQN
    base."""
    label: str
    figure: str
    """"fig11" or "fig12b"."""
    run: CorrectionRunConfig
    kept: str | None = None
    """The file that keeps its runs (``CorrectionStack.kept``), or None: trained each time."""


def base_config(sizes: CorrectionSizes, out_dir) -> CurriculumRunConfig:
    """The 5x5 single-drone DQN (Fig. 11's first curve and the 5x5 corrections' base)."""
    dqn = dataclasses.replace(
        STUDY_DQN,
        total_env_steps=sizes.base_env_steps,
        eval_every=sizes.base_eval_every,
        learning_starts=min(STUDY_DQN.learning_starts, sizes.base_env_steps // 4),
    )
    curriculum = CurriculumConfig(
        dqn=dqn,
        curriculum=False,
        map="delivery_5x5",
        obs="relative",
        eval_tasks=sizes.base_eval_tasks,
        level_eval_tasks=sizes.base_eval_tasks,
        exact_every=1,
    )
    return CurriculumRunConfig(curriculum, out_dir=str(Path(out_dir).resolve()), name=BASE_5X5)


def _dqn(base, steps, every, **changes):
    learning_starts = min(base.learning_starts, steps // 4)
    return dataclasses.replace(
        base, total_env_steps=steps, eval_every=every, learning_starts=learning_starts, **changes
    )


def _base_files(out_dir, base_dir) -> dict:
    """``{(map size, kind): file with {seed}}`` of the bases that are files."""

    def seeded(path):
        return str(path).replace("seed0", "seed{seed}")

    return {
        ("5x5", "dqn"): seeded(policy_path(out_dir, BASE_5X5, 0)),
        ("10x10", "dqn"): seeded(policy_path(base_dir, BASE_10X10, 0)),
        ("10x10", "ppo"): seeded(Path(base_dir).resolve() / "models" / "ppo_seed0.pt"),
    }


def _with_base(key, label, figure, cfg, files, size, kind, kept_dir=None) -> Setting:
    suffix = {"dqn": "", "exact": "_oracle", "ppo": "_ppo"}[kind]
    run = CorrectionRunConfig(cfg, files.get((size, kind)), kind)
    key += suffix
    return Setting(key, f"{label}, {BASE_LABELS[kind]}", figure, run, kept_file(kept_dir, key))


def kept_file(kept_dir, key: str) -> str | None:
    """``<kept_dir>/04_correction_<key>.pt``, or None without a folder."""
    return None if kept_dir is None else str(Path(kept_dir) / f"04_correction_{key}.pt")


def small_correction(sizes: CorrectionSizes, n_agents: int, delta_l2: float, **dqn_changes):
    """A 5x5 correction of ``n_agents`` drones at the profile's ``sizes``."""
    dqn = _dqn(CORRECTION_DQN, sizes.small_env_steps, sizes.small_eval_every, **dqn_changes)
    return CorrectionConfig(
        map="delivery_5x5",
        n_agents=n_agents,
        dqn=dqn,
        delta_l2=delta_l2,
        eval_tasks=sizes.small_eval_tasks,
        validation_tasks=sizes.validation_tasks,
    )


def settings(
    sizes: CorrectionSizes, out_dir, base_dir, delta_l2: float, margin: float = 0.0
) -> list[Setting]:
    """Every correction curve of the notebook at the profile's ``sizes``, with the L2
    coefficient ``delta_l2`` and the trust-region ``margin`` (with ``margin > 0`` the final
    network also scores the plain greedy policy, ``margin_key(0)``): the 5x5 bases under
    ``out_dir/models`` (``base_config``), the 10x10 ones under ``base_dir/models`` (notebook
    05's full-profile networks, committed with the repo); each real base beside the oracle.

    The 10x10 settings with 3 drones keep their runs under ``out_dir/models``
    (``Setting.kept``), as the study keeps its other 10x10 trainings: their networks are small
    (61k parameters a seed). The 5-drone ones (2.1M parameters, 8.5 MB a seed) train every
    time."""
    files = _base_files(out_dir, base_dir)
    kept_dir = Path(out_dir).resolve() / "models"
    policy = dict(margin=margin, margins=(0.0,) if margin > 0 else ())  # plain, at the end
    out = []
    for n in (2, 3, 4):
        cfg = small_correction(sizes, n, delta_l2).with_(**policy)
        for kind in ("dqn", "exact"):
            out.append(_with_base(f"5x5_n{n}", f"{n} drones", "fig11", cfg, files, "5x5", kind))
    fast = small_correction(sizes, 2, delta_l2, lr=1e-4).with_(**policy)
    out.append(
        Setting(
            "5x5_n2_lr1e-4",
            "2 drones, lr 1e-4, DQN base",
            "fig11",
            CorrectionRunConfig(fast, files[("5x5", "dqn")]),
        )
    )
    every = sizes.large_eval_every
    large = dict(
        map="delivery_10x10",
        eval_tasks=sizes.large_eval_tasks,
        validation_tasks=sizes.validation_tasks,
        delta_l2=delta_l2,
    )
    # The paper's 3-drone network on 10x10 is 64x256x64 (Section 6, widened for 5 drones).
    paper = dict(batch_size=128, hidden=(64, 256, 64))
    three = CorrectionConfig(
        n_agents=3,
        dqn=_dqn(CORRECTION_DQN, sizes.large_env_steps, every, **paper),
        **large,
        **policy,
    )
    joint = CorrectionConfig(
        n_agents=3,
        method="joint",
        dqn=_dqn(JOINT_DQN, sizes.large_env_steps, every, **paper),
        **large,
    )
    # The paper widened the network for 5 drones (64x256x64 to 256x1024x2048).
    five = CorrectionConfig(
        n_agents=5,
        dqn=_dqn(
            CORRECTION_DQN, sizes.five_env_steps, every // 2, batch_size=128, hidden=(512, 512)
        ),
        **large,
        **policy,
    )
    for kind in ("dqn", "ppo", "exact"):
        args = ("10x10_n3", "3 drones", "fig12b", three, files, "10x10", kind, kept_dir)
        out.append(_with_base(*args))
    joint_key = "10x10_n3_joint"
    joint_run = CorrectionRunConfig(joint)
    kept = kept_file(kept_dir, joint_key)
    out.append(Setting(joint_key, "3 drones, joint DQN+PER", "fig12b", joint_run, kept))
    for kind in ("dqn", "ppo", "exact"):
        out.append(_with_base("10x10_n5", "5 drones", "fig12b", five, files, "10x10", kind))
    return out


def full_setting(key: str, root, delta_l2: float = DELTA_L2, margin: float = 0.0) -> Setting:
    """The full profile's setting ``key`` (``settings``) on the bases under ``root/models``
    (the committed ones, from the repo root): what the benchmarks time. A ValueError names
    the keys there are."""
    found = {
        s.key: s
        for s in settings(profile_sizes("04_correction", "full"), root, root, delta_l2, margin)
    }
    if key not in found:
        raise ValueError(f"setting must be one of {sorted(found)}, got {key!r}")
    return found[key]


def tuning_settings(sizes: CorrectionSizes, out_dir) -> list[CorrectionRunConfig]:
    """The tuning runs: 5x5 with 3 drones on the DQN and the exact base, for each coefficient
    of ``DELTA_L2_SPACE`` (run on ``sizes.tuning_seeds``); each run's kept network is also
    scored at every margin of ``MARGIN_SPACE``."""
    files = _base_files(out_dir, out_dir)
    return [
        CorrectionRunConfig(
            small_correction(sizes, 3, l2).with_(margins=MARGIN_SPACE),
            files.get(("5x5", kind)),
            kind,
        )
        for l2 in DELTA_L2_SPACE
        for kind in ("dqn", "exact")
    ]


def tuning_protocol(sizes: CorrectionSizes, tuning_seeds, seeds) -> TuningProtocol:
    """The declared search for the L2 coefficient and the trust-region margin: every pair of
    ``DELTA_L2_SPACE`` x ``MARGIN_SPACE``; a trial's score on a tuning seed is the paired gain
    of the run's kept network over the decomposition (its row minus step 0, on the same tasks
    and draws; the network is kept on the validation tasks), averaged over the DQN and the
    exact base; the best mean over the tuning seeds wins, the earlier trial (the smaller
    coefficient, then the smaller margin) on a tie."""
    return TuningProtocol(
        claim="delta_l2",
        space={"delta_l2": DELTA_L2_SPACE, "margin": MARGIN_SPACE},
        budget=(
            f"{sizes.small_env_steps:,} env steps of a 5x5 3-drone correction per base and "
            "tuning seed; each margin scores the same kept network"
        ),
        metric=(
            "paired gain of the kept network over the decomposition, mean of the DQN and the "
            "exact base"
        ),
        tuning_seeds=tuple(tuning_seeds),
        seeds=tuple(seeds),
    )


def tuning_description(runs: list[CorrectionRunConfig], base: CurriculumRunConfig) -> dict:
    """What the tuning record's key hashes beside the protocol: every tuning run's config and
    base kind, and the 5x5 base networks' config (paths left out: a clone elsewhere reuses it)."""
    return {
        "runs": [{"correction": r.correction.to_dict(), "base": r.base_kind} for r in runs],
        "base_5x5": base.curriculum.hash(),
    }


def tuning_record(protocol: TuningProtocol, configs: list[CorrectionRunConfig], rows) -> dict:
    """The tuning record of ``protocol`` (``study.tuning``; ``metrics.tuning.delta_l2``) from
    ``run_sweep(configs, protocol.tuning_seeds, run_any)``'s rows, each run scored at every
    margin of the space; each trial also keeps ``by_base``, its paired gain per base and seed."""
    gains: dict = {}  # (delta_l2, margin, base) -> {seed: gain}
    for row in rows:
        run = configs[row["config_index"]]
        log = row["log"]
        for margin in protocol.space["margin"]:
            key = (run.correction.delta_l2, margin, run.base_kind)
            gain = row["kept"][margin_key(margin)] - log[0]["ratio_to_optimum"]
            gains.setdefault(key, {})[int(row["seed"])] = float(gain)
    kinds = sorted({run.base_kind for run in configs})
    by_trial = []
    for trial in protocol.trials():
        by_base = {}
        for kind in kinds:
            per_seed = gains.get((trial["delta_l2"], trial["margin"], kind), {})
            missing = [s for s in protocol.tuning_seeds if s not in per_seed]
            if missing:
                raise ValueError(f"no tuning run of {trial} on the {kind} base, seeds {missing}")
            by_base[kind] = [per_seed[s] for s in protocol.tuning_seeds]
        by_trial.append(by_base)
    scores = [np.mean(list(b.values()), axis=0) for b in by_trial]
    record = protocol.record(scores)
    for trial, by_base in zip(record["trials"], by_trial, strict=True):
        trial["by_base"] = by_base
    return record


# ---------------------------------------------------------------------------- summaries
def curves_of(rows: list[dict]) -> dict:
    """One setting's learning curves as the results file keeps them (``metrics.curves``):
    ``bellman_updates`` and ``ratio_to_optimum``, one list per run."""
    return {
        key: [[row[key] for row in r["log"]] for r in rows]
        for key in ("bellman_updates", "ratio_to_optimum")
    }


def corrected_ratio_at(curves: dict, exact: list[float], x: float):
    """(mean, lo, hi) over runs of the corrected ratio at ``x`` Bellman updates: each run's
    exact decomposition ratio (``exact``) plus its paired gain by then (its rollout curve at
    ``x`` minus its step 0). None when a run stopped before ``x``."""
    values = []
    runs = zip(curves["bellman_updates"], curves["ratio_to_optimum"], exact, strict=True)
    for xs, ys, start_exact in runs:
        if xs[-1] < x:
            return None
        values.append(start_exact + float(np.interp(x, xs, ys)) - ys[0])
    return mean_ci95(values)


def triple(entry: dict) -> tuple[float, float, float]:
    """``(mean, lo, hi)`` of a ``{"mean", "ci95"}`` summary, as the verdict rules take it."""
    return (entry["mean"], *entry["ci95"])


def other_bases(summaries: dict, prefix: str) -> dict:
    """``{base label: (corrected ratio, gain)}`` of the oracle and PPO settings of ``prefix``
    (a DQN-base setting's key) among ``summaries``: the verdict notes' other bases."""
    out = {}
    for suffix, kind in (("_oracle", "exact"), ("_ppo", "ppo")):
        if prefix + suffix in summaries:
            s = summaries[prefix + suffix]
            out[BASE_LABELS[kind]] = (triple(s["corrected_ratio"]), triple(s["gain"]))
    return out


def updates_to_final_level(log: list[dict], fraction=0.95, y_key="ratio_to_optimum"):
    """Bellman updates of the first row at ``fraction`` of the run's final level or above; None
    when the final level is not positive (a fraction of it means nothing)."""
    final = log[-1][y_key]
    if not final > 0:
        return None
    hit = steps_to_threshold(log, fraction * final, y_key, keys=("bellman_updates",))
    return None if hit is None else int(hit["bellman_updates"])


def _ci(values) -> dict:
    mean, lo, hi = mean_ci95(values)
    return {"mean": mean, "ci95": [lo, hi], "values": [float(v) for v in values]}


def setting_summary(rows: list[dict], y_key: str = "ratio_to_optimum") -> dict:
    """One setting's numbers over its seeds (``run_correction`` rows), for each run's kept
    network (``learn.correction.train_correction``): the decomposition alone (exact and by
    rollouts; None for the joint baseline), the kept network's greedy ratio (``final_ratio``),
    its paired gain over the decomposition (its row minus step 0, on the same tasks and random
    draws), the share of the decomposition's gap to the optimum that the gain closes, the Bellman
    updates of the kept rows and to 95% of the final level, the budget and the training wall
    time (as trained; ``loaded`` says which runs were read back); each with its 95% interval.
    With a base, ``corrected_ratio`` is the decomposition's exact ratio plus the paired gain (a
    control variate: the corrected policy's ratio without the rollouts' noise in the
    decomposition's part). ``last`` gives the same three numbers for the last network.
    ``y_key``: the kept row's ratio to summarize (``margin_key(0)``: the plain greedy policy
    of a run scored under a trust region, ``CorrectionConfig.margins``)."""
    if not rows:
        raise ValueError("setting_summary needs at least one run")
    logs = [r["log"] for r in rows]
    start = [log[0]["ratio_to_optimum"] for log in logs]
    plain = y_key == "ratio_to_optimum"  # another policy's ratio is scored on the kept row only
    out = {
        "seeds": [int(r["seed"]) for r in rows],
        "final_ratio": _ci([r["kept"][y_key] for r in rows]),
        "wall_s": _ci([r["wall_s"] for r in rows]),
        "loaded": [bool(r.get("loaded", False)) for r in rows],
        "bellman_updates": int(min(r["bellman_updates"] for r in rows)),
        "kept_bellman_updates": [int(r["kept"]["bellman_updates"]) for r in rows],
        "updates_to_95pct_of_final": [updates_to_final_level(log) for log in logs]
        if plain
        else None,
        "decomposition": None,
        "gain": None,
        "gap_closed": None,
        "corrected_ratio": None,
        "last": {"final_ratio": _ci([log[-1][y_key] for log in logs])} if plain else None,
    }
    if rows[0]["decomposition"] is not None:
        exact = [r["decomposition"]["exact_ratio_to_optimum"] for r in rows]
        out["decomposition"] = {
            "exact_ratio": _ci(exact),
            "rollout_ratio": _ci(start),
        }

        def paired(final):
            gains = np.subtract(final, start)
            # E[rollout(corrected) - rollout(decomposition)] on the same draws is the exact
            # difference of their values, so the exact decomposition plus the paired gain is an
            # unbiased estimate of the corrected policy's ratio without the rollouts' own noise.
            return _ci(gains), _ci(np.add(exact, gains))

        out["gain"], out["corrected_ratio"] = paired([r["kept"][y_key] for r in rows])
        gaps = [1.0 - s for s in start]
        out["gap_closed"] = _ci(
            [g / gap for g, gap in zip(out["gain"]["values"], gaps, strict=True)]
        )
        if plain:
            last = out["last"]
            last["gain"], last["corrected_ratio"] = paired([log[-1][y_key] for log in logs])
    return out
