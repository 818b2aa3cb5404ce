"""PPO's levers at equal wall time: which config learns the most in a fixed budget.

The protocol that chose the study's drone learner (``study.profiles.ppo_config("full")``). Each
candidate is a change to ``BEFORE``, the learner before it. A candidate's speed is measured
first, in a short run (``--probe-rollouts`` rollouts with updates, after as many warm-up
rollouts), and its run is then sized to the budget: ``total_env_steps`` = speed x
``--budget-s``, so that its learning-rate and entropy schedules run their whole course in that
time. It trains on the tuning seeds (``--seeds``, none of them a reported seed), and its greedy
actor is scored exactly (``learn.diagnostics.exact_scorer``) on ``--tasks`` tuning tasks drawn
with ``TUNING_TASK_SEED``, which no reported figure uses. The winner has the highest mean ratio
to the optimum over the tuning seeds.

Candidates (``CANDIDATES``): the levers that buy speed (a smaller critic, wider and shorter
rollouts, fewer epochs), that spend it (smaller minibatches), and the learning rate; then, on
the study's learner (``LR8E3``), levers that cost next to nothing per step: GAE's lambda, the
entropy schedule, a value clip, the gradient-norm clip, observation normalisation and the
study's curriculum levels (``benchmarks/ppo_equal_steps.py`` compares those at equal env
steps, which for them is about equal time); and a narrower actor, (128, 128), which buys speed.

``--float32`` runs every candidate without the bfloat16 autocast, on CPUs without bf16 units
(where bf16 is emulated, many times slower); it is a protocol of its own, so its record goes to
its own ``--out``.

The machine's speed drifts by up to about 20% within an hour, so a run's training time can miss
its budget by that much; each row records the time it took.

Writes ``results/ppo_levers.json`` (or ``--out``): every candidate's speed, env steps, wall time,
curve and scores, the protocol and the winner. Candidates run apart (``--only``) under the same
protocol join the record already there, and the winner is chosen over all of them; a record of
another protocol stops the run, untouched.

Run: ``python benchmarks/ppo_levers.py [--budget-s 240] [--seeds 100] [--tasks 300] [--float32]``
(one budget per candidate and seed, with the cores to itself).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
from pathlib import Path

import numpy as np
import torch

from dronelib.common.io import read_json, to_jsonable, update_json
from dronelib.env.delivery import DeliveryConfig
from dronelib.learn.diagnostics import exact_scorer
from dronelib.learn.ppo import train_ppo
from dronelib.study.profiles import ppo_config

RESULTS = Path(__file__).resolve().parents[1] / "results" / "ppo_levers.json"
TUNING_TASK_SEED = 31_337
"""Seed of the tuning tasks (``DeliveryEnv(delivery, tasks, seed)``); no reported figure uses it."""
BEFORE = {
    "num_envs": 512,
    "num_steps": 64,
    "epochs": 4,
    "minibatch_size": 8192,
    "lr": 1e-3,
    "critic_hidden": None,
}
"""The drone learner the protocol started from (its 48M-step runs), on top of
``ppo_config("full")``'s threads and bf16; each candidate is a change to it."""
WIDE_E2 = {"critic_hidden": (64, 64), "num_envs": 4096, "num_steps": 8, "epochs": 2}
LR8E3 = {**WIDE_E2, "lr": 8e-3}
CANDIDATES = {
    "before": {},
    "critic64_wide": {"critic_hidden": (64, 64), "num_envs": 2048, "num_steps": 16},
    "critic64_wide_e2": WIDE_E2,
    "critic64_wide_e2_mb4k": {**WIDE_E2, "minibatch_size": 4096},
    "critic64_wide_e1_mb4k": {**WIDE_E2, "epochs": 1, "minibatch_size": 4096},
    "critic64_wide_e2_lr2e-3": {**WIDE_E2, "lr": 2e-3},
    "critic64_wide_e2_lr4e-3": {**WIDE_E2, "lr": 4e-3},
    "critic64_wide_e2_lr8e-3": LR8E3,
    "critic64_wide_e2_lr16e-3": {**WIDE_E2, "lr": 1.6e-2},
    "lr8e-3_lambda0.98": {**LR8E3, "gae_lambda": 0.98},
    "lr8e-3_ent0.01": {**LR8E3, "ent_coef": 0.01, "ent_coef_end": 0.001},
    "lr8e-3_ent0.04": {**LR8E3, "ent_coef": 0.04, "ent_coef_end": 0.004},
    "lr8e-3_value_clip0.2": {**LR8E3, "value_clip": 0.2},
    "lr8e-3_grad_norm2": {**LR8E3, "max_grad_norm": 2.0},
    "lr8e-3_obs_norm": {**LR8E3, "obs_norm": True},
    "lr8e-3_curriculum0.1": {**LR8E3, "curriculum": (0.1, 0.1)},
    "lr8e-3_actor128": {**LR8E3, "hidden": (128, 128)},
}
"""Name -> change to ``BEFORE`` (``before``: none)."""


def speed(config, delivery: DeliveryConfig, rollouts: int) -> float:
    """Env steps per second of training time (updates included) over ``rollouts`` rollouts,
    after as many warm-up rollouts (the first ones pay for allocations and kernel set-up, so a
    rate that counted them would size every run short)."""
    batch = config.num_envs * config.num_steps
    probe = dataclasses.replace(
        config, total_env_steps=2 * rollouts * batch, eval_every=rollouts * batch
    )
    log = train_ppo(probe, delivery, progress=False).log
    return (log[-1]["env_steps"] - log[1]["env_steps"]) / (log[-1]["wall_s"] - log[1]["wall_s"])


def machine_setup() -> dict:
    """The machine a record was made on: cores, torch's CPU capability, the date."""
    return {
        "nproc": len(os.sched_getaffinity(0)),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "date": datetime.date.today().isoformat(),
    }


def scored_run(name: str, config, delivery: DeliveryConfig, scorer, progress=False) -> dict:
    """Train ``config`` with ``scorer`` as its eval and print its last score: the record of
    one run (seed, env steps, updates, wall time, score and curve)."""
    result = train_ppo(config, delivery, eval_fn=scorer, progress=progress)
    last = result.log[-1]
    print(
        f"{name:<24} seed {config.seed}: {last['env_steps']:>11,} steps in "
        f"{result.wall_s:6.1f} s, ratio {last['ratio_to_optimum']:.4f}",
        flush=True,
    )
    return {
        "seed": config.seed,
        "env_steps": last["env_steps"],
        "updates": last["updates"],
        "wall_s": result.wall_s,
        "ratio_to_optimum": last["ratio_to_optimum"],
        "regret_mean": last["regret_mean"],
        "curve": [
            {k: row[k] for k in ("env_steps", "wall_s", "ratio_to_optimum")} for row in result.log
        ],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget-s", type=float, default=240.0, help="training seconds a run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[100], help="tuning seeds")
    parser.add_argument("--tasks", type=int, default=300, help="tuning tasks scored exactly")
    parser.add_argument("--probe-rollouts", type=int, default=4)
    parser.add_argument("--only", nargs="+", choices=sorted(CANDIDATES), default=None)
    parser.add_argument(
        "--float32",
        action="store_true",
        help="no bfloat16 autocast, for CPUs without bf16 units (a protocol of its own)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    protocol = {
        "budget_s": args.budget_s,
        "tuning_seeds": args.seeds,
        "tuning_tasks": args.tasks,
        "tuning_task_seed": TUNING_TASK_SEED,
        "probe_rollouts": args.probe_rollouts,
        "metric": "mean ratio to the exact optimum over the tuning seeds",
        **({"float32": True} if args.float32 else {}),
    }
    # Candidates run apart (--only) under the same protocol join one record; a record of
    # another protocol is the user's, and is not replaced.
    earlier = {}
    if args.out.is_file():
        record = read_json(args.out, "PPO levers record")
        if record.get("protocol") != protocol:
            raise SystemExit(
                f"{args.out} holds a record of another protocol ({record.get('protocol')}); "
                "pass --out with another path"
            )
        earlier = record.get("candidates", {})
    delivery = DeliveryConfig()
    scorer = exact_scorer(delivery, args.tasks, TUNING_TASK_SEED)
    names = args.only or list(CANDIDATES)
    rows = {}
    for name in names:
        change = {**BEFORE, **CANDIDATES[name], **({"bf16": False} if args.float32 else {})}
        base = dataclasses.replace(ppo_config("full"), **change)
        rate = speed(base, delivery, args.probe_rollouts)
        steps = int(rate * args.budget_s)
        runs = []
        for seed in args.seeds:
            config = dataclasses.replace(
                base, seed=seed, total_env_steps=steps, eval_every=max(1, steps // 4)
            )
            runs.append(scored_run(name, config, delivery, scorer))
        ratios = [r["ratio_to_optimum"] for r in runs]
        rows[name] = {
            "change": to_jsonable(CANDIDATES[name]),
            "probe_env_steps_per_s": rate,
            "mean_ratio_to_optimum": float(np.mean(ratios)),
            "runs": runs,
        }
    rows = {**earlier, **rows}
    winner = max(rows, key=lambda k: rows[k]["mean_ratio_to_optimum"])
    print(f"\nwinner at {args.budget_s:.0f} s a run: {winner}")
    print(json.dumps({k: round(v["mean_ratio_to_optimum"], 4) for k, v in rows.items()}))
    update_json(
        args.out,
        {
            "candidates": rows,
            "winner": winner,
            "protocol": protocol,
            "setup": machine_setup(),
        },
    )


if __name__ == "__main__":
    main()
