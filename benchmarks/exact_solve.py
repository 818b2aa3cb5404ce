"""Exact single-drone solves (``solve.single_drone.SingleDroneModel.q_values``), or with
``--evaluate`` exact policy evaluations (``SingleDroneModel.evaluate`` of a random policy
table): seconds per task against the number of tasks solved in one call.

Every exact figure of the study goes through this backward induction: the evaluation tasks'
optima, the exact scoring of greedy policies, and notebook 04's exact bases
(``learn.exact_q.TabularQ``), which meet new tasks a few at a time while they train. Setup: the
study's 10x10 map (``--map``), K random tasks (packet apart from its delivery point) per call,
one warm-up call first, one thread. Policy evaluation scores every greedy network exactly
(``learn.policy.greedy_policy_values``) and gives notebook 04's ``Q^pi`` of PPO.

Prints one line per K: the call's seconds and milliseconds per task.

Run: ``python benchmarks/exact_solve.py [--map delivery_10x10] [--tasks 1 4 16 64 256 1000]
[--evaluate]`` (about 10 s; 30 s with ``--evaluate``).
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np
import torch

from dronelib.env.delivery import DeliveryConfig
from dronelib.solve.single_drone import SingleDroneModel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="delivery_10x10")
    parser.add_argument("--tasks", type=int, nargs="+", default=(1, 4, 16, 64, 256, 1000))
    parser.add_argument(
        "--evaluate", action="store_true", help="time the evaluation of a random policy table"
    )
    args = parser.parse_args()
    if min(args.tasks) < 1:
        parser.error("--tasks must be >= 1")
    torch.set_num_threads(1)
    config = DeliveryConfig(map=args.map).with_(n_agents=1)
    model = SingleDroneModel.of(config)
    free = np.flatnonzero(~config.grid.blocked.reshape(-1))
    rng = np.random.default_rng(0)
    model.q_values(free[:1], free[1:2])
    for k in args.tasks:
        first = rng.integers(0, len(free), k)
        other = (first + rng.integers(1, len(free), k)) % len(free)  # never the packet's cell
        packets, dests = free[first], free[other]
        solve = functools.partial(model.q_values, packets, dests)
        if args.evaluate:  # a random move wherever there is fuel
            shape = (k, 2, config.f_max + 1, config.grid.n_cells)
            table = rng.integers(1, 5, size=shape).astype(np.int8)
            solve = functools.partial(model.evaluate, packets, dests, table)
        started = time.perf_counter()
        solve()
        seconds = time.perf_counter() - started
        print(f"K = {k:5d}: {seconds:.3f} s, {seconds / k * 1e3:.2f} ms per task", flush=True)


if __name__ == "__main__":
    main()
