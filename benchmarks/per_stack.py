"""Notebook 03's Fig. 10 runs in lockstep: what one stack of prioritized runs costs.

Setup: the C3 settings chosen by the tuning protocol (``models/03_per_c3_tuning.json``), the six
alphas of ``study.per.ALPHAS`` x ``--seeds`` seeds (default 5: 30 runs, one stack, as a worker
of notebook 03's full run gets), each ``--env-steps`` env steps (default 6,000 of the full
48,000), scored exactly every 1,000, one thread. Prints the stack's wall time, its gradient
rounds per second, and the mean final exact return (which an A/B that changes no number keeps).

Run: ``python benchmarks/per_stack.py [--env-steps N] [--seeds N]`` from the repo root; for an
A/B, at each commit (``PYTHONPATH=<a worktree of it>``). Not part of ``make bench``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from dronelib.study import per
from dronelib.study.pipeline import REPO_ROOT
from dronelib.study.rendezvous import rendezvous_stacks, run_rendezvous_stack


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-steps", type=int, default=6_000)
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    record = json.loads((REPO_ROOT / "models" / "03_per_c3_tuning.json").read_text())
    chosen = record["record"]["chosen"]
    configs = per.alpha_configs(chosen, per.ALPHAS, args.env_steps, 1_000)
    (stack,), _ = rendezvous_stacks(configs, list(range(args.seeds)))
    started = time.perf_counter()
    runs = run_rendezvous_stack(stack)["runs"]
    wall = time.perf_counter() - started
    rounds = runs[0]["log"][-1]["gradient_steps"]
    finals = [r["log"][-1]["exact_return"] for r in runs]
    print(
        f"{len(runs)} runs, {args.env_steps:,} env steps each: {wall:.1f} s, "
        f"{rounds / wall:,.0f} gradient rounds/s, mean final exact return {np.mean(finals):.6f}"
    )


if __name__ == "__main__":
    main()
