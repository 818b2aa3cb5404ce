"""Subnormal floats in DQN training: what they cost, and that flushing them changes no weight.

``dronelib.learn.dqn.deterministic`` (both DQN trainers run inside it) flushes subnormal floats
to zero. The reason: Adam's moments of a weight whose gradient stays zero decay geometrically
and end up subnormal, and x86 cores compute those far slower.

Prints:
- torch's fused Adam step (the kernel ``torch.optim.Adam(fused=True)`` calls), one thread, on
  ``--elements`` floats whose moments are normal, subnormal, and subnormal but flushed;
- for notebook 02's grid search cell (``--hidden``, batch 16, buffer 4096, epochs 16,
  ``--steps`` env steps on the 2-agent rendezvous), ``dqn.train`` with and without the flush:
  the wall time, how many Adam moments ended subnormal, and whether the final weights and log
  rows (but wall_s) are bit-identical.

Run: ``python benchmarks/flush_denormal.py [--elements N] [--hidden H] [--steps N]``.
Measured figures: ``docs/performance.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time

import torch
from torch.optim.adam import adam

from dronelib.env.tabular import Rendezvous
from dronelib.learn import dqn
from dronelib.learn.tasks import RendezvousTask

SMALLEST_NORMAL = torch.finfo(torch.float32).tiny


def adam_ms(elements: int, moment: float, repeats: int = 200) -> float:
    """Milliseconds per fused Adam step on ``elements`` floats with every moment ``moment``."""
    param, grad = torch.randn(elements), torch.zeros(elements)
    exp_avg, exp_avg_sq = torch.full((elements,), moment), torch.full((elements,), moment)
    step = torch.tensor(1000.0)
    start = time.perf_counter()
    for _ in range(repeats):
        step.fill_(1000.0)  # adam counts the step itself
        adam(
            [param],
            [grad],
            [exp_avg],
            [exp_avg_sq],
            [],
            [step],
            fused=True,
            amsgrad=False,
            lr=1e-3,
            beta1=0.9,
            beta2=0.999,
            weight_decay=0.0,
            eps=1e-8,
            maximize=False,
        )
    return (time.perf_counter() - start) / repeats * 1e3


def subnormal_moments(result: dqn.TrainResult) -> int:
    """How many of the run's final Adam moments are subnormal."""
    states = result.optimizer_state["state"].values()
    moments = [s[k].abs() for s in states for k in ("exp_avg", "exp_avg_sq")]
    return sum(int(((m > 0) & (m < SMALLEST_NORMAL)).sum()) for m in moments)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--elements", type=int, default=172_000, help="floats in the Adam step")
    parser.add_argument("--hidden", type=int, default=64, help="the network's two hidden widths")
    parser.add_argument("--steps", type=int, default=2000, help="env steps of the training run")
    args = parser.parse_args()
    torch.set_num_threads(1)
    normal = adam_ms(args.elements, 1e-3)
    subnormal = adam_ms(args.elements, SMALLEST_NORMAL / 100)
    torch.set_flush_denormal(True)
    flushed = adam_ms(args.elements, SMALLEST_NORMAL / 100)
    torch.set_flush_denormal(False)
    print(
        f"fused Adam, {args.elements:,} floats: {normal:.2f} ms normal moments, "
        f"{subnormal:.2f} ms subnormal, {flushed:.2f} ms subnormal flushed"
    )

    config = dqn.DQNConfig(
        total_env_steps=args.steps,
        num_envs=4,
        hidden=(args.hidden, args.hidden),
        batch_size=16,
        buffer_size=4096,
        gradient_steps=16,
        learning_starts=min(200, args.steps // 3),
        eps_decay_fraction=0.3,
        eval_every=max(args.steps // 4, 1),
        eval_episodes=20,
    )
    make_task = functools.partial(RendezvousTask, Rendezvous(2))
    runs = {}
    real_flush = torch.set_flush_denormal
    for flush in (True, False):
        if not flush:  # deterministic() flushes; this run keeps subnormals
            torch.set_flush_denormal = lambda mode: False
        try:
            start = time.perf_counter()
            runs[flush] = dqn.train(dataclasses.replace(config), make_task, progress=False)
            wall = time.perf_counter() - start
        finally:
            torch.set_flush_denormal = real_flush
        print(
            f"dqn.train, hidden ({args.hidden}, {args.hidden}), {args.steps} env steps, "
            f"{'flushed' if flush else 'kept   '}: {wall:6.1f} s, "
            f"{subnormal_moments(runs[flush])} subnormal Adam moments at the end"
        )
    a, b = runs[True], runs[False]
    weights = all(
        torch.equal(x, y)
        for x, y in zip(a.q_network.parameters(), b.q_network.parameters(), strict=True)
    )

    def rows(log: list[dict]) -> list[dict]:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in log]

    print(f"bit-identical: weights {weights}, log rows {rows(a.log) == rows(b.log)}")


if __name__ == "__main__":
    main()
