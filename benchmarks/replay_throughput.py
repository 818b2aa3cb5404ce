"""Replay throughput: add_batch, and sample + update_priorities, in transitions per second.

Prints a table for the uniform and prioritized buffers at capacity 1e5 and 1e6, batch 256.
Observations are the raw delivery state (7 float32 values, ``dronelib.env.encoders``). Each figure
is the best of a few repeats, so a busy machine shows less of its noise. Writes no file.

Run: ``python benchmarks/replay_throughput.py``
"""

from __future__ import annotations

import time

import numpy as np

from dronelib.learn.replay import PrioritizedReplayBuffer, ReplayBuffer

OBS_SHAPE = (7,)
BATCH = 256
CAPACITIES = (100_000, 1_000_000)
CALLS = 400  # per repeat
REPEATS = 3


def make_batch(rng: np.random.Generator, n: int) -> dict:
    """A random batch of ``n`` transitions."""
    return {
        "obs": rng.random((n, *OBS_SHAPE), dtype=np.float32),
        "action": rng.integers(0, 5, size=n),
        "reward": rng.random(n, dtype=np.float32),
        "next_obs": rng.random((n, *OBS_SHAPE), dtype=np.float32),
        "terminated": rng.random(n) < 0.05,
        "next_mask": rng.random((n, 5)) < 0.8,
    }


def best_rate(fn, n_items: int) -> float:
    """Items per second of the fastest of REPEATS runs of ``fn``."""
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return n_items / min(times)


def bench(kind: str, capacity: int) -> tuple[float, float]:
    """(add_batch, sample + update) transitions/s of a full buffer of ``capacity``."""
    rng = np.random.default_rng(0)
    if kind == "uniform":
        buf = ReplayBuffer(capacity, OBS_SHAPE, seed=0)
    else:
        buf = PrioritizedReplayBuffer(capacity, OBS_SHAPE, seed=0, beta_steps=10**6)
    # Fill first, so both timings see a full buffer and add_batch wraps around.
    fill = make_batch(rng, 100_000)
    for _ in range(capacity // 100_000):
        buf.add_batch(**fill)
    batches = [make_batch(rng, BATCH) for _ in range(16)]
    td = [rng.normal(size=BATCH) for _ in range(16)]

    def add():
        for i in range(CALLS):
            buf.add_batch(**batches[i % 16])

    def sample_update():
        for i in range(CALLS):
            out = buf.sample(BATCH)
            buf.update_priorities(out["indices"], td[i % 16])

    return best_rate(add, CALLS * BATCH), best_rate(sample_update, CALLS * BATCH)


def main() -> None:
    """Print the throughput table."""
    print(f"replay throughput, batch {BATCH}, obs {OBS_SHAPE} float32, best of {REPEATS}")
    print(f"{'buffer':<12}{'capacity':>10}{'add_batch /s':>16}{'sample+update /s':>20}")
    for capacity in CAPACITIES:
        for kind in ("uniform", "per"):
            add, su = bench(kind, capacity)
            print(f"{kind:<12}{capacity:>10.0e}{add:>16,.0f}{su:>20,.0f}")


if __name__ == "__main__":
    main()
