"""DQN training throughput on 10x10 single-agent delivery, and where the time goes.

Setup: one-hot observations, 64 episodes per env step, batch 256, hidden (256, 256), uniform
replay, one gradient step per 64 env steps (train_every=64). Prints env steps/s and gradient
steps/s of the whole training loop (best of 3 runs), the same two rates for collection alone
and learning alone, and a cProfile breakdown of the loop (fractions of its time; cProfile's own
overhead inflates the Python-heavy parts a little). Updates ``train_env_steps_per_s``,
``train_gradient_steps_per_s`` and ``train_profile`` in ``results/benchmarks.json`` (or
``--out``), keeping its other keys.

Run: ``python benchmarks/train_throughput.py [--threads N] [--steps N] [--out FILE]``
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import os
import pstats
import time
from pathlib import Path

import torch

from dronelib.common.io import update_json
from dronelib.env.delivery import DeliveryConfig
from dronelib.learn import dqn
from dronelib.learn.tasks import DeliveryTask

RESULTS = Path(__file__).resolve().parents[1] / "results" / "benchmarks.json"
NUM_ENVS = 64
REPEATS = 3  # best of, so a busy machine shows less of its noise
MAKE_TASK = functools.partial(DeliveryTask, DeliveryConfig("delivery_10x10"), obs="onehot")


def config(steps: int, **changes) -> dqn.DQNConfig:
    base = dict(
        total_env_steps=steps,
        num_envs=NUM_ENVS,
        hidden=(256, 256),
        batch_size=256,
        buffer_size=100_000,
        learning_starts=4 * NUM_ENVS,
        train_every=NUM_ENVS,
        gradient_steps=1,
        eval_every=10**9,
        eval_episodes=0,
    )
    return dqn.DQNConfig(**{**base, **changes})


def loop_rates(steps: int) -> tuple[float, float]:
    """(env steps/s, gradient steps/s) of the fastest of REPEATS whole training runs."""
    dqn.train(config(steps // 4), MAKE_TASK, progress=False)  # warm-up: first-call costs
    walls = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        result = dqn.train(config(steps), MAKE_TASK, progress=False)
        walls.append(time.perf_counter() - start)
    last = result.log[-1]
    return last["env_steps"] / min(walls), last["gradient_steps"] / min(walls)


def part_rates(iterations: int) -> tuple[float, float]:
    """(env steps/s of collection alone, gradient steps/s of learning alone)."""
    run = dqn._Run(config(10**9), MAKE_TASK, None)
    for _ in range(16):  # fill the buffer past one batch
        run.collect()
    collect, learn = [], []
    for _ in range(REPEATS):
        start = time.perf_counter()
        for _ in range(iterations):
            run.collect()
        collect.append(iterations * NUM_ENVS / (time.perf_counter() - start))
        start = time.perf_counter()
        for _ in range(iterations // 4):
            run.gradient_step()
        learn.append((iterations // 4) / (time.perf_counter() - start))
    return max(collect), max(learn)


# Buckets of the breakdown: (file suffix, function name[, only when called from this]).
BUCKETS = {
    "env_step": [("dronelib/learn/tasks.py", "step"), ("dronelib/learn/tasks.py", "reset")],
    "encoder": [("dronelib/learn/tasks.py", "observe")],
    "action_mask": [("dronelib/learn/tasks.py", "action_mask")],
    "acting": [
        ("torch/nn/modules/module.py", "_wrapped_call_impl", "collect"),
        ("dronelib/learn/dqn.py", "select_actions"),
    ],
    "nstep": [("dronelib/learn/dqn.py", "push")],
    "replay_add": [("dronelib/learn/replay.py", "add_batch")],
    "replay_sample": [("dronelib/learn/replay.py", "sample")],
    "forward": [
        ("torch/nn/modules/module.py", "_wrapped_call_impl", "gradient_step"),
        ("dronelib/learn/dqn.py", "td_target"),
        ("torch/nn/functional.py", "huber_loss"),
    ],
    "backward": [("torch/_tensor.py", "backward")],
    "optimizer": [
        ("torch/optim/optimizer.py", "wrapper"),
        ("torch/nn/utils/clip_grad.py", "_no_grad_wrapper", "gradient_step"),
        ("torch/_compile.py", "inner", "gradient_step"),  # zero_grad's wrapper
    ],
}


def _cumtime(stats: dict, suffix: str, name: str, caller: str | None = None) -> float:
    total = 0.0
    for (path, _, func), (_, _, _, cum, callers) in stats.items():
        if func != name or not path.endswith(suffix):
            continue
        if caller is None:
            total += cum
        else:
            total += sum(c[3] for (_, _, f), c in callers.items() if f == caller)
    return total


def profile(steps: int) -> dict:
    """Fractions of the training loop's time per bucket (and 'other')."""
    profiler = cProfile.Profile()
    profiler.enable()
    dqn.train(config(steps), MAKE_TASK, progress=False)
    profiler.disable()
    stats = pstats.Stats(profiler).stats
    total = _cumtime(stats, "dronelib/learn/dqn.py", "_loop")
    if total <= 0:  # the profile found no training loop: the buckets name stale modules
        raise SystemExit("profile: dronelib/learn/dqn.py's _loop was not in the profile")
    out = {k: sum(_cumtime(stats, *spec) for spec in specs) / total for k, specs in BUCKETS.items()}
    out["other"] = 1.0 - sum(out.values())
    return {k: round(v, 4) for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--steps", type=int, default=64 * 1500, help="env steps of the run")
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON file to update")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"10x10 delivery, 1 drone, one-hot, num_envs {NUM_ENVS}, batch 256, hidden (256, 256)")
    print(f"torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} cores")
    env_rate, grad_rate = loop_rates(args.steps)
    collect, learn = part_rates(400)
    print(f"training loop:   {env_rate:10,.0f} env steps/s  {grad_rate:8,.1f} gradient steps/s")
    print(f"collection only: {collect:10,.0f} env steps/s (act + env + encode + replay add)")
    print(f"learning only:   {learn:10,.1f} gradient steps/s (sample + fwd + bwd + Adam)")
    fractions = profile(args.steps // 3)
    print("profile of the training loop (fraction of time):")
    for key, value in sorted(fractions.items(), key=lambda kv: -kv[1]):
        print(f"  {key:<14}{value:7.1%}")
    update_json(
        args.out,
        {
            "train_env_steps_per_s": round(env_rate, 1),
            "train_gradient_steps_per_s": round(grad_rate, 2),
            "train_profile": fractions,
        },
    )
    print(f"updated {args.out}")


if __name__ == "__main__":
    main()
