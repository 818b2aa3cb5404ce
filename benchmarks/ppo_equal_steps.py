"""PPO's levers at equal env steps: a check of ``benchmarks/ppo_levers.py``'s choice.

``ppo_levers.py`` sizes each candidate's run to the same training time from a short speed
probe. Candidates that cost the same per step (the learning rates) can then train for very
different numbers of steps when the machine's speed drifts between their probes
(``docs/performance.md``). This check trains
the named candidates (``ppo_levers.CANDIDATES``) for the same ``--steps`` each, on the same
tuning seeds and tuning tasks, so that the learning rate is the only difference between them.
The levers that cost next to nothing per step (``ppo_levers.CANDIDATES`` from
``lr8e-3_lambda0.98`` on: GAE's lambda, the entropy schedule, the value clip, the gradient-norm
clip, observation normalisation, the curriculum) are compared the same way, each a change to
the study's learner, so equal steps are about equal training time for them too.

``--float32`` runs the networks in float32 (``PPOConfig(bf16=False)``): on a CPU without bf16
units torch emulates the bfloat16 products many times slower (``docs/performance.md``), and
the check is then about the levers, not the study's exact numerics.

Writes ``results/ppo_equal_steps.json`` (or ``--out``): each candidate's runs (env steps, wall
time, curve and score, one per tuning seed), their mean, and the protocol. Runs made apart
(``--only``, ``--seeds``) under the same protocol join the record already there, by candidate
and seed; a record of another protocol stops the run, untouched.

Run: ``python benchmarks/ppo_equal_steps.py --float32 --only critic64_wide_e2_lr4e-3
critic64_wide_e2_lr8e-3 [--seeds 100 101]`` (the cores to itself; ``docs/performance.md`` gives
the run times).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from ppo_levers import BEFORE, CANDIDATES, TUNING_TASK_SEED, machine_setup, scored_run

from dronelib.common.io import read_json, to_jsonable, update_json
from dronelib.env.delivery import DeliveryConfig
from dronelib.learn.diagnostics import exact_scorer
from dronelib.study.profiles import ppo_config

RESULTS = Path(__file__).resolve().parents[1] / "results" / "ppo_equal_steps.json"
STEPS = 896 * 4096 * 8
"""Default env steps a run: 896 rollouts of the study's learner (4096 envs x 8 steps)."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=STEPS, help="env steps a run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[100], help="tuning seeds")
    parser.add_argument("--tasks", type=int, default=300, help="tuning tasks scored exactly")
    parser.add_argument("--float32", action="store_true", help="bf16=False")
    parser.add_argument("--only", nargs="+", choices=sorted(CANDIDATES), required=True)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    protocol = {
        "env_steps": args.steps,
        "bf16": not args.float32,
        "tuning_seeds": args.seeds,
        "tuning_tasks": args.tasks,
        "tuning_task_seed": TUNING_TASK_SEED,
        "metric": "mean ratio to the exact optimum over the tuning seeds",
    }
    earlier = {}
    if args.out.is_file():
        record = read_json(args.out, "PPO equal-steps record")
        theirs = dict(record.get("protocol") or {})
        seeds = theirs.pop("tuning_seeds", None)
        if theirs != {k: v for k, v in protocol.items() if k != "tuning_seeds"} or seeds is None:
            raise SystemExit(
                f"{args.out} holds a record of another protocol ({record.get('protocol')}); "
                "pass --out with another path"
            )
        earlier = record.get("candidates", {})
        protocol["tuning_seeds"] = sorted(set(seeds) | set(args.seeds))
    delivery = DeliveryConfig()
    scorer = exact_scorer(delivery, args.tasks, TUNING_TASK_SEED)
    rows = {}
    for name in args.only:
        base = dataclasses.replace(
            ppo_config("full"), **{**BEFORE, **CANDIDATES[name]}, bf16=not args.float32
        )
        runs = []
        for seed in args.seeds:
            config = dataclasses.replace(
                base, seed=seed, total_env_steps=args.steps, eval_every=max(1, args.steps // 4)
            )
            runs.append(scored_run(name, config, delivery, scorer, progress=True))
        # A seed run again replaces its earlier run; the other seeds' runs are kept.
        kept = [r for r in earlier.get(name, {}).get("runs", []) if r["seed"] not in args.seeds]
        runs = sorted(kept + runs, key=lambda r: r["seed"])
        rows[name] = {
            "change": to_jsonable(CANDIDATES[name]),
            "mean_ratio_to_optimum": float(np.mean([r["ratio_to_optimum"] for r in runs])),
            "runs": runs,
        }
    rows = {**earlier, **rows}
    print(json.dumps({k: round(v["mean_ratio_to_optimum"], 4) for k, v in rows.items()}))
    update_json(
        args.out,
        {
            "candidates": rows,
            "protocol": protocol,
            "setup": machine_setup(),
        },
    )


if __name__ == "__main__":
    main()
