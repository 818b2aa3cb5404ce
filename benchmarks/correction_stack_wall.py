"""One of notebook 04's lockstep stacks at a short budget, with everything around its training:
the base's exact scoring, the log rows' rollouts, the choice of the kept network. For A/B runs
of ``learn.correction`` and ``solve.single_drone`` (run it at two commits).

Setup: ``study.correction.full_setting`` (``--setting``, default ``10x10_n5_oracle``: 5 drones on
the exact base) with the tuned L2 coefficient and margin of ``models/04_correction_tuning.json``,
seeds 0-4 as one stack (``study.correction.run_correction_stack``), ``--env-steps`` env steps
(default 2,560) with a log row every half of them (three rows, as the full run logs its 5-drone
settings), the full profile's 1,000 evaluation and 500 validation tasks, one thread, in a fresh
process (every task is solved anew). Below the learner's ``learning_starts`` (2,000 env steps)
no gradient step is taken, so every row has delta = 0. Prints the stack's wall time, its
training clock (evaluations excluded) and each run's final ratio to the optimum (which an A/B
that changes no number keeps).

Run: ``python benchmarks/correction_stack_wall.py [--setting 10x10_n5_oracle] [--env-steps
2560]`` from the repo root (the committed bases). Not part of ``make bench``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import torch

from dronelib.study.correction import CorrectionStack, full_setting, run_correction_stack
from dronelib.study.pipeline import REPO_ROOT


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--setting", default="10x10_n5_oracle")
    parser.add_argument("--env-steps", type=int, default=2_560)
    args = parser.parse_args()
    if args.env_steps < 2:
        parser.error("--env-steps must be >= 2")
    torch.set_num_threads(1)
    record = json.loads((REPO_ROOT / "models" / "04_correction_tuning.json").read_text())
    chosen = record["record"]["chosen"]
    try:
        run = full_setting(args.setting, REPO_ROOT, chosen["delta_l2"], chosen["margin"]).run
    except ValueError as error:
        parser.error(f"--{error}")
    steps = args.env_steps
    dqn = dict(total_env_steps=steps, eval_every=steps // 2)
    run = dataclasses.replace(run, correction=run.correction.with_(dqn=dqn))
    started = time.perf_counter()
    runs = run_correction_stack(CorrectionStack(run, tuple(range(5))))["runs"]
    finals = [round(r["log"][-1]["ratio_to_optimum"], 6) for r in runs]
    print(
        f"{args.setting}, 5 seeds, {steps:,} env steps: {time.perf_counter() - started:.1f} s "
        f"(training {runs[0]['wall_s']:.1f} s), final ratios {finals}"
    )


if __name__ == "__main__":
    main()
