"""Two sweeps of the study as they run now, costliest run first (``run_sweep``'s ``cost``),
against the same runs in input order, on the default process pool.

``--sweep grid`` (the default) is notebook 02's grid search as ``sweep_rendezvous`` runs it
(``stack_cost``); ``--sweep bench`` is notebook 05's upper-bound bench (``bench_cost``).

Setup: the 36 configs of notebook 02's grid (batch {16, 32} x buffer {128, 512, 4096} x hidden
{16, 32, 64} x epochs {1, 16}) with ``--seeds`` seeds, ``--steps`` env steps each and a log row
every ``--steps // 20`` (the full profile: 5 seeds, 5000 steps, a row every 250). The runs make
six stacks, one per (hidden, schedule); two worker processes (``os.cpu_count()`` here) take
them in submission order. Prints each stack's wall time and the sweep's, in both orders, and
whether the rows agree (they must: the order only decides when a stack starts).

Bench: the five fits of ``profiles.bench_configs("full")`` (four of 10,000 gradient steps, one
of 40,000) with their gradient steps and log intervals times ``--scale``, one seed.

Run: ``python benchmarks/sweep_order.py [--sweep grid|bench] [--steps N] [--seeds N]
[--scale X]`` (the grid's defaults take about 10 minutes for both orders on this 2-core
machine, the bench's about 11; measured figures: ``docs/performance.md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

from dronelib.study.drone_policy import BenchRun, bench_cost, run_bench
from dronelib.study.profiles import bench_configs
from dronelib.study.rendezvous import (
    grid_search_configs,
    rendezvous_stacks,
    run_rendezvous_stack,
    stack_cost,
)
from dronelib.study.sweeps import run_sweep


def compare(configs, run_fn, cost, names, wall_of) -> None:
    """Run the sweep in input order, then costliest first; print the wall times."""
    finals = {}
    for label, order_by in (("input order", None), ("costliest first", cost)):
        start = time.perf_counter()
        rows = run_sweep(configs, [0], run_fn, progress=False, cost=order_by)
        wall = time.perf_counter() - start
        failed = [r["error"] for r in rows if r["status"] != "ok"]
        assert not failed, failed[0]
        finals[label] = [wall_of(r)[1] for r in rows]
        print(f"{label}: sweep {wall:.0f} s")
        for name, row in zip(names, rows, strict=True):
            print(f"  {name:<36} {wall_of(row)[0]:7.0f} s")
    print("rows agree:", finals["input order"] == finals["costliest first"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", choices=("grid", "bench"), default="grid")
    parser.add_argument("--steps", type=int, default=800, help="grid: env steps of every run")
    parser.add_argument("--seeds", type=int, default=5, help="grid: seeds per config")
    parser.add_argument("--scale", type=float, default=0.1, help="bench: gradient-step factor")
    args = parser.parse_args()
    print(f"{os.cpu_count()} workers")
    if args.sweep == "grid":
        configs = grid_search_configs(args.steps, max(args.steps // 20, 1))
        stacks, _ = rendezvous_stacks(configs, range(args.seeds))
        names = [
            f"h{s.configs[0].dqn.hidden[0]} epochs "
            f"{'/'.join(map(str, sorted({c.dqn.gradient_steps for c in s.configs})))} "
            f"({len(s.configs)} runs)"
            for s in stacks
        ]
        print(f"{len(stacks)} stacks, {args.steps} env steps per run")
        compare(
            stacks,
            run_rendezvous_stack,
            stack_cost,
            names,
            lambda row: (row["runs"][0]["wall_s"], [run["final_mse"] for run in row["runs"]]),
        )
    else:
        configs = [
            BenchRun(  # no models folder: every fit runs
                dataclasses.replace(
                    c,
                    gradient_steps=max(1, round(c.gradient_steps * args.scale)),
                    eval_every=max(1, round(c.eval_every * args.scale)),
                )
            )
            for c in bench_configs("full")
        ]
        benches = [r.bench for r in configs]
        names = [f"{b.loss}, {b.states}, {b.gradient_steps} steps" for b in benches]
        compare(
            configs,
            run_bench,
            bench_cost,
            names,
            lambda row: (row["wall_s"], row["final"]["ratio_to_optimum"]),
        )


if __name__ == "__main__":
    main()
