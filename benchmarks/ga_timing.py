"""GA packet distribution for 10 drones on 10x10: wall time and the quality it reaches.

For each of a few random 10-drone scenarios on the 10x10 template (paper Fig. 16-17 setting),
with the exact single-drone policy as the cheap frozen policy (``TaskExactPolicy``, solved once
per scenario and not counted in the GA's time): the GA's wall time, generations, distinct
assignments simulated, and the exact expected return of its assignment as a fraction of the
exact optimal assignment's (Hungarian on exact values; exact because drones do not interact).
For comparison, the same fraction for as-given, random and greedy-nearest assignments, and the
wall time of the exact optimum (value matrix + Hungarian). The paper reports 5.74 min for its
GA with 10 agents (claim C11). Writes no file; ``measure`` returns the headline numbers.

Run: ``python benchmarks/ga_timing.py [--scenarios 5] [--seed 0]``
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from dronelib.assignment import (
    as_given,
    exact_values,
    greedy_nearest,
    hungarian_on_values,
    random_assignment,
)
from dronelib.delivery import DeliveryConfig
from dronelib.ga import GAConfig, TaskExactPolicy, evolve, random_scenarios

N_AGENTS = 10
MAP = "delivery_10x10"


def _value(values: np.ndarray, perm: np.ndarray) -> float:
    return float(values[np.arange(len(perm)), perm].sum())


def measure(
    scenarios: int = 5, seed: int = 0, ga: GAConfig | None = None, verbose: bool = False
) -> dict:
    """Mean GA wall time, mean fraction of the optimum it reaches, and mean exact-optimum wall
    time over ``scenarios`` random 10-drone scenarios; also the per-scenario rows."""
    ga = ga if ga is not None else GAConfig()
    cfg = DeliveryConfig(MAP, n_agents=N_AGENTS)
    rng = np.random.default_rng([seed, 2])
    # A small untimed run first, so the timed ones do not pay for first-call set-up.
    warm = random_scenarios(cfg.with_(n_agents=3), 1, seed)[0]
    evolve(warm, TaskExactPolicy.for_scenarios([warm], cfg), ga, cfg)
    rows = []
    for k, scenario in enumerate(random_scenarios(cfg, scenarios, seed)):
        t0 = time.perf_counter()
        policy = TaskExactPolicy.for_scenarios([scenario], cfg)
        policy_s = time.perf_counter() - t0
        result = evolve(scenario, policy, replace(ga, seed=ga.seed + k), cfg)
        t0 = time.perf_counter()
        values = exact_values(scenario, cfg)
        optimal = hungarian_on_values(values)
        exact_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        linear_sum_assignment(values, maximize=True)
        lap_s = time.perf_counter() - t0
        best = _value(values, optimal)
        rows.append(
            {
                "ga_s": result.wall_s,
                "generations": len(result.history) - 1,
                "evaluations": result.n_evaluations,
                "rollouts": result.n_rollouts,
                "ga": _value(values, result.perm) / best,
                "ga_fitness": result.fitness / best,
                "as_given": _value(values, as_given(scenario)) / best,
                "random": _value(values, random_assignment(scenario, rng)) / best,
                "greedy": _value(values, greedy_nearest(scenario, cfg)) / best,
                "optimum": best,
                "exact_s": exact_s,
                "lap_s": lap_s,
                "policy_s": policy_s,
            }
        )
    if verbose:
        _print(rows, ga)
    return {
        "ga_10_agents_s": float(np.mean([r["ga_s"] for r in rows])),
        "ga_10_agents_fraction_of_optimum": float(np.mean([r["ga"] for r in rows])),
        "hungarian_10_agents_s": float(np.mean([r["exact_s"] for r in rows])),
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


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out = measure(args.scenarios, args.seed, verbose=True)
    print({k: round(v, 4) for k, v in out.items() if k != "rows"})


if __name__ == "__main__":
    main()
