"""Notebook 02's grid search as ``sweep_rendezvous`` runs it, costliest stack first
(``stack_cost``), against the same stacks in input order, on the default process pool.

Setup: the 36 configs of notebook 02's grid (batch {16, 32} x buffer {128, 512, 4096} x hidden
{16, 32, 64} x epochs {1, 16}) with ``--seeds`` seeds, ``--steps`` env steps each and a log row
every ``--steps // 20`` (the full profile: 5 seeds, 5000 steps, a row every 250). The runs make
six stacks, one per (hidden, schedule); two worker processes (``os.cpu_count()`` here) take
them in submission order. Prints each stack's wall time and the sweep's, in both orders, and
whether the rows agree (they must: the order only decides when a stack starts).

Run: ``python benchmarks/sweep_order.py [--steps N] [--seeds N]`` (the defaults took 9.9 minutes
for both orders on 2026-12-18, a day this 2-core machine ran about 4x slower than on 2026-12-16:
334 s in input order, 253 s costliest first).
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

from dronelib.study.rendezvous import (
    RendezvousConfig,
    rendezvous_stacks,
    run_rendezvous_stack,
    stack_cost,
)
from dronelib.study.sweeps import run_sweep

GRID = list(itertools.product((16, 32), (128, 512, 4096), (16, 32, 64), (1, 16)))


def grid_configs(steps: int) -> list[RendezvousConfig]:
    """Notebook 02's grid-search configs with ``steps`` env steps each."""
    return [
        RendezvousConfig().with_(
            dqn=dict(
                batch_size=b,
                buffer_size=buf,
                hidden=(h, h),
                gradient_steps=e,
                num_envs=4,
                eps_decay_fraction=0.3,
                total_env_steps=steps,
                eval_every=max(steps // 20, 1),
                eval_episodes=0,
                learning_starts=min(200, steps // 3),
            )
        )
        for b, buf, h, e in GRID
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=800, help="env steps of every run")
    parser.add_argument("--seeds", type=int, default=5, help="seeds per config")
    args = parser.parse_args()
    stacks, _ = rendezvous_stacks(grid_configs(args.steps), range(args.seeds))
    names = [
        f"h{s.configs[0].dqn.hidden[0]} epochs {s.configs[0].dqn.gradient_steps} "
        f"({len(s.configs)} runs)"
        for s in stacks
    ]
    print(f"{len(stacks)} stacks, {args.steps} env steps per run, {os.cpu_count()} workers")
    finals = {}
    for label, cost in (("input order", None), ("costliest first", stack_cost)):
        start = time.perf_counter()
        rows = run_sweep(stacks, [0], run_rendezvous_stack, progress=False, cost=cost)
        wall = time.perf_counter() - start
        failed = [r["error"] for r in rows if r["status"] != "ok"]
        assert not failed, failed[0]
        finals[label] = [[run["final_mse"] for run in r["runs"]] for r in rows]
        order = sorted(range(len(stacks)), key=lambda k: -stack_cost(stacks[k])) if cost else None
        print(f"{label}: sweep {wall:.0f} s")
        for k in order or range(len(stacks)):
            print(f"  {names[k]:<24} {rows[k]['runs'][0]['wall_s']:7.0f} s")
    print("rows agree:", finals["input order"] == finals["costliest first"])


if __name__ == "__main__":
    main()
