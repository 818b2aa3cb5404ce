"""What giving up bit-identity would buy the lockstep DQNs (``dronelib.learn.stacked``).

A lever the stacked trainer leaves out because it changes the last bits of the weights,
measured against the exact trainer in alternated pairs (the machine's speed drifts, so only
neighbouring runs compare), on ``stacked_dqn.py``'s 36 runs of notebook 02's grid: ``adam``,
every tensor in the shared Adam calls (``ALIGN = 1``), the output bias too. (A second one,
``clip``, norms over the gradients as they lie without copies into nn.Linear's order, gave
+2-4% on 2026-12-18; it was dropped when the exact trainer learned to skip the clip in rounds
whose gradients are far below max_grad_norm, which on this grid is every round.)

Then ``--compile`` times one gradient round on synthetic tensors of the same sizes (15 of
every 16 rounds of the 36 runs: the 18 with 16 epochs, batch 32), eager against
``torch.compile`` (inductor) of its forward, TD target and loss (the library's
``stacked_forward`` and ``dqn.td_target``), whose backward AOTAutograd compiles too.

Prints run-gradient-steps per second per variant, writes nothing. Run:
``python benchmarks/stacked_inexact.py [--hidden 64] [--steps 600] [--pairs 2] [--compile]``
(3 minutes for one pair and the compile step on 2026-12-18, a slow day; the compile
step needs a C++ compiler).
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from stacked_dqn import MAKE_TASK, configs

from dronelib.learn import stacked
from dronelib.learn.dqn import td_target
from dronelib.learn.stacked import stacked_forward


def rate(variant: str, hidden: int, steps: int) -> float:
    """Run-gradient-steps per second of the 36 runs under ``variant``."""
    exact_align = stacked.ALIGN
    try:
        if variant == "adam":
            stacked.ALIGN = 1
        start = time.perf_counter()
        results = stacked.train_stacked(configs(36, hidden, steps), MAKE_TASK, progress=False)
        seconds = time.perf_counter() - start
    finally:
        stacked.ALIGN = exact_align
    return sum(r.log[-1]["gradient_steps"] for r in results) / seconds


def compiled_round(hidden: int, repeats: int = 300) -> dict:
    """Milliseconds per synthetic gradient round: eager, compiled, eager again."""
    G, B, D, A = 18, 32, 50, 25  # runs, batch, obs (2 agents one-hot on 5x5), joint actions
    gen = torch.Generator().manual_seed(0)
    sizes = [(D, hidden), (hidden, hidden), (hidden, A)]
    transposed = {0, 2, 4}  # every weight as W^T, as the stack keeps these
    online = []
    for i, o in sizes:
        online += [
            torch.randn(G, i, o, generator=gen) * 0.1,
            torch.randn(G, o, generator=gen) * 0.1,
        ]
    target = [p.clone() for p in online]
    batch = {
        "obs": (torch.rand(G, B, D, generator=gen) < 0.04).float(),
        "next_obs": (torch.rand(G, B, D, generator=gen) < 0.04).float(),
        "action": torch.randint(0, A, (G, B), generator=gen),
        "reward": torch.randn(G, B, generator=gen),
        "discount": torch.full((G, B), 0.99),
        "terminated": torch.rand(G, B, generator=gen) < 0.1,
        "next_mask": torch.rand(G, B, A, generator=gen) < 0.8,
    }

    def losses(params, target, b):
        """What ``_Stack.gradient_round`` computes before its backward, for one group."""
        q = stacked_forward(params, b["obs"], transposed).gather(2, b["action"].unsqueeze(2))
        with torch.no_grad():
            next_q = stacked_forward(target, b["next_obs"], transposed)
            flat = [b[k].flatten(0, 1) for k in ("reward", "discount", "terminated", "next_mask")]
            y = td_target(*flat, next_q.flatten(0, 1)).reshape(G, B)
        return F.huber_loss(q[..., 0], y, reduction="none").mean(dim=1)

    def step(fn):
        leaves = [p.detach().requires_grad_() for p in online]
        return torch.autograd.grad(fn(leaves, target, batch).sum(), leaves)

    def ms(fn):
        for _ in range(20):
            step(fn)
        start = time.perf_counter()
        for _ in range(repeats):
            step(fn)
        return (time.perf_counter() - start) / repeats * 1e3

    eager = ms(losses)
    start = time.perf_counter()
    fast = torch.compile(losses, dynamic=False)
    step(fast)
    compile_s = time.perf_counter() - start
    return {
        "eager_ms": eager,
        "compiled_ms": ms(fast),
        "eager_again_ms": ms(losses),
        "compile_s": compile_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hidden", type=int, default=64, help="hidden width h of (h, h)")
    parser.add_argument("--steps", type=int, default=600, help="env steps of every run")
    parser.add_argument("--pairs", type=int, default=2, help="alternated repetitions")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    args = parser.parse_args()
    torch.set_num_threads(1)
    stacked.train_stacked(configs(1, args.hidden, 300), MAKE_TASK, progress=False)  # warm-up
    for pair in range(args.pairs):
        for variant in ("exact", "adam"):
            value = rate(variant, args.hidden, args.steps)
            print(f"pair {pair} {variant:5s} h{args.hidden}: {value:.0f} run-gradient-steps/s")
    if args.compile:
        print({k: round(v, 2) for k, v in compiled_round(args.hidden).items()})


if __name__ == "__main__":
    main()
