"""PPO training throughput on 10x10 single-drone delivery, updates included, and its levers.

Setup: the study's drone learner (``study.profiles.ppo_config("full")``: 4096 envs x 8 steps a
rollout, 2 epochs of minibatch 8192, actor (256, 256), critic (64, 64), the relative
observation, bf16 on its two threads) and variants of it, alternated in one process, each run
for ``--rollouts`` rollouts after as many warm-up rollouts (``ppo_levers.speed``), with no
evaluation. Rate: env steps per second of ``train_ppo``'s training time (collection and
updates), the best of ``--repeats`` runs. The variants:

- ``before``: the learner before ``benchmarks/ppo_levers.py`` chose this one (``BEFORE``: 512
  envs x 64 steps, 4 epochs, a (256, 256) critic), and ``before_*``: it with one lever each
  (the smaller critic, the wide and short rollout, 2 epochs);
- ``threads1``: one torch thread;
- ``sparse``: both networks read the hot slots of the one-hot code (``sparse_input``,
  ``QNetwork.forward_slots``: the first layer an embedding sum instead of a dense product);
- ``fp32`` and ``fp32_sparse``: no bfloat16 autocast (``bf16=False``); bf16 pays only on CPUs
  with AVX512-BF16 or AMX, and is emulated, many times slower, on the others;
- ``actor128`` and ``fp32_actor128``: a (128, 128) actor (``ppo_levers.py``'s
  ``lr8e-3_actor128``), in bf16 and in float32.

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
from ppo_levers import BEFORE, speed

from dronelib.common.io import update_json
from dronelib.env.delivery import DeliveryConfig
from dronelib.study.profiles import ppo_config

RESULTS = Path(__file__).resolve().parents[1] / "results" / "benchmarks.json"
VARIANTS = {
    "study": {},
    "before": BEFORE,
    "before_critic64": {**BEFORE, "critic_hidden": (64, 64)},
    "before_wide": {**BEFORE, "num_envs": 4096, "num_steps": 8},
    "before_e2": {**BEFORE, "epochs": 2},
    "threads1": {"threads": 1},
    "sparse": {"sparse_input": True},
    "fp32": {"bf16": False},
    "fp32_sparse": {"bf16": False, "sparse_input": True},
    "actor128": {"hidden": (128, 128)},
    "fp32_actor128": {"bf16": False, "hidden": (128, 128)},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=2, help="rollouts (and updates) a run")
    parser.add_argument("--repeats", type=int, default=2, help="runs per variant (best of)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    base = ppo_config("full")
    delivery = DeliveryConfig()
    configs = {k: dataclasses.replace(base, **change) for k, change in VARIANTS.items()}
    rates: dict[str, list[float]] = {k: [] for k in configs}
    for _ in range(args.repeats):
        for name, config in configs.items():  # alternated: the machine's drift hits all alike
            rates[name].append(speed(config, delivery, args.rollouts))
            print(f"{name:<14} {rates[name][-1]:>12,.0f} env steps/s", flush=True)
    best = {k: max(v) for k, v in rates.items()}
    print(f"\nPPO with updates, {args.rollouts} rollouts a run, best of {args.repeats}:")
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
                    "rollouts_per_run": args.rollouts,
                    "warmup_rollouts": args.rollouts,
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
