"""Lockstep runs against single runs at notebook 02's full size, where the paths part.

A stacked run (``learn.stacked.train_stacked``) rounds its gemms otherwise than its single
run (``learn.dqn.train``), so over a long run the two part wherever rounding flips a greedy
action. The contract is then statistical: the stacked runs' outcomes must be distributed as the
single runs'. This checks it on one cell of Table 2's grid (``--cell batch buffer hidden
epochs``, default the 16-epoch cell at the edge of divergence) at the full profile's 5000 env
steps, on ``--seeds`` seeds, with a control: the same single runs with their loss scaled by
``1 + 2**-22``, a rounding-level change that parts the paths as stacking does.

Prints, and writes to ``--out`` (JSON), each run's final MSE to the exact ``Q*`` for the three
arms (single, perturbed single, stacks of ``--stack``), the two-sided Mann-Whitney p of each
pair of arms, the runs that diverged (final MSE > 1) and the paired count of stacked runs worse
than their single runs with its binomial p.

Run: ``python benchmarks/stacked_vs_single.py [--seeds 13 28] [--cell 16 4096 64 16]
[--stack 5] [--out FILE]`` (15 seeds take about 24 min on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch
import torch.nn.functional as F
from scipy import stats

import dronelib.learn.dqn as dqn
from dronelib.study.rendezvous import (
    GRID_SEARCH,
    RendezvousStack,
    grid_search_configs,
    run_rendezvous_dqn,
    run_rendezvous_stack,
)

STEPS, EVAL_EVERY = 5000, 250
"""Notebook 02's full-profile grid search: env steps per run, and between log rows."""


def _config(cell):
    return grid_search_configs(STEPS, EVAL_EVERY)[list(GRID_SEARCH).index(tuple(cell))]


def single(cell, seed: int) -> float:
    torch.set_num_threads(1)
    return run_rendezvous_dqn(_config(cell), seed)["final_mse"]


class _ScaledHuber:
    """``torch.nn.functional`` with ``huber_loss`` scaled by ``1 + 2**-22``."""

    def __getattr__(self, name):
        return getattr(F, name)

    @staticmethod
    def huber_loss(*args, **kwargs):
        return F.huber_loss(*args, **kwargs) * (1 + 2**-22)


def perturbed(cell, seed: int) -> float:
    torch.set_num_threads(1)
    dqn.F = _ScaledHuber()  # this worker process's own module, put back below
    try:
        return run_rendezvous_dqn(_config(cell), seed)["final_mse"]
    finally:
        dqn.F = F


def stacked(cell, seeds) -> list[float]:
    torch.set_num_threads(1)
    stack = RendezvousStack((_config(cell),) * len(seeds), tuple(seeds))
    return [run["final_mse"] for run in run_rendezvous_stack(stack)["runs"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs=2, default=(13, 28), metavar=("FROM", "TO"))
    parser.add_argument("--cell", type=int, nargs=4, default=(16, 4096, 64, 16))
    parser.add_argument("--stack", type=int, default=5)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    if tuple(args.cell) not in GRID_SEARCH:
        parser.error(
            f"--cell must be one of GRID_SEARCH's (batch, buffer, hidden, epochs): {GRID_SEARCH}"
        )
    if args.stack < 1 or args.seeds[1] <= args.seeds[0]:
        parser.error("--stack must be >= 1 and --seeds FROM < TO")
    seeds = list(range(*args.seeds))
    cell = tuple(args.cell)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(2, mp_context=context) as pool:
        chunks = [seeds[i : i + args.stack] for i in range(0, len(seeds), args.stack)]
        stacks = [pool.submit(stacked, cell, chunk) for chunk in chunks]
        arms = {
            "single": list(pool.map(single, [cell] * len(seeds), seeds)),
            "perturbed": list(pool.map(perturbed, [cell] * len(seeds), seeds)),
            "stacked": [mse for s in stacks for mse in s.result()],
        }
    names = list(arms)
    worse = int(sum(t > s for s, t in zip(arms["single"], arms["stacked"], strict=True)))
    report = {
        "cell": dict(zip(("batch", "buffer", "hidden", "epochs"), cell, strict=True)),
        "env_steps": STEPS,
        "seeds": seeds,
        "stack": args.stack,
        "final_mse": arms,
        "median": {k: float(np.median(v)) for k, v in arms.items()},
        "diverged": {k: int(sum(x > 1 for x in v)) for k, v in arms.items()},
        "mann_whitney_p": {
            f"{a} vs {b}": float(stats.mannwhitneyu(arms[a], arms[b]).pvalue)
            for i, a in enumerate(names)
            for b in names[i + 1 :]
        },
        "stacked_worse_than_single": worse,
        "sign_test_p": float(stats.binomtest(worse, len(seeds)).pvalue),
    }
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
