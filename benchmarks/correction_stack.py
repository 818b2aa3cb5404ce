"""Notebook 04's seeds in lockstep: one setting's correction runs as one stack against the same
runs one at a time.

Setup: ``study.correction.settings`` at the full profile with the default L2 coefficient, one
setting (``--setting``, default ``10x10_n3``: 3 drones on the curriculum-DQN base, the paper's
64x256x64 delta), ``--seeds`` seeds (default 5, as notebook 04 runs each setting),
``--env-steps`` env steps each (default 16,500, a quarter of the full run), 200 evaluation
tasks, no validation tasks, one log row at the end, one thread. Prints the training wall time
(evaluations excluded) of the single runs (their sum) and of the stack, and each side's mean
final ratio to the optimum (the same runs to float rounding, so nearly the same figure).

Run: ``python benchmarks/correction_stack.py [--setting 10x10_n3] [--seeds 5] [--env-steps
16500]`` from the repo root (the committed bases). Not part of ``make bench``.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from dronelib.study.correction import (
    CorrectionStack,
    full_setting,
    run_correction,
    run_correction_stack,
)
from dronelib.study.pipeline import REPO_ROOT


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--setting", default="10x10_n3")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--env-steps", type=int, default=16_500)
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        run = full_setting(args.setting, REPO_ROOT).run
    except ValueError as error:
        parser.error(f"--{error}")
    steps = args.env_steps
    dqn = dict(total_env_steps=steps, eval_every=steps, learning_starts=min(2_000, steps // 4))
    correction = run.correction.with_(dqn=dqn, eval_tasks=200, validation_tasks=0, margins=())
    run = type(run)(correction, run.base, run.base_kind)
    seeds = tuple(range(args.seeds))
    run_correction(run, 0)  # warm: the tasks' optimum and the decomposition's scores, per process
    single = [run_correction(run, s) for s in seeds]
    stack = run_correction_stack(CorrectionStack(run, seeds))["runs"]
    for label, runs, wall in (
        ("one at a time", single, sum(r["wall_s"] for r in single)),
        ("one stack", stack, stack[0]["wall_s"]),
    ):
        final = np.mean([r["final"]["ratio_to_optimum"] for r in runs])
        print(
            f"{args.setting}, {len(seeds)} seeds x {steps:,} env steps, {label}: training "
            f"{wall:.1f} s, mean final ratio {final:.4f}"
        )


if __name__ == "__main__":
    main()
