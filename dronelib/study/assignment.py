"""The packet-distribution experiments of notebook 06: every assignment method on the same
scenarios, scored exactly.

One frozen single-drone policy flies every drone; an assignment method decides which drone
carries which packet. Drones do not interact, so the expected return of an assignment under a
policy is the sum over drones of that policy's exact value for its task, and every method is
scored on that exact expectation (no rollout noise):

- the policy's values ``[s, i, j]``: the exact expected return of the learned greedy policy
  when drone i of scenario s carries packet j (``assign.values.policy_value_matrix``);
- the exact values: the same under the exact optimal policy (``solve.exact.exact_value_matrix``);
- the critic's values: an estimate of the policy's values by its critic (``learn.critic``),
  what a planner without rollouts or a model would use (``assign.values.critic_value_matrix``).
  The actor's own outputs are logits, which only rank moves, so they value nothing.

The GA itself searches with its fitness of K rollouts (paper 5.5), on a tabulated copy of the
greedy policy (``learn.policy.greedy_table_policy``, the same actions as the network, looked up).
"""

from __future__ import annotations

import time

import numpy as np

from dronelib.assign import baselines as assignment
from dronelib.assign.ga import GAConfig, evolve
from dronelib.assign.scenario import (
    Scenario,
    assigned_env,
    exact_policy_for,
    flat_cells,
    scenario_config,
)
from dronelib.assign.values import critic_value_matrix, policy_value_matrix
from dronelib.common.stats import mean_ci95
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.rollout import rollout
from dronelib.learn.critic import critic_tracking
from dronelib.learn.policy import QPolicy, greedy_table_policy
from dronelib.solve.exact import assignment_value, exact_value_matrix, optimal_assignment

METHODS = ("as_given", "random", "greedy_nearest", "hungarian_value", "ga", "exact_assignment")
LABELS = {
    "as_given": "as given",
    "random": "random",
    "greedy_nearest": "greedy nearest",
    "hungarian_value": "Hungarian on the critic's values",
    "ga": "GA",
    "exact_assignment": "exact assignment",
    "policy_optimal": "best for this policy",
    "ga_exact_policy": "GA, exact policy",
}


def compare_methods(
    q_network,
    config: DeliveryConfig,
    scenarios: list[Scenario],
    ga_config: GAConfig,
    critic=None,
    seed: int = 0,
    obs: str = "onehot",
    progress=None,
    exact_policy_ga: bool = False,
) -> dict:
    """Every method's assignment on every scenario, scored exactly (see the module docstring).

    Returns ``perms`` and ``returns`` by method (plus ``policy_optimal``: the best assignment for
    this policy, and ``optimum``: the exact optimum), the GA's results, and ``returns_exact``:
    every assignment flown by the exact optimal policy instead (the assignment's own quality,
    with no learned policy in the way). ``exact_policy_ga``: also run the GA with the exact
    policy as its frozen policy (``ga_exact_policy``, one solve per scenario).
    ``progress`` wraps the scenario loops of the GA (e.g. ``tqdm.auto.tqdm``).
    """
    n = scenarios[0].n
    cfg = scenario_config(config, n)
    rng = np.random.default_rng(seed)
    starts, packets, dests = flat_cells(scenarios, cfg.grid.width)
    exact_m = exact_value_matrix(cfg, starts, packets, dests)
    policy_m = policy_value_matrix(q_network, cfg, starts, packets, dests, obs)
    critic_m = None
    if critic is not None:
        critic_m = critic_value_matrix(critic, cfg, starts, packets, dests, obs)
    table = greedy_table_policy(q_network, cfg, packets, dests, obs)
    loop = progress(scenarios, desc=f"GA, {n} drones") if progress else scenarios
    ga_results = [evolve(s, table, ga_config, cfg) for s in loop]
    ga_exact = []
    if exact_policy_ga:
        loop = progress(scenarios, desc=f"GA, exact policy, {n} drones") if progress else scenarios
        for s in loop:
            ga_exact.append(evolve(s, exact_policy_for(s, cfg), ga_config, cfg))
    perms = {
        "as_given": np.tile(np.arange(n), (len(scenarios), 1)),
        "random": np.stack([rng.permutation(n) for _ in scenarios]),
        "greedy_nearest": np.stack([assignment.greedy_nearest(s, cfg) for s in scenarios]),
        "ga": np.stack([r.perm for r in ga_results]),
        "exact_assignment": optimal_assignment(exact_m)[0],
        "policy_optimal": optimal_assignment(policy_m)[0],
    }
    if critic_m is not None:
        perms["hungarian_value"] = optimal_assignment(critic_m)[0]
    if ga_exact:
        perms["ga_exact_policy"] = np.stack([r.perm for r in ga_exact])
    returns = {k: assignment_value(policy_m, p) for k, p in perms.items()}
    optimum = assignment_value(exact_m, perms["exact_assignment"])
    return {
        "n_agents": n,
        "perms": perms,
        "returns": returns,
        "returns_exact": {k: assignment_value(exact_m, p) for k, p in perms.items()},
        "optimum": optimum,
        "ga": ga_results,
        "ga_wall_s": np.array([r.wall_s for r in ga_results]),
        "critic_tracking": None
        if critic_m is None
        else critic_tracking(critic_m.reshape(-1), policy_m.reshape(-1)),
    }


def summary(result: dict, flown_by: str = "policy") -> dict:
    """Per method: ``return_mean``, ``ci95``, ``fraction_of_optimum`` (mean return over the mean
    exact optimum, with the interval of the mean return scaled the same way). ``flown_by``:
    ``"policy"`` (the learned policy flies every assignment) or ``"exact"`` (the exact one)."""
    if flown_by not in ("policy", "exact"):
        raise ValueError(f"flown_by must be 'policy' or 'exact', got {flown_by!r}")
    opt_mean = float(result["optimum"].mean())
    out = {}
    for method, returns in result["returns" if flown_by == "policy" else "returns_exact"].items():
        mean, lo, hi = mean_ci95(returns)
        out[method] = {
            "return_mean": mean,
            "ci95": [lo, hi],
            "fraction_of_optimum": mean / opt_mean,
            "fraction_ci95": [lo / opt_mean, hi / opt_mean],
        }
    mean, lo, hi = mean_ci95(result["optimum"])
    out["optimum"] = {"return_mean": mean, "ci95": [lo, hi], "fraction_of_optimum": 1.0}
    return out


def paired_gain(result: dict, method: str, baseline: str) -> tuple[float, float, float]:
    """Mean per-scenario return difference ``method - baseline`` with its 95% interval."""
    return mean_ci95(result["returns"][method] - result["returns"][baseline])


def decision_latency_ms(
    q_network, config: DeliveryConfig, obs: str = "onehot", episodes: int = 1, repeat: int = 200
) -> float:
    """Median wall time (ms) of one greedy joint decision (encode, forward pass, mask, argmax)
    for ``episodes`` x ``config.n_agents`` drones in one batch, after one warm-up call."""
    env = DeliveryEnv(config, batch_size=episodes, seed=0)
    policy = QPolicy(q_network, config, obs)
    policy.act(env)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        policy.act(env)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def timed(fn, *args, repeat: int = 5, **kwargs) -> float:
    """Median wall time of ``fn(*args, **kwargs)`` over ``repeat`` calls."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(*args, **kwargs)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


# ------------------------------------------------------------------------------ episodes
def counts_at(env: DeliveryEnv, states: list[dict], t: int) -> tuple[np.ndarray, np.ndarray]:
    """(B,) packets picked and delivered per episode after ``t`` steps (the last state if
    every episode ended sooner); ``env`` is put back as it was."""
    saved = env.get_state()
    try:
        env.set_state(states[min(t, len(states) - 1)])
        return env.picked.sum(axis=1), env.delivered.sum(axis=1)
    finally:
        env.set_state(saved)


def scenario_episodes(
    q_network,
    config: DeliveryConfig,
    scenario: Scenario,
    ga_config: GAConfig,
    seed,
    obs="onehot",
    critic=None,
) -> dict:
    """One scenario under every method's assignment (``hungarian_value`` only with a
    ``critic``), flown by the network with the same seed (the widget of notebook 06).

    Returns ``methods`` (method -> ``perm``, ``env``, ``states``, ``rewards`` (t,),
    ``expected`` (exact expected return of that assignment under the policy)) and ``optimum``
    (the exact optimum)."""
    result = compare_methods(
        q_network, config, [scenario], ga_config, critic=critic, seed=seed, obs=obs
    )
    policy = QPolicy(q_network, scenario_config(config, scenario.n), obs)
    methods = {}
    for method in (m for m in (*METHODS, "policy_optimal") if m in result["perms"]):
        perm = result["perms"][method][:1]
        env = assigned_env(config, [scenario], perm, seed)
        recorded = rollout(env, policy, record=True)
        methods[method] = {
            "perm": perm[0],
            "env": env,
            "states": recorded.states,
            "rewards": recorded.rewards[:, 0],
            "expected": float(result["returns"][method][0]),
        }
    return {"methods": methods, "optimum": float(result["optimum"][0])}
