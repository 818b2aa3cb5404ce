"""Sweeps: every (config, seed) pair gives a row, crashes included, locally and on Dask."""

from __future__ import annotations

import dataclasses
import functools
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import Future
from pathlib import Path

import pytest

from dronelib.env.tabular import Rendezvous
from dronelib.learn.dqn import DQNConfig, train
from dronelib.learn.tasks import RendezvousTask
from dronelib.study.sweeps import config_fields, local_pool, run_sweep


def power_or_crash(config: dict, seed: int) -> dict:
    """Top-level (picklable) run function; a negative exponent crashes."""
    if config["p"] < 0:
        raise ValueError(f"negative exponent {config['p']}")
    return {"value": seed ** config["p"]}


@dataclasses.dataclass(frozen=True)
class Power:
    """A typed run config, as the study's runners take: the exponent and the learner."""

    p: int
    dqn: DQNConfig = DQNConfig(hidden=(8,))


def power_of(config: Power, seed: int) -> dict:
    return {"value": seed**config.p, "hidden": config.dqn.hidden}


def pid_or_die(config: dict, seed: int) -> dict:
    """The worker's pid; ``die`` ends the worker process itself (a crash no traceback reports)."""
    if config.get("die"):
        os._exit(3)
    return {"pid": os.getpid()}


def sleep_for(config: dict, seed: int) -> dict:
    if config["s"]:
        # A worker shares its parent's stdout; one write of a short line to a pipe is atomic,
        # where print's text and newline from two workers can interleave.
        os.write(sys.stdout.fileno(), b"started\n")
    time.sleep(config["s"])
    return {}


# A sweep in its own process group, then what Jupyter does: SIGINT to the whole group, once
# while the pool is idle (a kernel shut down) and once while a run is going (an interrupt).
_SIGNALLED_SWEEP = """
import signal, sys, time
from dronelib.study.sweeps import run_sweep
from tests.test_sweeps import sleep_for
run_sweep([{"s": 0}], [0, 1], sleep_for, progress=False)
interrupted = []
signal.signal(signal.SIGINT, lambda *_: interrupted.append(print("parent interrupted", flush=True)))
print("idle", flush=True)
for _ in range(300):
    if interrupted:
        break
    time.sleep(0.1)
signal.signal(signal.SIGINT, signal.default_int_handler)
print("running", flush=True)
try:
    run_sweep([{"s": 60}], [0, 1], sleep_for, progress=False)
except KeyboardInterrupt:
    print("sweep interrupted", flush=True)
"""


def test_idle_workers_ignore_a_group_sigint_and_a_running_sweep_stops_on_one():
    proc = subprocess.Popen(
        [sys.executable, "-c", _SIGNALLED_SWEEP],
        cwd=Path(__file__).parent.parent,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    assert proc.stdout.readline().strip() == "idle"
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.stdout.readline().strip() == "parent interrupted"
    assert proc.stdout.readline().strip() == "running"
    assert [proc.stdout.readline().strip() for _ in range(2)] == ["started"] * 2
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert "sweep interrupted" in out
    # The idle workers said nothing; the running ones were stopped (their tracebacks name it).
    assert err.count("Traceback") <= 2 and "call_queue.get" not in err


def tiny_dqn(config: DQNConfig, seed: int) -> dict:
    result = train(
        dataclasses.replace(config, seed=seed),
        functools.partial(RendezvousTask, Rendezvous(2)),
        progress=False,
    )
    return {"final_return": result.log[-1]["eval_return"], "rows": len(result.log)}


def test_local_process_pool_reports_the_crash_and_finishes_the_rest():
    configs = [{"p": 2}, {"p": -1}, {"p": 3}]
    rows = run_sweep(configs, [2, 5], power_or_crash, progress=False)  # default: process pool
    assert [(r["config_index"], r["seed"]) for r in rows] == [
        (i, s) for i in range(3) for s in (2, 5)
    ]
    ok = [r for r in rows if r["status"] == "ok"]
    want = [(2, 2, 4), (2, 5, 25), (3, 2, 8), (3, 5, 125)]
    assert [(r["p"], r["seed"], r["value"]) for r in ok] == want
    assert all(r["error"] is None for r in ok)
    failed = [r for r in rows if r["status"] == "error"]
    assert len(failed) == 2 and all(r["p"] == -1 and "value" not in r for r in failed)
    assert "ValueError: negative exponent -1" in failed[0]["error"]
    assert "Traceback" in failed[0]["error"] and "power_or_crash" in failed[0]["error"]
    # A run the executor itself cannot ship (a lambda does not pickle) is reported too.
    (row,) = run_sweep([{"p": 1}], [0], lambda config, seed: {}, progress=False)
    assert row["status"] == "error" and "pickle" in row["error"]


def test_the_local_pool_is_kept_between_sweeps_and_replaced_when_a_worker_dies():
    first = run_sweep([{}], [0, 1, 2, 3], pid_or_die, progress=False)
    pool = local_pool()
    again = run_sweep([{}], [0, 1, 2, 3], pid_or_die, progress=False)
    pids = {r["pid"] for r in first + again}
    assert os.getpid() not in pids and local_pool() is pool
    assert len(pids) <= os.cpu_count()  # the same workers (a new pool would bring new ones)
    # A dead worker breaks the pool: its run is reported, and the next sweep gets a fresh pool.
    (dead,) = run_sweep([{"die": True}], [0], pid_or_die, progress=False)
    assert dead["status"] == "error" and "BrokenProcessPool" in dead["error"]
    after = run_sweep([{}], [0, 1], pid_or_die, progress=False)
    assert all(r["status"] == "ok" for r in after) and not {r["pid"] for r in after} & pids
    assert local_pool() is not pool


def test_dataclass_configs_go_to_worker_processes_and_flatten_into_columns():
    rows = run_sweep([Power(2), Power(3, DQNConfig(lr=0.1))], [2, 5], power_of, progress=False)
    assert [r["value"] for r in rows] == [4, 25, 8, 125]
    assert all(r["hidden"] == (8,) for r in rows[:2]) and rows[2]["hidden"] == (64, 64)
    # A nested dataclass's fields become ``outer.inner`` columns; ``seed`` is the sweep's.
    assert [r["dqn.lr"] for r in rows] == [1e-3, 1e-3, 0.1, 0.1] and "dqn" not in rows[0]
    assert [r["seed"] for r in rows] == [2, 5, 2, 5] and rows[0]["dqn.seed"] == 0
    assert config_fields(Power(1)) == {
        "p": 1,
        **{f"dqn.{k}": v for k, v in config_fields(DQNConfig(hidden=(8,))).items()},
    }
    assert config_fields({"p": 1}) == {"p": 1} and config_fields(7) == {"config": 7}


class _Recording:
    """An in-process Executor that runs each submission at once and records the order."""

    def __init__(self):
        self.started = []

    def submit(self, fn, run_fn, config, seed, pid):
        self.started.append((config["p"], seed))
        future = Future()
        future.set_result(fn(run_fn, config, seed, pid))
        return future

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def test_a_cost_starts_the_costliest_runs_first_and_keeps_the_rows_in_input_order():
    configs = [{"p": 1}, {"p": 3}, {"p": 2}, {"p": 3}]
    plain = run_sweep(configs, [0, 2], power_or_crash, executor=_Recording(), progress=False)
    executor = _Recording()
    rows = run_sweep(
        configs, [0, 2], power_or_crash, executor=executor, progress=False, cost=lambda c: c["p"]
    )
    # Costliest first; equal costs (the two p=3 configs, and a config's seeds) in input order.
    assert executor.started == [(3, 0), (3, 2), (3, 0), (3, 2), (2, 0), (2, 2), (1, 0), (1, 2)]
    assert rows == plain
    assert [(r["config_index"], r["seed"]) for r in rows] == [
        (i, s) for i in range(4) for s in (0, 2)
    ]


def test_dask_executor_runs_dqn_configs():
    distributed = pytest.importorskip("distributed")
    base = DQNConfig(
        total_env_steps=256, num_envs=16, hidden=(16,), batch_size=16, learning_starts=32,
        eval_every=128, eval_episodes=4,
    )  # fmt: skip
    # lr = 1e30 blows the loss up: a FloatingPointError inside the worker.
    configs = [base, dataclasses.replace(base, double_dqn=True), dataclasses.replace(base, lr=1e30)]
    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        rows = run_sweep(configs, [0, 1], tiny_dqn, executor=client.get_executor())
    assert [r["status"] for r in rows] == ["ok"] * 4 + ["error"] * 2
    assert all(r["rows"] == 3 and isinstance(r["final_return"], float) for r in rows[:4])
    assert [r["double_dqn"] for r in rows] == [False, False, True, True, False, False]
    assert [r["seed"] for r in rows] == [0, 1] * 3
    assert all("FloatingPointError" in r["error"] for r in rows[4:])
