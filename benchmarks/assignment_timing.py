"""Packet assignment for 10 drones on 10x10, and one joint decision: wall times and quality.

Three parts (paper Figs. 16-17, claim C11; the paper reports 5.74 min for its 10-agent GA):

1. **GA with the learned drone policy** (``models/ppo_seed0.pt``, notebook 05): per random
   10-drone scenario, the time to tabulate the network's greedy policy for the scenario's 10
   tasks plus the GA's search; the quality is the exact expected return of the GA's assignment
   when the network flies it, as a fraction of the best assignment for this network (Hungarian
   on its exact values) and of the exact optimum. Also the Hungarian alternatives' times:
   on the exact values (exact solve + assignment) and on the critic's values of the policy
   (``models/ppo_seed0_critic.pt``, ``learn.critic``).
2. **GA with the exact policy** (``TaskExactPolicy``, solved once per scenario and not counted):
   what the GA reaches when the frozen policy is optimal, against as-given, random and greedy.
3. **Inference**: the latency of one joint decision (encode, forward pass, mask, argmax) of
   the network for 10 drones (one episode) and 1000 drones (100 episodes of 10, one batch).

Writes ``ga_10_agents_s``, ``ga_10_agents_fraction_of_optimum``, ``hungarian_10_agents_s``,
``hungarian_value_10_agents_s``, ``inference_10_agents_ms``, ``inference_1000_agents_ms`` and an
``assignment_timing`` block into ``results/benchmarks.json``.

Run: ``python benchmarks/assignment_timing.py [--scenarios 10] [--seed 0] [--model PATH]
[--critic PATH]``
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from dronelib.assign.baselines import (
    as_given,
    exact_values,
    greedy_nearest,
    random_assignment,
)
from dronelib.assign.ga import GAConfig, evolve
from dronelib.assign.scenario import exact_policy_for, flat_cells, random_scenarios
from dronelib.assign.values import critic_value_matrix, policy_value_matrix
from dronelib.common.io import update_json
from dronelib.env.delivery import DeliveryConfig
from dronelib.learn.policy import greedy_table_policy
from dronelib.solve.exact import assignment_value, optimal_assignment
from dronelib.study.assignment import decision_latency_ms
from dronelib.study.drone_policy import critic_model_path, ppo_model_path, read_drone_policy

N_AGENTS = 10
MAP = "delivery_10x10"
ROOT = Path(__file__).resolve().parents[1]


def measure_exact_policy(
    scenarios: int = 5, seed: int = 0, ga: GAConfig | None = None, verbose: bool = False
) -> dict:
    """Mean GA wall time, mean fraction of the optimum it reaches, and mean exact-optimum wall
    time over ``scenarios`` random 10-drone scenarios; also the per-scenario rows."""
    ga = ga if ga is not None else GAConfig()
    cfg = DeliveryConfig(MAP, n_agents=N_AGENTS)
    rng = np.random.default_rng([seed, 2])
    # A small untimed run first, so the timed ones do not pay for first-call set-up.
    warm = random_scenarios(cfg.with_(n_agents=3), 1, seed)[0]
    evolve(warm, exact_policy_for([warm], cfg), ga, cfg)
    rows = []
    for k, scenario in enumerate(random_scenarios(cfg, scenarios, seed)):
        t0 = time.perf_counter()
        policy = exact_policy_for([scenario], cfg)
        policy_s = time.perf_counter() - t0
        result = evolve(scenario, policy, replace(ga, seed=ga.seed + k), cfg)
        t0 = time.perf_counter()
        values = exact_values(scenario, cfg)
        optimal = optimal_assignment(values)[0]
        exact_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        optimal_assignment(values)
        lap_s = time.perf_counter() - t0
        best = assignment_value(values, optimal)
        rows.append(
            {
                "ga_s": result.wall_s,
                "generations": len(result.history) - 1,
                "evaluations": result.n_evaluations,
                "rollouts": result.n_rollouts,
                "ga": assignment_value(values, result.perm) / best,
                "ga_fitness": result.fitness / best,
                "as_given": assignment_value(values, as_given(scenario)) / best,
                "random": assignment_value(values, random_assignment(scenario, rng)) / best,
                "greedy": assignment_value(values, greedy_nearest(scenario, cfg)) / best,
                "optimum": best,
                "exact_s": exact_s,
                "lap_s": lap_s,
                "policy_s": policy_s,
            }
        )
    if verbose:
        _print(rows, ga)
    return {
        "ga_s": float(np.mean([r["ga_s"] for r in rows])),
        "ga_fraction_of_optimum": float(np.mean([r["ga"] for r in rows])),
        "greedy_fraction_of_optimum": float(np.mean([r["greedy"] for r in rows])),
        "as_given_fraction_of_optimum": float(np.mean([r["as_given"] for r in rows])),
        "hungarian_s": float(np.mean([r["exact_s"] for r in rows])),
        "rows": rows,
    }


def _print(rows: list[dict], ga: GAConfig) -> None:
    print(
        f"GA packet distribution, {N_AGENTS} drones on 10x10, exact policy; population "
        f"{ga.population}, <= {ga.generations} generations (patience {ga.patience}), "
        f"K = {ga.rollouts} rollouts, elite {ga.elite}, mutation {ga.mutation_rate}"
    )
    print("exact expected return as a fraction of the optimal assignment's")
    head = ("scen", "GA s", "gens", "evals", "GA", "GA fit", "given", "random", "greedy", "opt")
    print("".join(f"{h:>8}" for h in head) + f"{'exact s':>10}{'LAP ms':>8}")
    for k, r in enumerate(rows):
        print(
            f"{k:>8}{r['ga_s']:>8.3f}{r['generations']:>8}{r['evaluations']:>8}{r['ga']:>8.3f}"
            f"{r['ga_fitness']:>8.3f}{r['as_given']:>8.3f}{r['random']:>8.3f}{r['greedy']:>8.3f}"
            f"{r['optimum']:>8.3f}{r['exact_s']:>10.3f}{1e3 * r['lap_s']:>8.3f}"
        )
    mean = {key: np.mean([r[key] for r in rows]) for key in rows[0]}
    print(
        f"{'mean':>8}{mean['ga_s']:>8.3f}{mean['generations']:>8.1f}{mean['evaluations']:>8.0f}"
        f"{mean['ga']:>8.3f}{mean['ga_fitness']:>8.3f}{mean['as_given']:>8.3f}"
        f"{mean['random']:>8.3f}{mean['greedy']:>8.3f}{mean['optimum']:>8.3f}"
        f"{mean['exact_s']:>10.3f}{1e3 * mean['lap_s']:>8.3f}"
    )
    print(
        f"policy solve (not in GA time): {mean['policy_s']:.3f} s; 'GA fit' is the GA's own "
        f"K-rollout fitness (optimistic: it selected on that noise)"
    )


def measure_learned(
    q_network, critic, obs: str, scenarios: int = 10, seed: int = 0, ga: GAConfig | None = None
) -> dict:
    """The GA with the learned network (tabulation + search, timed) and the Hungarian
    alternatives, over ``scenarios`` random 10-drone scenarios; quality by exact values."""
    ga = ga if ga is not None else GAConfig()
    cfg = DeliveryConfig(MAP, n_agents=N_AGENTS)
    drawn = random_scenarios(cfg, scenarios, [seed, 1])
    policy_m = policy_value_matrix(q_network, cfg, *flat_cells(drawn, cfg.grid.width), obs)
    rows = []
    for k, scenario in enumerate(drawn):
        _, packets, dests = scenario.flat(cfg.grid.width)
        t0 = time.perf_counter()
        table = greedy_table_policy(q_network, cfg, packets, dests, obs)
        table_s = time.perf_counter() - t0
        result = evolve(scenario, table, replace(ga, seed=ga.seed + k), cfg)
        t0 = time.perf_counter()
        value_perm = optimal_assignment(
            critic_value_matrix(critic, cfg, *scenario.flat(cfg.grid.width), obs)
        )[0]
        hungarian_value_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        exact_m = exact_values(scenario, cfg)
        exact_perm = optimal_assignment(exact_m)[0]
        hungarian_s = time.perf_counter() - t0
        values = policy_m[k]
        best = optimal_assignment(values)[1]
        optimum = assignment_value(exact_m, exact_perm)
        rows.append(
            {
                "table_s": table_s,
                "search_s": result.wall_s,
                "ga_s": table_s + result.wall_s,
                "generations": len(result.history) - 1,
                "ga": assignment_value(values, result.perm),
                "as_given": assignment_value(values, as_given(scenario)),
                "hungarian_value": assignment_value(values, value_perm),
                "policy_optimal": best,
                "optimum": optimum,
                "hungarian_s": hungarian_s,
                "hungarian_value_s": hungarian_value_s,
            }
        )
    mean = {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}
    # A fraction of a non-positive reference means nothing: None then.
    best = mean["policy_optimal"]
    return {
        **mean,
        "ga_fraction_of_policy_optimal": mean["ga"] / best if best > 0 else None,
        "ga_fraction_of_optimum": mean["ga"] / mean["optimum"],
        "scenarios": scenarios,
    }


def measure_inference(q_network, obs: str) -> dict:
    """Median latency (ms) of one greedy joint decision for 10 and for 1000 drones."""
    cfg = DeliveryConfig(MAP, n_agents=N_AGENTS)
    return {
        f"inference_{10 * episodes}_agents_ms": decision_latency_ms(q_network, cfg, obs, episodes)
        for episodes in (1, 100)
    }


def main() -> None:
    """Print the tables and update results/benchmarks.json."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", type=Path, default=ppo_model_path(ROOT, 0))
    parser.add_argument("--critic", type=Path, default=critic_model_path(ROOT, 0))
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "benchmarks.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        q_network, meta, critic = read_drone_policy(args.model, args.critic)
    except FileNotFoundError as error:
        parser.error(f"--model/--critic: {error}")
    obs = meta["obs"]

    exact = measure_exact_policy(args.scenarios, args.seed, verbose=True)
    learned = measure_learned(q_network, critic, obs, args.scenarios, args.seed)
    inference = measure_inference(q_network, obs)
    print(
        f"\nlearned policy ({args.model.name}), {args.scenarios} scenarios: GA "
        f"{learned['ga_s']:.3f} s (tabulation {learned['table_s']:.3f} s + search "
        f"{learned['search_s']:.3f} s, {learned['generations']:.1f} generations)"
    )
    print(
        f"  expected return: GA {learned['ga']:.3f}, best for this policy "
        f"{learned['policy_optimal']:.3f}, Hungarian on the critic's values "
        f"{learned['hungarian_value']:.3f}, "
        f"as given {learned['as_given']:.3f}; exact optimum {learned['optimum']:.3f}"
    )
    print(
        f"  Hungarian on exact values {learned['hungarian_s']:.3f} s (solve + assignment), "
        f"on the critic's values {1e3 * learned['hungarian_value_s']:.2f} ms"
    )
    print(
        f"joint decision: 10 drones {inference['inference_10_agents_ms']:.3f} ms, "
        f"1000 drones {inference['inference_1000_agents_ms']:.3f} ms"
    )
    update_json(
        args.out,
        {
            "ga_10_agents_s": learned["ga_s"],
            "ga_10_agents_fraction_of_optimum": learned["ga_fraction_of_optimum"],
            "ga_10_agents_fraction_of_policy_optimal": learned["ga_fraction_of_policy_optimal"],
            "hungarian_10_agents_s": learned["hungarian_s"],
            "hungarian_value_10_agents_s": learned["hungarian_value_s"],
            **inference,
            "assignment_timing": {
                "learned_policy": learned,
                "exact_policy": {k: v for k, v in exact.items() if k != "rows"},
                "model_hash": meta.get("curriculum_hash"),
                "nproc": len(os.sched_getaffinity(0)),
                "date": datetime.date.today().isoformat(),
            },
        },
    )
    print(f"updated {args.out}")


if __name__ == "__main__":
    main()
