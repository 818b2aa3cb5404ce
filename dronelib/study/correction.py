"""Notebook 04's runs and summaries: deep correction on 5x5 (Fig. 11) and 10x10 (Fig. 12b).

- The base of the 5x5 corrections is a single-drone DQN on the 5x5 map
  (``CurriculumConfig(curriculum=False, map="delivery_5x5")``), trained here and kept under
  ``models/dqn_plain5x5_seed<s>.pt`` (``learn.curriculum.load_or_train``).
- The base of the 10x10 corrections is notebook 05's curriculum DQN,
  ``models/dqn_curriculum_seed<s>.pt``: the study's drone policy is PPO's, whose files keep no
  Q-values (its critic is not saved), and a decomposition needs a Q-network.
- Every setting (``SETTINGS``) is a ``CorrectionRunConfig``; ``run_any`` is the one function
  the notebook's sweeps send to worker processes (a base run or a correction run).
- ``setting_summary`` turns one setting's runs into the numbers of the results file.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronelib.common.checks import check_type
from dronelib.common.stats import mean_ci95
from dronelib.learn.correction import (
    CORRECTION_DQN,
    JOINT_DQN,
    CorrectionConfig,
    train_correction,
)
from dronelib.learn.curriculum import (
    STUDY_DQN,
    CurriculumConfig,
    CurriculumRunConfig,
    policy_path,
    read_policy,
    run_curriculum,
)
from dronelib.study.curves import steps_to_threshold
from dronelib.study.profiles import CorrectionSizes

BASE_5X5 = "plain5x5"
"""The 5x5 base networks' name in ``models/dqn_<name>_seed<s>.pt``."""
BASE_10X10 = "curriculum"
"""Notebook 05's curriculum DQN, the base of the 10x10 corrections."""
PAPER_UPDATES = {3: 2e6, 5: 3.5e7}
"""The paper's Bellman updates to convergence on 10x10 (C6: < 2e6 with 3 drones; C7: about
3.5e7 with 5)."""


@dataclass(frozen=True)
class CorrectionRunConfig:
    """One run of notebook 04's sweep (``run_correction``)."""

    correction: CorrectionConfig
    """The run; its ``dqn.seed`` is replaced by the sweep's seed."""
    base: str | None = None
    """The single-drone network's file with ``{seed}`` for the run's seed (a ``save_policy``
    file, read by ``learn.curriculum.read_policy``); None for the joint baseline."""

    def __post_init__(self):
        check_type("correction", self.correction, CorrectionConfig)
        if self.base is not None:
            check_type("base", self.base, str)
            if "{seed}" not in self.base:
                raise ValueError(f"base must contain '{{seed}}', got {self.base!r}")
        if (self.base is None) != (self.correction.method == "joint"):
            raise ValueError("base is needed for method='correction' and unused for 'joint'")

    def base_path(self, seed: int) -> Path:
        return Path(self.base.replace("{seed}", str(int(seed))))


def run_correction(config: CorrectionRunConfig, seed: int) -> dict:
    """One correction (or joint-DQN) run for ``dronelib.study.sweeps.run_sweep``: the result of
    ``learn.correction.train_correction`` with seed ``seed``, on base network seed ``seed``.

    A missing base file raises FileNotFoundError naming it and the notebook that makes it.
    """
    cfg = config.correction.with_(dqn={"seed": int(seed)})
    single = None
    if config.base is not None:
        path = config.base_path(seed)
        if not path.exists():
            raise FileNotFoundError(
                f"the base network {path} is missing: notebook 04 trains the 5x5 ones and "
                "notebook 05 the 10x10 curriculum DQN (models/dqn_curriculum_seed<s>.pt)"
            )
        single, _ = read_policy(path)
    return train_correction(cfg, single)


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
    """Its name in the results file."""
    label: str
    figure: str
    """"fig11" or "fig12b"."""
    run: CorrectionRunConfig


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
        eval_tasks=sizes.small_eval_tasks,
        level_eval_tasks=sizes.small_eval_tasks,
        exact_every=1,
    )
    return CurriculumRunConfig(curriculum, out_dir=str(Path(out_dir).resolve()), name=BASE_5X5)


def settings(sizes: CorrectionSizes, out_dir, base_dir) -> list[Setting]:
    """Every correction curve of the notebook at the profile's ``sizes``: the 5x5 bases under
    ``out_dir/models`` (``base_config``), the 10x10 ones under ``base_dir/models`` (notebook 05's
    full-profile networks, committed with the repo)."""
    small_base = str(policy_path(out_dir, BASE_5X5, 0)).replace("seed0", "seed{seed}")
    large_base = str(policy_path(base_dir, BASE_10X10, 0)).replace("seed0", "seed{seed}")

    def dqn(base, steps, every, **changes):
        learning_starts = min(base.learning_starts, steps // 4)
        return dataclasses.replace(
            base,
            total_env_steps=steps,
            eval_every=every,
            learning_starts=learning_starts,
            **changes,
        )

    small = dict(map="delivery_5x5", eval_tasks=sizes.small_eval_tasks)
    large = dict(map="delivery_10x10", eval_tasks=sizes.large_eval_tasks)
    out = []
    for n in (2, 3, 4):
        cfg = CorrectionConfig(
            n_agents=n,
            dqn=dqn(CORRECTION_DQN, sizes.small_env_steps, sizes.small_eval_every),
            **small,
        )
        out.append(
            Setting(f"5x5_n{n}", f"{n} drones", "fig11", CorrectionRunConfig(cfg, small_base))
        )
    fast = CorrectionConfig(
        n_agents=2,
        dqn=dqn(CORRECTION_DQN, sizes.small_env_steps, sizes.small_eval_every, lr=1e-4),
        **small,
    )
    out.append(
        Setting(
            "5x5_n2_lr1e-4", "2 drones, lr 1e-4", "fig11", CorrectionRunConfig(fast, small_base)
        )
    )
    every = sizes.large_eval_every
    three = CorrectionConfig(
        n_agents=3,
        dqn=dqn(CORRECTION_DQN, sizes.large_env_steps, every, batch_size=128),
        **large,
    )
    joint = CorrectionConfig(
        n_agents=3,
        method="joint",
        dqn=dqn(JOINT_DQN, sizes.large_env_steps, every, batch_size=128),
        **large,
    )
    # The paper widened the network for 5 drones (64x256x64 to 256x1024x2048).
    five = CorrectionConfig(
        n_agents=5,
        dqn=dqn(
            CORRECTION_DQN, sizes.five_env_steps, every // 2, batch_size=128, hidden=(512, 512)
        ),
        **large,
    )
    out += [
        Setting(
            "10x10_n3",
            "3 drones, deep correction",
            "fig12b",
            CorrectionRunConfig(three, large_base),
        ),
        Setting("10x10_n3_joint", "3 drones, joint DQN+PER", "fig12b", CorrectionRunConfig(joint)),
        Setting(
            "10x10_n5", "5 drones, deep correction", "fig12b", CorrectionRunConfig(five, large_base)
        ),
    ]
    return out


# ---------------------------------------------------------------------------- summaries
def value_at(log: list[dict], x: float, x_key="bellman_updates", y_key="ratio_to_optimum"):
    """``y_key`` interpolated at ``x`` along a run's log; None when the run stopped before."""
    xs = np.array([row[x_key] for row in log], np.float64)
    if xs[-1] < x:
        return None
    return float(np.interp(x, xs, [row[y_key] for row in log]))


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


def setting_summary(rows: list[dict]) -> dict:
    """One setting's numbers over its seeds (``run_correction`` rows): the decomposition alone
    (exact and by rollouts; None for the joint baseline), the final greedy ratio, the paired gain
    over the decomposition (final minus step 0, on the same tasks and random draws), the share of
    the decomposition's gap to the optimum that the gain closes, the Bellman updates to 95% of the
    final level, the budget and the training wall time; each with its 95% interval."""
    if not rows:
        raise ValueError("setting_summary needs at least one run")
    logs = [r["log"] for r in rows]
    final = [log[-1]["ratio_to_optimum"] for log in logs]
    start = [log[0]["ratio_to_optimum"] for log in logs]
    out = {
        "seeds": [int(r["seed"]) for r in rows],
        "final_ratio": _ci(final),
        "wall_s": _ci([r["wall_s"] for r in rows]),
        "bellman_updates": int(min(r["bellman_updates"] for r in rows)),
        "updates_to_95pct_of_final": [updates_to_final_level(log) for log in logs],
        "decomposition": None,
        "gain": None,
        "gap_closed": None,
    }
    if rows[0]["decomposition"] is not None:
        exact = [r["decomposition"]["exact_ratio_to_optimum"] for r in rows]
        gains = np.subtract(final, start)
        gaps = [1.0 - s for s in start]
        out["decomposition"] = {
            "exact_ratio": _ci(exact),
            "rollout_ratio": _ci(start),
        }
        out["gain"] = _ci(gains)
        out["gap_closed"] = _ci([g / gap for g, gap in zip(gains, gaps, strict=True)])
    return out
