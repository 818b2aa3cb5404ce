"""Faults: a DQN run killed for real (SIGKILL, in a subprocess) resumes from its last checkpoint
and ends bit for bit where the uninterrupted run ends."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dronelib.common.io import load_torch
from dronelib.env.delivery import DeliveryConfig
from dronelib.learn.dqn import CHECKPOINT, DQNConfig, train
from dronelib.learn.tasks import DeliveryTask

REPO_ROOT = Path(__file__).resolve().parents[1]

# Every moving part of a resume: PER (sum tree, beta clock), n-step, double DQN, a replay
# buffer that fills and wraps, several checkpoints. About 2 s of training on one thread.
CONFIG = DQNConfig(
    total_env_steps=6400,
    num_envs=16,
    hidden=(32,),
    batch_size=32,
    buffer_size=2000,
    learning_starts=64,
    train_every=4,
    target_update_every=50,
    n_step=3,
    prioritized=True,
    double_dqn=True,
    eval_every=400,
    eval_episodes=8,
    checkpoint_every=320,
)
KILL_AFTER = 2000
"""The run is killed once its checkpoint has passed this many env steps (of 6400)."""

make_delivery = functools.partial(DeliveryTask, DeliveryConfig("delivery_5x5"))

CHILD = """
import functools, json, sys
import torch
torch.set_num_threads(1)  # as the tests' in-process runs (conftest): same bits
from dronelib.env.delivery import DeliveryConfig
from dronelib.learn.dqn import DQNConfig, train
from dronelib.learn.tasks import DeliveryTask
config = DQNConfig(**json.loads(sys.argv[2]))
make = functools.partial(DeliveryTask, DeliveryConfig("delivery_5x5"))
train(config, make, log_dir=sys.argv[1], progress=False)
"""


def checkpoint_steps(path: Path) -> int | None:
    """Env steps of the checkpoint at ``path`` (None while there is none)."""
    if not path.exists():
        return None
    return int(load_torch(path, "checkpoint")["counters"]["env_steps"])


def start_child(log_dir: Path) -> subprocess.Popen:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    env["OMP_NUM_THREADS"] = "1"
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, str(log_dir), json.dumps(dataclasses.asdict(CONFIG))],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def kill_mid_run(log_dir: Path, timeout_s: float = 120.0) -> int:
    """Run CONFIG in a subprocess, SIGKILL it once its checkpoint passed KILL_AFTER env steps;
    returns the env steps of the checkpoint it leaves."""
    path = log_dir / CHECKPOINT
    child = start_child(log_dir)
    try:
        deadline = time.monotonic() + timeout_s
        while (checkpoint_steps(path) or 0) < KILL_AFTER:
            if child.poll() is not None:
                pytest.fail(f"the run ended before it was killed: {child.stderr.read().decode()}")
            if time.monotonic() > deadline:
                pytest.fail(f"no checkpoint past {KILL_AFTER} env steps in {timeout_s} s")
            time.sleep(0.02)
        child.send_signal(signal.SIGKILL)
    finally:
        if child.poll() is None:
            child.kill()
        child.wait(timeout=30)
        child.stderr.close()
    assert child.returncode == -signal.SIGKILL
    return checkpoint_steps(path)


def test_sigkilled_run_resumes_bit_identically(tmp_path):
    log_dir = tmp_path / "killed"
    left_at = kill_mid_run(log_dir)
    assert KILL_AFTER <= left_at < CONFIG.total_env_steps  # killed mid-way, checkpoint whole

    evaluated = []  # one item per log row this process computes (no log column added)
    resumed = train(
        CONFIG,
        make_delivery,
        eval_fn=lambda q: evaluated.append(q.training) or {},
        log_dir=log_dir,
        progress=False,
    )
    full = train(CONFIG, make_delivery, progress=False)
    # It did resume: only the rows after the checkpoint were computed again.
    assert len(evaluated) == sum(row["env_steps"] > left_at for row in full.log) < len(full.log)

    a, b = full.q_network.state_dict(), resumed.q_network.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    strip = [{k: v for k, v in row.items() if k != "wall_s"} for row in full.log]
    np.testing.assert_equal(
        strip, [{k: v for k, v in r.items() if k != "wall_s"} for r in resumed.log]
    )
    # Adam's state too, so that a further run from these states would also agree.
    adam_a, adam_b = full.optimizer_state["state"], resumed.optimizer_state["state"]
    assert adam_a.keys() == adam_b.keys()
    for param in adam_a:
        for key, value in adam_a[param].items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(adam_b[param][key])), key
    # The files of the resumed run are whole: the log covers every row, the final checkpoint
    # is the end of the run.
    on_disk = json.loads((log_dir / "log.json").read_text())
    assert [row["env_steps"] for row in on_disk] == [row["env_steps"] for row in full.log]
    assert checkpoint_steps(log_dir / CHECKPOINT) == CONFIG.total_env_steps
