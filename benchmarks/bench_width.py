"""What a narrower drone network can hold: notebook 05's upper-bound bench at each width.

The bench (``learn.bench``: classification onto the exact optimal moves on uniform states,
notebook 05's long fit, ``study.profiles.bench_configs("full")[-1]``) says what a network can
represent of the optimal drone policy. The study's actor is a (256, 256) ``QNetwork``; a
narrower one trains PPO faster per env step (``benchmarks/ppo_levers.py``'s
``lr8e-3_actor128``), and this script checks whether it can still hold a policy near the
optimum. Each width is fitted with the same tasks, states and steps, one after another, and
scored exactly on the bench's held-out tasks and on the 1000 tasks the drone policy's figures
are scored on (notebook 05's policy tasks of seed 0, ``POLICY_TASK_SEED``), so that the bound
and the policy meet on the same tasks; ``--seeds`` repeats it on other seeds (each its own
tasks, states and init), since one fit's score moves with the seed and with the CPU's float
rounding.

Run: ``python benchmarks/bench_width.py [--widths 256 128] [--seeds 0] [--threads 2]`` (about
5 min a fit at 256 on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from dronelib.env.delivery import DeliveryConfig
from dronelib.learn.bench import exact_targets, fit_exact
from dronelib.learn.diagnostics import exact_scorer
from dronelib.study.profiles import bench_configs, sizes

POLICY_TASK_SEED = 1000
"""Seed of notebook 05's policy tasks for its seed 0 (its ``POLICY_SEED = seed + 1000``): the
tasks of ``metrics.policy``, the drone policy's ratio to the optimum."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[256, 128])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    delivery = DeliveryConfig()
    base = bench_configs("full")[-1]
    n_tasks = sizes("05_curriculum", "full").policy_tasks
    policy_tasks = exact_scorer(delivery, n_tasks, POLICY_TASK_SEED)
    print(
        f"bench: {base.loss} on {base.states} states, {base.gradient_steps:,} steps of "
        f"{base.batch_size}, {base.train_tasks} training and {base.eval_tasks} held-out tasks"
    )
    for seed in args.seeds:
        targets = exact_targets(dataclasses.replace(base, seed=seed), delivery)
        for width in args.widths:
            config = dataclasses.replace(base, hidden=(width, width), seed=seed)
            result = fit_exact(config, delivery, targets=targets)
            last, on_policy_tasks = result.log[-1], policy_tasks(result.network)
            print(
                f"seed {seed}, hidden ({width}, {width}): ratio to optimum "
                f"{last['ratio_to_optimum']:.4f} (regret {last['regret_mean']:.4f}) on the "
                f"bench's held-out tasks, {on_policy_tasks['ratio_to_optimum']:.4f} (regret "
                f"{on_policy_tasks['regret_mean']:.4f}) on the policy's; {result.wall_s:.0f} s",
                flush=True,
            )


if __name__ == "__main__":
    main()
