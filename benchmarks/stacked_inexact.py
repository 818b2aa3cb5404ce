"""What giving up bit-identity would buy the lockstep DQNs (``dronelib.learn.stacked``).

Two levers the stacked trainer leaves out because they change the last bits of the weights,
each measured against the exact trainer in alternated pairs (the machine's speed drifts, so
only neighbouring runs compare), on ``stacked_dqn.py``'s 36 runs of notebook 02's grid:

- ``clip``: clipping norms over the gradients as they lie (W^T for the transposed weights),
  without the copies into nn.Linear's order;
- ``adam``: every tensor in the shared Adam calls (``ALIGN = 1``), the output bias too.

Then ``--compile`` times one gradient round on synthetic tensors of the same sizes (36 runs'
busiest rounds: 18 runs, batch 32), eager against ``torch.compile`` (inductor) of its forward,
TD target and loss, whose backward AOTAutograd compiles too.

Prints run-gradient-steps per second per variant, writes nothing. Run:
``python benchmarks/stacked_inexact.py [--hidden 64] [--steps 600] [--pairs 2] [--compile]``
(3 minutes for one pair and the compile step on 2026-12-18, a slow day; the compile
step needs a C++ compiler).
"""

from __future__ import annotations

import argparse
import math
import time

import torch
import torch.nn.functional as F
from stacked_dqn import MAKE_TASK, configs

from dronelib.learn import stacked


def _clip_as_they_lie(self, where, grads) -> None:
    """``_Stack._clip`` with each norm over the gradient's own memory order."""
    G = len(grads[0])
    with torch.no_grad():
        norms = [torch.linalg.vector_norm(g.reshape(G, -1), 2.0, dim=1) for g in grads]
        total = torch.linalg.vector_norm(torch.stack(norms, dim=1), 2.0, dim=1)
        coef = torch.clamp((total + 1e-6).reciprocal() * self.max_grad_norm[where], max=1.0)
        for buf, g in zip(self.grad, grads, strict=True):
            torch.mul(g, coef.view(G, *[1] * (g.dim() - 1)), out=buf[where])


def rate(variant: str, hidden: int, steps: int) -> float:
    """Run-gradient-steps per second of the 36 runs under ``variant``."""
    exact_clip, exact_align = stacked._Stack._clip, stacked.ALIGN
    try:
        if variant == "clip":
            stacked._Stack._clip = _clip_as_they_lie
        elif variant == "adam":
            stacked.ALIGN = 1
        start = time.perf_counter()
        results = stacked.train_stacked(configs(36, hidden, steps), MAKE_TASK, progress=False)
        seconds = time.perf_counter() - start
    finally:
        stacked._Stack._clip, stacked.ALIGN = exact_clip, exact_align
    return sum(r.log[-1]["gradient_steps"] for r in results) / seconds


def compiled_round(hidden: int, repeats: int = 300) -> dict:
    """Milliseconds per synthetic gradient round: eager, compiled, eager again."""
    G, B, D, A = 18, 32, 50, 25  # runs, batch, obs (2 agents one-hot on 5x5), joint actions
    gen = torch.Generator().manual_seed(0)
    sizes = [(D, hidden), (hidden, hidden), (hidden, A)]
    weights = [torch.randn(G, i, o, generator=gen) * 0.1 for i, o in sizes]
    biases = [torch.randn(G, o, generator=gen) * 0.1 for _, o in sizes]
    target = [p.clone() for p in weights + biases]
    batch = {
        "obs": (torch.rand(G, B, D, generator=gen) < 0.04).float(),
        "next_obs": (torch.rand(G, B, D, generator=gen) < 0.04).float(),
        "action": torch.randint(0, A, (G, B), generator=gen),
        "reward": torch.randn(G, B, generator=gen),
        "terminated": torch.rand(G, B, generator=gen) < 0.1,
        "next_mask": torch.rand(G, B, A, generator=gen) < 0.8,
    }

    def forward(ws, bs, x):
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            x = torch.baddbmm(b.unsqueeze(1), x, w)
            x = torch.relu(x) if i < len(ws) - 1 else x
        return x

    def losses(params, target, batch):
        q = forward(params[:3], params[3:], batch["obs"])
        q = q.gather(2, batch["action"].unsqueeze(2))[..., 0]
        with torch.no_grad():
            next_q = forward(target[:3], target[3:], batch["next_obs"])
            next_v = torch.where(batch["next_mask"], next_q, -math.inf).amax(dim=2)
            bootstrap = ~batch["terminated"] & batch["next_mask"].any(dim=2)
            y = batch["reward"] + 0.99 * torch.where(bootstrap, next_v, 0.0)
        return F.huber_loss(q, y, reduction="none").mean(dim=1)

    def step(fn):
        leaves = [p.detach().requires_grad_() for p in weights + biases]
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
        for variant in ("exact", "clip", "adam"):
            value = rate(variant, args.hidden, args.steps)
            print(f"pair {pair} {variant:5s} h{args.hidden}: {value:.0f} run-gradient-steps/s")
    if args.compile:
        print({k: round(v, 2) for k, v in compiled_round(args.hidden).items()})


if __name__ == "__main__":
    main()
