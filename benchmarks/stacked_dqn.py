"""Many small DQNs in lockstep (``dronelib.learn.stacked``) against the same runs one at a time.

Setup: notebook 02's grid search on the 2-agent 5x5 rendezvous. For hidden (h, h), h in 16, 32
and 64, its 12 configs: batch {16, 32} x buffer {128, 512, 4096} x epochs {1, 16}, num_envs 4,
eps_decay_fraction 0.3, learning_starts min(200, steps // 3), ``--steps`` env steps each, and
no evaluation (eval_episodes 0, log rows only at the start and the end). R = 1 is the paper's
best (batch 32, buffer 128, epochs 16); R = 12 the 12 configs; R = 36 the 12 configs x 3 seeds.

Rate: run-gradient-steps per second, the gradient steps of all R runs over the wall time, of
``train_stacked`` (one stack per hidden size) and of ``dqn.train`` on each run in turn, in the
same process and thread count. Each stacked run is also compared with its single run: the
share of runs whose final weights are within float rounding of it (``tests/test_stacked.py``'s
``ROUNDING``; PER-free runs of this grid part only where rounding flips a greedy action or an
argmax). Updates ``stacked_dqn_runs_per_s`` ({R: {"h<h>": {"stacked",
"one_at_a_time"}}}), ``stacked_dqn_speedup`` ({"h<h>": stacked / one at a time at R = 36})
and ``stacked_dqn_setup`` in ``results/benchmarks.json`` (or ``--out``), keeping its other keys.

Run: ``python benchmarks/stacked_dqn.py [--steps N] [--hidden 16 32 64] [--runs 1 12 36]
[--threads N] [--out FILE]`` (the defaults take 10-30 minutes on one core, most of it the
runs one at a time).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import itertools
import os
import time
from pathlib import Path

import torch

from dronelib.common.io import update_json
from dronelib.env.tabular import Rendezvous
from dronelib.learn import dqn
from dronelib.learn.stacked import train_stacked
from dronelib.learn.tasks import RendezvousTask

RESULTS = Path(__file__).resolve().parents[1] / "results" / "benchmarks.json"
MAKE_TASK = functools.partial(RendezvousTask, Rendezvous(2))
GRID = list(itertools.product((16, 32), (128, 512, 4096), (1, 16)))  # batch, buffer, epochs
PAPER_BEST = (32, 128, 16)
SPEEDUP_AT = 36


def configs(runs: int, hidden: int, steps: int) -> list[dqn.DQNConfig]:
    """The R runs of the module docstring for hidden (h, h)."""
    if runs == 1:
        cells, seeds = [PAPER_BEST], [0]
    else:
        if runs % len(GRID):
            raise ValueError(f"--runs must be 1 or multiples of {len(GRID)}, got {runs}")
        cells, seeds = GRID, range(runs // len(GRID))
    base = dqn.DQNConfig(
        total_env_steps=steps,
        num_envs=4,
        hidden=(hidden, hidden),
        learning_starts=min(200, steps // 3),
        target_update_every=200,
        eps_decay_fraction=0.3,
        eval_every=10**9,
        eval_episodes=0,
    )
    return [
        dataclasses.replace(base, seed=s, batch_size=b, buffer_size=buf, gradient_steps=e)
        for s in seeds
        for b, buf, e in cells
    ]


def measure(runs: int, hidden: int, steps: int) -> dict:
    """Run-gradient-steps per second, stacked and one at a time, and whether they agree."""
    cfgs = configs(runs, hidden, steps)
    start = time.perf_counter()
    stacked = train_stacked(cfgs, MAKE_TASK, progress=False)
    stacked_s = time.perf_counter() - start
    start = time.perf_counter()
    singles = [dqn.train(c, MAKE_TASK, progress=False) for c in cfgs]
    single_s = time.perf_counter() - start
    grad_steps = sum(r.log[-1]["gradient_steps"] for r in singles)
    close = [
        all(
            torch.allclose(a, b, rtol=1e-4, atol=1e-6)
            for a, b in zip(s.q_network.parameters(), t.q_network.parameters(), strict=True)
        )
        for s, t in zip(stacked, singles, strict=True)
    ]
    return {
        "stacked": round(grad_steps / stacked_s, 1),
        "one_at_a_time": round(grad_steps / single_s, 1),
        "gradient_steps": grad_steps,
        "close": sum(close),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600, help="env steps of every run")
    parser.add_argument("--hidden", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 12, SPEEDUP_AT])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON file to update")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"2-agent 5x5 rendezvous, notebook 02's grid, {args.steps} env steps per run")
    print(f"torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} cores")
    warm = configs(1, args.hidden[0], 300)  # first-call costs out of the timings
    train_stacked(warm, MAKE_TASK, progress=False)
    dqn.train(warm[0], MAKE_TASK, progress=False)
    rates: dict[str, dict] = {}
    close, total = 0, 0
    for runs in args.runs:
        for hidden in args.hidden:
            m = measure(runs, hidden, args.steps)
            close += m.pop("close")
            total += runs
            steps = m.pop("gradient_steps")
            rates.setdefault(str(runs), {})[f"h{hidden}"] = m
            print(
                f"R={runs:3} hidden ({hidden}, {hidden}): {m['stacked']:9,.0f} stacked, "
                f"{m['one_at_a_time']:9,.0f} one at a time run-gradient-steps/s "
                f"(x{m['stacked'] / m['one_at_a_time']:.2f}; {steps:,} gradient steps)"
            )
    print(f"stacked runs within rounding of their single runs: {close}/{total}")
    values = {
        "stacked_dqn_runs_per_s": rates,
        "stacked_dqn_setup": {
            "env_steps_per_run": args.steps,
            "threads": args.threads,
            "nproc": os.cpu_count(),
            "torch": torch.__version__,
            "runs_within_rounding": f"{close}/{total}",
            "date": datetime.date.today().isoformat(),
        },
    }
    if str(SPEEDUP_AT) in rates:
        at = rates[str(SPEEDUP_AT)]
        values["stacked_dqn_speedup"] = {
            h: round(r["stacked"] / r["one_at_a_time"], 2) for h, r in at.items()
        }
    update_json(args.out, values)
    print(f"updated {args.out}")


if __name__ == "__main__":
    main()
