"""PPO training throughput on 10x10 single-drone delivery, updates included, and its levers.

Setup: the study's drone learner (``study.profiles.ppo_config("full")``: 512 envs x 64 steps a
rollout, 4 epochs of minibatch 8192, hidden (256, 256), the relative observation, bf16 on its
two threads), run for ``--rollouts`` rollouts with no evaluation. Rate: env steps per second of
``train_ppo``'s training time (collection and updates), the best of ``--repeats`` runs. Each
lever is a variant of that config, alternated with it in the same process:

- ``fp32``: no bfloat16 autocast (``bf16=False``); bf16 pays only on CPUs with AVX512-BF16 or
  AMX, and is emulated, many times slower, on the others;
- ``fp32_sparse``: that, and both networks read the hot slots of the one-hot code
  (``sparse_input``, ``QNetwork.forward_slots``: the first layer an embedding sum instead of a
  dense product).

The setup records torch's CPU capability (``torch.backends.cpu.get_cpu_capability()``), since
the figures depend on it more than on anything else.

Updates ``ppo_env_steps_per_s`` (the study's config) and ``ppo_throughput`` (every variant, the
setup) in ``results/benchmarks.json`` (or ``--out``), keeping its other keys.

Run: ``python benchmarks/ppo_throughput.py [--rollouts 2] [--repeats 2] [--out FILE]``
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
from pathlib import Path

import torch

from dronelib.common.io import update_json
from dronelib.env.delivery import DeliveryConfig
from dronelib.learn.ppo import train_ppo
from dronelib.study.profiles import ppo_config

RESULTS = Path(__file__).resolve().parents[1] / "results" / "benchmarks.json"
VARIANTS = {
    "study": {},
    "fp32": {"bf16": False},
    "fp32_sparse": {"bf16": False, "sparse_input": True},
}


def rate(config, delivery: DeliveryConfig) -> float:
    """Env steps per second of one run's training time (updates included)."""
    result = train_ppo(config, delivery, progress=False)
    return result.log[-1]["env_steps"] / result.wall_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=2, help="rollouts (and updates) a run")
    parser.add_argument("--repeats", type=int, default=2, help="runs per variant (best of)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    base = ppo_config("full")
    steps = args.rollouts * base.num_envs * base.num_steps
    base = dataclasses.replace(base, total_env_steps=steps, eval_every=steps)
    delivery = DeliveryConfig()
    configs = {k: dataclasses.replace(base, **change) for k, change in VARIANTS.items()}
    rates: dict[str, list[float]] = {k: [] for k in configs}
    for _ in range(args.repeats):
        for name, config in configs.items():  # alternated: the machine's drift hits all alike
            rates[name].append(rate(config, delivery))
            print(f"{name:<14} {rates[name][-1]:>12,.0f} env steps/s", flush=True)
    best = {k: max(v) for k, v in rates.items()}
    print(f"\nPPO with updates, {steps:,} env steps a run, best of {args.repeats}:")
    for name, value in best.items():
        print(f"  {name:<14} {value:>12,.0f} env steps/s ({value / best['study']:.2f}x)")
    update_json(
        args.out,
        {
            "ppo_env_steps_per_s": best["study"],
            "ppo_throughput": {
                "best_env_steps_per_s": best,
                "runs_env_steps_per_s": rates,
                "setup": {
                    "env_steps_per_run": steps,
                    "threads": base.threads,
                    "bf16": base.bf16,
                    "nproc": len(os.sched_getaffinity(0)),
                    "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                    "date": datetime.date.today().isoformat(),
                },
            },
        },
    )


if __name__ == "__main__":
    main()
