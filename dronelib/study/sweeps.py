"""Run every (config, seed) pair of a sweep on any ``concurrent.futures.Executor``.

Locally a process pool does it (``local_pool``: started once per process and kept, since a
spawned worker spends seconds importing torch and a notebook runs several sweeps); on a
cluster, pass ``distributed.Client(...).get_executor()``.
Every pair gives one row of the result table, failures included: a run that raises is
reported with status ``"error"`` and its traceback, and the others still finish.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
import sys
import traceback
from collections.abc import Callable, Mapping
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

from tqdm.auto import tqdm


def _start_worker() -> None:
    # Runs before the worker imports torch, which reads it then: one thread per run, so
    # cpu_count runs in parallel do not oversubscribe the cores.
    os.environ["OMP_NUM_THREADS"] = "1"
    # A kept pool outlives its sweeps: when Jupyter shuts a kernel down, it sends SIGINT to the
    # kernel's process group, idle workers included, and each would print a KeyboardInterrupt
    # traceback. Idle, a worker ignores it; during a run (``_run_one``) it stops the run.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


_local_pool: ProcessPoolExecutor | None = None


def local_pool() -> ProcessPoolExecutor:
    """This process's pool of ``os.cpu_count()`` spawned workers, each torch run on one thread:
    made on first use, then kept for every later sweep (each worker imports torch and the study
    once), and replaced when a dead worker has broken it. Python shuts it down at exit."""
    global _local_pool
    if _local_pool is None:
        # spawn, not fork: a forked child of a process that already ran torch's OpenMP pool
        # hangs in its first multi-threaded op (seen with torch 2.13 here).
        _local_pool = ProcessPoolExecutor(
            max_workers=os.cpu_count(),
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_worker,
        )
    return _local_pool


def _drop_local_pool() -> None:
    global _local_pool
    if _local_pool is not None:
        _local_pool.shutdown(wait=False, cancel_futures=True)
        _local_pool = None


def _run_one(run_fn, config, seed, caller_pid: int) -> dict:
    """Worker side: run one pair; exceptions come back as a traceback, never as a raise."""
    torch = sys.modules.get("torch")
    in_worker = os.getpid() != caller_pid
    if torch is not None and in_worker:
        # In the caller's own process (thread-based executors) the thread count is its call.
        torch.set_num_threads(1)
    if in_worker:  # an interrupt stops the run (the pool breaks; the next sweep makes another)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        result = run_fn(config, seed)
    except Exception:
        return {"status": "error", "error": traceback.format_exc()}
    finally:
        if in_worker:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    if result is None:
        result = {}
    elif not isinstance(result, Mapping):
        result = {"result": result}
    return {**result, "status": "ok", "error": None}


def config_fields(config) -> dict:
    """The columns a config contributes to a row: a dataclass's fields (a nested dataclass's
    as ``outer.inner``, e.g. ``dqn.per_alpha``), a mapping's items."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        columns = {}
        for field in dataclasses.fields(config):
            value = getattr(config, field.name)
            if dataclasses.is_dataclass(value) and not isinstance(value, type):
                columns.update({f"{field.name}.{k}": v for k, v in config_fields(value).items()})
            else:
                columns[field.name] = value
        return columns
    if isinstance(config, Mapping):
        return dict(config)
    return {"config": config}


def run_sweep(
    configs: list,
    seeds: list[int],
    run_fn,
    executor: Executor | None = None,
    progress=True,
    cost: Callable | None = None,
) -> list[dict]:
    """Run ``run_fn(config, seed)`` for every pair; one row per pair, in input order.

    ``run_fn`` must be a picklable top-level function returning a dict of results (or None);
    spawned workers import it by name, so it must live in a module, not a notebook cell. So
    must the configs' classes: the study's are the frozen dataclass each run function takes
    (e.g. ``RendezvousConfig``); mappings work too. A row holds ``config_index``, the config's
    columns (``config_fields``), ``seed`` (the sweep's, over a config column of that name), the
    result's fields, ``status`` ("ok" / "error") and ``error`` (the traceback text, or None).
    Without ``executor``, ``local_pool()`` runs the sweep: ``os.cpu_count()`` spawned workers,
    each torch run on one thread. A run sees nothing of the runs a worker ran before it: each
    run function seeds everything it draws from.

    ``cost`` (optional) estimates a config's run time, in any unit: the pairs are then submitted
    costliest first (ties in input order), so that no worker starts a long run while the others
    are about to idle. It changes only when each run starts, never a row.
    """
    pairs = [(i, c, s) for i, c in enumerate(configs) for s in seeds]
    order = list(range(len(pairs)))
    if cost is not None:
        costs = [float(cost(c)) for c in configs]
        order.sort(key=lambda k: -costs[pairs[k][0]])  # sort is stable: ties keep input order
    own = executor is None

    def submit_all(pool: Executor) -> dict:
        return {pool.submit(_run_one, run_fn, *pairs[k][1:], os.getpid()): k for k in order}

    try:
        futures = submit_all(local_pool() if own else executor)
    except BrokenProcessPool:  # a worker died in an earlier sweep: start a fresh pool once
        if not own:
            raise
        _drop_local_pool()
        futures = submit_all(local_pool())
    outcomes: dict[int, dict] = {}
    try:
        for future in tqdm(
            as_completed(futures), total=len(futures), disable=not progress, desc="sweep"
        ):
            k = futures[future]
            error = future.exception()
            if error is None:
                outcomes[k] = future.result()
            else:  # the executor itself failed this run (pickling, a dead worker, ...)
                text = "".join(traceback.format_exception(error))
                outcomes[k] = {"status": "error", "error": text}
                if own and isinstance(error, BrokenProcessPool):
                    _drop_local_pool()
    except BaseException:
        # Interrupted (a notebook's stop button): the next sweep must not queue behind this one.
        for future in futures:
            future.cancel()
        if own:
            _drop_local_pool()
        raise
    rows = []
    for k, (i, config, seed) in enumerate(pairs):
        rows.append({"config_index": i, **config_fields(config), "seed": seed, **outcomes[k]})
    return rows


def run_stacked_sweep(
    configs: list,
    seeds: list[int],
    stacks: list,
    pairs: list,
    run_fn,
    executor: Executor | None = None,
    progress=True,
    cost: Callable | None = None,
) -> list[dict]:
    """``run_sweep(configs, seeds, ...)``'s rows, in its order, from runs trained as stacks:
    ``stacks[k]`` holds the runs ``pairs[k]`` (their (config index, seed)), and
    ``run_fn(stacks[k], 0)`` returns ``{"runs": [...]}``, one result per pair in that order.
    The stacks run by ``run_sweep(stacks, [0], run_fn, ...)``; a stack that fails marks each
    of its runs ``status="error"`` with its traceback."""
    done = run_sweep(stacks, [0], run_fn, executor=executor, progress=progress, cost=cost)
    by_pair = {}
    for row, chunk in zip(done, pairs, strict=True):
        if row["status"] == "ok":
            runs = [{**run, "status": "ok", "error": None} for run in row["runs"]]
        else:
            runs = [{"status": "error", "error": row["error"]}] * len(chunk)
        by_pair.update(zip(chunk, runs, strict=True))
    return [
        {"config_index": i, **config_fields(c), "seed": int(s), **by_pair[i, int(s)]}
        for i, c in enumerate(configs)
        for s in seeds
    ]
