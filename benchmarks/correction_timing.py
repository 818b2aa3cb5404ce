"""The training time of one notebook-04 correction at a short budget: what a gradient step of
deep correction costs, for A/B runs of ``learn.correction`` (run it at two commits).

Setup: ``study.correction.settings`` at the full profile with the default L2 coefficient, one
setting (``--setting``, default ``10x10_n3``: 3 drones on the curriculum-DQN base, the paper's
64x256x64 delta), ``--env-steps`` env steps (default 8,250, one log interval), seed 0, 200
evaluation tasks, one thread. Prints the training wall time (evaluations excluded), the Bellman
updates and the final ratio to the optimum (which an A/B that changes no number keeps).

Run: ``python benchmarks/correction_timing.py [--setting 10x10_n3] [--env-steps 8250]`` from the
repo root (the committed bases). Not part of ``make bench``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from dronelib.learn.correction import train_correction
from dronelib.study.correction import full_setting
from dronelib.study.pipeline import REPO_ROOT


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--setting", default="10x10_n3")
    parser.add_argument("--env-steps", type=int, default=8_250)
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        run = full_setting(args.setting, REPO_ROOT).run
    except ValueError as error:
        parser.error(f"--{error}")
    steps = args.env_steps
    config = run.correction.with_(
        eval_tasks=200, dqn=dict(total_env_steps=steps, eval_every=steps, seed=0)
    )
    single = dataclasses.replace(run, correction=config).single(0)
    started = time.perf_counter()
    out = train_correction(config, single)
    print(
        f"{args.setting}: training {out['wall_s']:.2f} s ({time.perf_counter() - started:.1f} s "
        f"with setup and evaluation), {out['bellman_updates']:,} Bellman updates, final ratio "
        f"{out['final']['ratio_to_optimum']:.4f}"
    )


if __name__ == "__main__":
    main()
