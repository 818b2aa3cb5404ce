"""What a sweep's process pool costs (``study.sweeps.run_sweep`` on ``local_pool``): a fresh
pool against the kept one.

A spawned worker imports torch and the study before its first run; a notebook runs several
sweeps, so ``local_pool`` keeps one pool for the process's life. Setup: sweeps of
``os.cpu_count()`` runs that do nothing, so what is timed is the pool alone; the first sweep
starts the pool, the later ones reuse it. ``--fresh`` starts a new pool for every sweep
instead (as each sweep did before).

Prints one line per sweep: its wall seconds, and the CPU seconds its worker processes used
(counted when a worker ends: a kept pool's workers are counted once, at the end).

Run: ``python benchmarks/sweep_pool.py [--sweeps 3] [--fresh]`` (about 10 s).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import time
from concurrent.futures import ProcessPoolExecutor

# A real run function's module (notebook 02's): spawned workers import this script, and with it
# torch and the study, as they do for every sweep of the notebooks.
from dronelib.study import (
    rendezvous,  # noqa: F401
    sweeps,
)


def nothing(config, seed) -> dict:
    """A run that does nothing: the sweep's cost is the pool's."""
    return {}


def workers_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweeps", type=int, default=3)
    parser.add_argument("--fresh", action="store_true", help="a new pool for every sweep")
    args = parser.parse_args()
    runs = list(range(os.cpu_count() or 1))
    for k in range(args.sweeps):
        cpu, start = workers_cpu_s(), time.perf_counter()
        if args.fresh:
            with ProcessPoolExecutor(
                os.cpu_count(), mp_context=multiprocessing.get_context("spawn")
            ) as pool:
                sweeps.run_sweep(runs, [0], nothing, executor=pool, progress=False)
        else:
            sweeps.run_sweep(runs, [0], nothing, progress=False)
        wall = time.perf_counter() - start
        print(f"sweep {k}: {wall:5.2f} s wall, workers' CPU {workers_cpu_s() - cpu:5.2f} s")
    if not args.fresh:
        cpu = workers_cpu_s()
        sweeps.local_pool().shutdown(wait=True)
        print(f"the kept pool's workers, all sweeps: {workers_cpu_s() - cpu:5.2f} s CPU")


if __name__ == "__main__":
    main()
