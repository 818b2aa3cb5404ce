"""Scaling to large fleets: one joint decision for 10,000 drones, Hungarian on the critic's
values for 1000, and
the batched env's throughput at 10,000 drones (issue #13, notebook 07).

Three measurements on the 10x10 template with ``shared_cells=True`` (its 90 free cells hold
only 30 drones on distinct cells), the study's drone network being PPO's actor
(``models/ppo_seed0.pt``, notebook 05), torch on one thread unless said:

1. **Inference**: the median latency of one greedy joint decision (encode, forward pass, mask,
   argmax: ``QPolicy.act`` via ``study.assignment.decision_latency_ms``) for 10,000 drones in
   one episode (target <= 30 ms), on ``--threads`` torch threads (default: every core; the key
   ``inference_10000_agents_ms``) and on one (``inference_10000_agents_1_thread_ms``).
2. **Hungarian on the critic's values, 1000 drones and 1000 packets**: the critic's value
   matrix (``models/ppo_seed0_critic.pt``, ``assign.values.critic_value_matrix``: one batched
   forward pass over the distinct (start cell, task) pairs) plus ``linear_sum_assignment``; the
   median over ``--fleets`` random fleets, and its two parts (target <= 2 s).
3. **Env throughput at 10,000 drones**: agent-steps per second of ``DeliveryEnv`` with random
   valid actions and autoreset, as ``benchmarks/env_throughput.py`` drives it, for batch 1 x
   10,000 drones and batch 100 x 100; the best of ``REPEATS`` timed runs each.

Writes ``inference_10000_agents_ms``, ``inference_10000_agents_1_thread_ms``,
``hungarian_value_1000_agents_s``,
``env_agent_steps_per_s_10000`` and a ``scaling`` block into ``results/benchmarks.json``
(read-modify-write: other keys are kept). About half a minute.

Run: ``python benchmarks/scaling.py [--fleets 5] [--seconds 1.5] [--threads N] [--model PATH]
[--critic PATH] [--out PATH]``
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from pathlib import Path

import numpy as np
import torch

# A script beside this one (python benchmarks/scaling.py puts benchmarks/ on the path).
from env_throughput import REPEATS, bench_core

from dronelib.assign.values import critic_value_matrix
from dronelib.common.io import update_json
from dronelib.env.delivery import DeliveryConfig
from dronelib.solve.exact import optimal_assignment
from dronelib.study.assignment import decision_latency_ms
from dronelib.study.drone_policy import critic_model_path, ppo_model_path, read_drone_policy
from dronelib.study.scaling import draw_fleet

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results" / "benchmarks.json"
MAP = "delivery_10x10"
INFERENCE_AGENTS = 10_000
HUNGARIAN_AGENTS = 1000
ENV_SHAPES = ((1, 10_000), (100, 100))  # (batch_size, n_agents)


def bench_env(batch_size: int, n_agents: int, seconds: float) -> float:
    """Agent-steps per second of ``DeliveryEnv`` on 10x10 with shared cells (random valid
    actions, autoreset), driven as ``env_throughput.bench_core`` drives it."""
    cfg = DeliveryConfig(MAP, n_agents=n_agents, shared_cells=True)
    return bench_core(batch_size, n_agents, seconds, cfg)


def measure_hungarian_value(critic, obs: str, fleets: int, seed: int) -> dict:
    """Median seconds (and the parts) of Hungarian on the critic's values for 1000 drones, over
    ``fleets`` random fleets, after one untimed warm-up fleet."""
    cfg = DeliveryConfig(MAP, n_agents=HUNGARIAN_AGENTS, shared_cells=True)
    critic_value_matrix(critic, cfg, *draw_fleet(cfg.with_(n_agents=10), [seed, 99]), obs)
    matrix_s, lap_s, totals = [], [], []
    for k in range(fleets):
        starts, packets, dests = draw_fleet(cfg, [seed, k])
        t0 = time.perf_counter()
        q = critic_value_matrix(critic, cfg, starts, packets, dests, obs)
        t1 = time.perf_counter()
        optimal_assignment(q)
        t2 = time.perf_counter()
        matrix_s.append(t1 - t0)
        lap_s.append(t2 - t1)
        totals.append(t2 - t0)
    return {
        "total_s": float(np.median(totals)),
        "matrix_s": float(np.median(matrix_s)),
        "lap_s": float(np.median(lap_s)),
        "fleets": fleets,
    }


def main() -> None:
    """Print the figures and update RESULTS."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fleets", type=int, default=5, help="1000-drone fleets to time")
    parser.add_argument("--seconds", type=float, default=1.5, help="per env throughput figure")
    parser.add_argument("--repeat", type=int, default=50, help="decisions timed (median)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--threads",
        type=int,
        default=len(os.sched_getaffinity(0)),
        help="torch threads of the 10,000-drone decision (default: every core; 1 is also timed)",
    )
    parser.add_argument("--model", type=Path, default=ppo_model_path(ROOT, 0))
    parser.add_argument("--critic", type=Path, default=critic_model_path(ROOT, 0))
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        q_network, meta, critic = read_drone_policy(args.model, args.critic)
    except FileNotFoundError as error:
        parser.error(f"--model/--critic: {error}")
    obs = meta["obs"]

    cfg = DeliveryConfig(MAP, n_agents=INFERENCE_AGENTS, shared_cells=True)
    # A decision for a whole fleet may use every core of the machine; the one-thread figure is
    # kept beside it (the forward pass is about 85% of the time).
    inference = {}
    for threads in sorted({1, args.threads}):
        torch.set_num_threads(threads)
        inference[threads] = decision_latency_ms(
            q_network, cfg, obs, episodes=1, repeat=args.repeat
        )
        print(
            f"one joint decision, {INFERENCE_AGENTS:,} drones ({args.model.name}, obs {obs!r}, "
            f"{threads} thread(s)): {inference[threads]:.2f} ms (median of {args.repeat}; "
            "target <= 30 ms)"
        )
    torch.set_num_threads(1)
    inference_ms = inference[args.threads]

    hungarian = measure_hungarian_value(critic, obs, args.fleets, args.seed)
    print(
        f"Hungarian on the critic's values, {HUNGARIAN_AGENTS} drones x {HUNGARIAN_AGENTS} "
        f"packets: {hungarian['total_s']:.3f} s (value matrix {hungarian['matrix_s']:.3f} s + "
        f"assignment {hungarian['lap_s']:.3f} s; median of {args.fleets} fleets; target <= 2 s)"
    )

    print(
        f"\ndelivery env throughput, 10x10, shared cells, random valid actions, best of {REPEATS}"
    )
    print(f"{'batch':>8}{'agents':>8}{'steps/s':>14}{'agent-steps/s':>18}")
    env_rows = []
    for batch_size, n_agents in ENV_SHAPES:
        rate = bench_env(batch_size, n_agents, args.seconds)
        env_rows.append(
            {"batch_size": batch_size, "n_agents": n_agents, "agent_steps_per_s": round(rate)}
        )
        print(f"{batch_size:>8}{n_agents:>8}{rate / (batch_size * n_agents):>14,.0f}{rate:>18,.0f}")
    best = max(r["agent_steps_per_s"] for r in env_rows)
    print(f"best at 10,000 agents: {best:,.0f} agent-steps/s")

    update_json(
        args.out,
        {
            "inference_10000_agents_ms": inference_ms,
            "inference_10000_agents_1_thread_ms": inference[1],
            "hungarian_value_1000_agents_s": hungarian["total_s"],
            "env_agent_steps_per_s_10000": best,
            "scaling": {
                "hungarian_value_1000_agents": hungarian,
                "env_10000_agents": env_rows,
                "inference_repeat": args.repeat,
                "inference_threads": args.threads,
                "threads": torch.get_num_threads(),
                "nproc": len(os.sched_getaffinity(0)),
                "date": datetime.date.today().isoformat(),
            },
        },
    )
    print(f"updated {args.out}")


if __name__ == "__main__":
    main()
