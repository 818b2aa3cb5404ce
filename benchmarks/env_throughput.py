"""Delivery-env throughput: agent-steps per second of the batched ``DeliveryEnv``.

Every step draws random *valid* actions, vectorized (a random move for each drone that can fly,
do-nothing for the others), and restarts finished episodes with ``reset(mask=...)``, so each
step does the work of a training rollout: an agent-step is one drone of one episode advanced
one step (``batch_size * n_agents`` per call). The 10x10 template, 1 drone, batch sizes 1 to
16384; 10 drones at a few sizes; and, as the baseline, Gymnasium's ``SyncVectorEnv`` of 16
``DeliveryGymEnv`` driven the same way (actions from ``info["action_mask"]``). Each figure is
the best of ``REPEATS`` timed runs of about ``SECONDS / REPEATS`` s, after a warm-up, so a busy
machine shows less of its noise.

Writes ``results/benchmarks.json`` (repo root) by read-modify-write: only the keys
``env_agent_steps_per_s``, ``sync_vector_env_steps_per_s``, ``speedup_vs_sync_vector_env``,
``by_batch``, ``machine`` and ``date`` change; other keys are kept.

Run: ``python benchmarks/env_throughput.py [--quick]``
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from dronelib.common.io import update_json
from dronelib.env.adapters import DeliveryGymEnv
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results" / "benchmarks.json"
BATCHES = (1, 4, 16, 64, 256, 1024, 4096, 16384)
MANY_AGENTS = (10, (16, 256, 4096))  # n_agents, batch sizes of the extra table
SYNC_ENVS = 16
REPEATS = 3


def timed(step, seconds: float) -> float:
    """Calls of ``step`` per second: the best of REPEATS runs of ``seconds / REPEATS`` each."""
    for _ in range(3):  # warm-up: caches, first allocations
        step()
    best = 0.0
    for _ in range(REPEATS):
        calls, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds / REPEATS:
            step()
            calls += 1
        best = max(best, calls / elapsed)
    return best


def bench_core(batch_size: int, n_agents: int, seconds: float, config=None) -> float:
    """Agent-steps per second of ``DeliveryEnv`` on 10x10 (random valid actions, autoreset);
    ``config``: another problem with ``n_agents`` drones (default: the 10x10 template)."""
    config = DeliveryConfig(n_agents=n_agents) if config is None else config
    env = DeliveryEnv(config, batch_size=batch_size, seed=0)
    rng = np.random.default_rng(0)
    shape = (batch_size, n_agents)

    def step():
        actions = np.where(env.active(), rng.integers(1, 5, size=shape), 0)
        _, terminated, truncated, _ = env.step(actions)
        done = terminated | truncated
        if done.any():
            env.reset(mask=done)

    return timed(step, seconds) * batch_size * n_agents


def bench_sync_vector_env(seconds: float) -> float:
    """Steps per second (= agent-steps: one drone each) of SyncVectorEnv(16 x DeliveryGymEnv)."""
    envs = gym.vector.SyncVectorEnv([DeliveryGymEnv for _ in range(SYNC_ENVS)])
    rng = np.random.default_rng(0)
    _, info = envs.reset(seed=0)
    state = {"mask": info["action_mask"]}

    def step():
        # Under NEXT_STEP autoreset an ended episode ignores its action, so the last mask is
        # always safe to sample from.
        mask = state["mask"]
        actions = np.where(mask[:, 1] == 1, rng.integers(1, 5, size=SYNC_ENVS), 0)
        *_, info = envs.step(actions)
        state["mask"] = info["action_mask"]

    rate = timed(step, seconds) * SYNC_ENVS
    envs.close()
    return rate


def write_results(update: dict) -> None:
    """Merge ``update`` into RESULTS (other keys kept), atomically."""
    update_json(RESULTS, update)


def main() -> None:
    """Print the throughput tables and update RESULTS."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="about 0.3 s per figure, not 1.5")
    args = parser.parse_args()
    seconds = 0.3 if args.quick else 1.5

    print(f"delivery env throughput, 10x10, random valid actions, best of {REPEATS}")
    print(f"{'batch':>8}{'agents':>8}{'steps/s':>14}{'agent-steps/s':>18}")
    rows = []
    for n_agents, batches in ((1, BATCHES), MANY_AGENTS):
        for b in batches:
            rate = bench_core(b, n_agents, seconds)
            rows.append({"batch_size": b, "n_agents": n_agents, "agent_steps_per_s": rate})
            print(f"{b:>8}{n_agents:>8}{rate / (b * n_agents):>14,.0f}{rate:>18,.0f}")

    sync = bench_sync_vector_env(seconds)
    best = max(r["agent_steps_per_s"] for r in rows if r["n_agents"] == 1)
    print(f"\nSyncVectorEnv({SYNC_ENVS} x DeliveryGymEnv): {sync:,.0f} steps/s")
    print(f"best batched, 1 agent: {best:,.0f} agent-steps/s = {best / sync:,.0f}x SyncVectorEnv")

    write_results(
        {
            "env_agent_steps_per_s": round(best),
            "sync_vector_env_steps_per_s": round(sync),
            "speedup_vs_sync_vector_env": round(best / sync, 1),
            "by_batch": [dict(r, agent_steps_per_s=round(r["agent_steps_per_s"])) for r in rows],
            "machine": {"nproc": len(os.sched_getaffinity(0)), "numpy": np.__version__},
            "date": datetime.date.today().isoformat(),
        }
    )
    print(f"updated {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
