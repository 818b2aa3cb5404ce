"""C8's tuning protocol: the curriculum and plain DQN (notebook 05), tuned alike.

The paper gives no learning rate or target period for Fig. 13. Each arm (``ARMS``: the
curriculum, and plain DQN on level 3 from scratch) gets its own ``TuningProtocol`` over the
same grid (``C8_SPACE``), on the same tuning seeds, for the same env steps per run, scored by
the same metric: the final greedy policy's exact value over the exact optimum on *validation*
level-3 tasks (drawn ``VALIDATION_SEED_OFFSET`` above the evaluation tasks' seed, so the tasks
that decide C8 never choose a setting). So neither side gets more tuning than the other.

``tune_c8`` runs both arms' trials in one sweep (the workers stay busy) and keeps each arm's
record in ``models/05_c8_tuning_<arm>.json`` through ``tuning.load_or_tune``; each tuning run's
network is kept under ``runs_dir`` (not committed), so an interrupted tuning resumes where it
stopped. ``reported_runs`` gives the runs that decide C8: each arm's chosen settings on the
reported seeds, kept under ``models/`` as ``run_name`` says.
"""

from __future__ import annotations

from pathlib import Path

from dronelib.common.checks import check_type
from dronelib.learn.curriculum import (
    STUDY_DQN,
    CurriculumConfig,
    CurriculumRunConfig,
    run_curriculum,
)
from dronelib.study.tuning import TuningProtocol, check_knobs, grid, load_or_tune, trial_scores

C8_SPACE = {
    "lr": (STUDY_DQN.lr, 1.5e-3),
    "target_update_every": (STUDY_DQN.target_update_every, 250),
}
"""The DQN knobs Fig. 13 leaves open and the values both arms try (C5's grid): Adam's learning
rate and gradient steps between target updates; the first of each is ``STUDY_DQN``'s, the
settings notebook 05 used before it was tuned (``C8_HAND_SET``)."""

C8_HAND_SET = grid(C8_SPACE)[0]
"""Notebook 05's former settings, set by hand (kept to show what the choice does)."""

ARMS = {"curriculum": True, "plain": False}
"""Each arm's run name and its ``CurriculumConfig.curriculum``."""

VALIDATION_SEED_OFFSET = 500
"""The tuning runs' ``eval_seed`` is the evaluation tasks' plus this: other level-3 tasks (and
other promotion tasks, ``eval_seed + level``) than the ones C8 is judged on."""


def arm_config(base: CurriculumConfig, arm: str, settings: dict) -> CurriculumConfig:
    """``base`` as arm ``arm`` (``ARMS``) with one trial's ``settings`` (``C8_SPACE``'s knobs)."""
    check_type("base", base, CurriculumConfig)
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {list(ARMS)}, got {arm!r}")
    check_knobs(settings, C8_SPACE)
    changes = {
        "lr": float(settings["lr"]),
        "target_update_every": int(settings["target_update_every"]),
    }
    return base.with_(curriculum=ARMS[arm], dqn=changes)


def c8_protocol(arm: str, base: CurriculumConfig, tuning_seeds, seeds) -> TuningProtocol:
    """Arm ``arm``'s protocol: ``C8_SPACE``, ``base``'s budget, the validation metric."""
    return TuningProtocol(
        f"C8 {arm}",
        C8_SPACE,
        budget=f"{base.dqn.total_env_steps:,} env steps per run (all levels)",
        metric=(
            "final greedy policy's exact value / optimum on validation level-3 tasks "
            f"(eval_seed + {VALIDATION_SEED_OFFSET}), mean over the tuning seeds"
        ),
        tuning_seeds=tuple(int(s) for s in tuning_seeds),
        seeds=tuple(int(s) for s in seeds),
    )


def run_name(arm: str, settings: dict) -> str:
    """The file name of an arm's reported run (``models/dqn_<name>_seed<s>.pt``): the arm's
    own name under ``C8_HAND_SET`` (the files notebook 05 kept before tuning), else
    ``<arm>_trial<k>``, ``k`` the settings' index in the protocol's grid."""
    if dict(settings) == C8_HAND_SET:
        return arm
    return f"{arm}_trial{grid(C8_SPACE).index(dict(settings))}"


def tune_c8(
    base: CurriculumConfig, tuning_seeds, seeds, models_dir, runs_dir, run_sweep_fn
) -> dict[str, tuple[dict, bool]]:
    """``{arm: (record, loaded)}``: each arm's tuning record, read back from
    ``models_dir/05_c8_tuning_<arm>.json`` when it holds this very protocol and these runs,
    else made by one ``run_sweep_fn(runs, tuning_seeds, run_curriculum)`` over both arms'
    trials (the runs kept under ``runs_dir``) and written there. A failed run stops with its
    traceback."""
    validation = base.with_(eval_seed=base.eval_seed + VALIDATION_SEED_OFFSET)
    protocols = {arm: c8_protocol(arm, base, tuning_seeds, seeds) for arm in ARMS}
    trials = protocols["curriculum"].trials()
    runs = {
        arm: [
            CurriculumRunConfig(
                arm_config(validation, arm, settings), out_dir=str(runs_dir), name=f"{arm}_trial{k}"
            )
            for k, settings in enumerate(trials)
        ]
        for arm in ARMS
    }
    records: dict[str, dict] = {}

    def sweep(arm: str) -> dict:
        if not records:  # the first arm that needs tuning runs both arms' trials at once
            flat = [run for arm_runs in runs.values() for run in arm_runs]
            rows = run_sweep_fn(flat, list(tuning_seeds), run_curriculum)
            n, per_arm = len(tuning_seeds), len(trials) * len(tuning_seeds)
            for a, name in enumerate(ARMS):
                scores = trial_scores(
                    rows[a * per_arm : (a + 1) * per_arm],
                    len(trials),
                    n,
                    lambda r: r["final"]["exact_ratio_to_optimum"],
                    "C8",
                )
                records[name] = protocols[name].record(scores)
        return records[arm]

    out = {}
    for arm in ARMS:
        described = {"runs": [run.curriculum.to_dict() for run in runs[arm]]}
        path = Path(models_dir) / f"05_c8_tuning_{arm}.json"
        out[arm] = load_or_tune(protocols[arm], described, path, lambda arm=arm: sweep(arm))
    return out


def reported_runs(base: CurriculumConfig, chosen: dict[str, dict], out_dir) -> list:
    """The runs that decide C8: one ``CurriculumRunConfig`` per arm of ``chosen`` (arm ->
    settings), in ``ARMS``' order, kept under ``out_dir/models`` by ``run_name``."""
    return [
        CurriculumRunConfig(
            arm_config(base, arm, chosen[arm]),
            out_dir=str(out_dir),
            name=run_name(arm, chosen[arm]),
        )
        for arm in ARMS
        if arm in chosen
    ]
