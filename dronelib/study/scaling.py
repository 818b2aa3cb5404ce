"""Scaling beyond the paper (notebook 07, issue #13): state spaces, packet assignment for
2 to 10,000 drones, and continuous operation.

State spaces
    ``space_rows`` counts states and state-action pairs of 1 to 10 drones from the definitions
    (``dronelib.env.spaces``); ``training_costs`` reads what each learner of this study paid in
    training time from the results files of notebooks 04 and 05 (None where not run yet).

Fleets
    A fleet of n drones is n start cells and n packets with their delivery points, as flat
    cells (``draw_fleet``). With more than a third of the map's free cells in drones, cells
    must be shared (``DeliveryConfig(shared_cells=True)``): the 10x10 map has 90 free cells.
    The value matrices (``assign.values``, ``solve.exact.exact_value_matrix``) are built once
    per *distinct* task, so their cost grows with the distinct tasks (at most 90 x 89 on
    10x10) and not with n^2 pairs. Methods: greedy nearest by shortest path
    (``assign.baselines.greedy_nearest_assignment``, at the cost of the distinct cells),
    Hungarian (``solve.exact.optimal_assignment``) on the network's Q estimates, on the exact
    values and on the policy's exact values, the paper's GA (K rollouts of the network's greedy
    policy, tabulated; on shared cells a ``Scenario(shared_cells=True)``) and the same GA with a
    noise-free fitness (``assign.ga.evolve_on_values`` on the policy's exact values).
    ``fleet_run`` times and scores every method on one fleet; it is the run function of the
    sweep (``dronelib.study.sweeps.run_sweep``).

Continuous operation
    ``continuous_rows`` runs ``dronelib.assign.dispatch.simulate`` at several arrival rates
    for each dispatcher (``assign.dispatch``: the myopic baselines and the fuel-aware
    dispatcher) and summarizes each metric with its 95% interval over the independent
    episodes, next to the fluid upper bound on throughput and per window of the run. The
    fuel-aware dispatcher's stranded cost is chosen by a declared protocol on tuning seeds
    (``stranded_protocol``, ``tune_stranded``); ``risk_summary`` gives the least risk of
    stranding of the map's tasks under any policy, which no dispatcher can go below.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronelib.assign.baselines import greedy_nearest_assignment
from dronelib.assign.dispatch import (
    FuelAwareDispatcher,
    resolve_dispatcher,
    simulate,
    tables_for,
    tables_key,
)
from dronelib.assign.ga import GAConfig, evolve, evolve_on_values
from dronelib.assign.scenario import Scenario
from dronelib.assign.values import critic_value_matrix, policy_value_matrix
from dronelib.common.checks import check_int
from dronelib.common.io import CorruptFileError, read_json
from dronelib.common.stats import mean_ci95
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.spaces import joint_state_actions, joint_states
from dronelib.learn.policy import greedy_table_policy, load_q_network
from dronelib.solve.exact import (
    assignment_value,
    distinct_tasks,
    exact_value_matrix,
    optimal_assignment,
)
from dronelib.solve.fuel_aware import least_risk, map_tasks, throughput_upper_bound
from dronelib.study.tuning import TuningProtocol, tuning_seeds

PAPER_STATES_LOG10 = {1: 7, 2: 14, 3: 21, 5: 35}
"""The paper's quoted state counts (powers of ten) for 1, 2, 3 and 5 drones on 10x10."""
PAPER_STATE_ACTIONS_LOG10 = {10: 77}
"""The paper's quoted state-action count for 10 drones (a power of ten)."""

TRAINING_RUNS = {
    "10x10_n3": ("04_correction", "deep correction, 3 drones"),
    "10x10_n3_joint": ("04_correction", "joint DQN+PER, 3 drones"),
    "10x10_n5": ("04_correction", "deep correction, 5 drones"),
    "ppo_policy": ("05_curriculum", "PPO drone policy (1 drone, flies any fleet)"),
    "dqn_policy": ("05_curriculum", "DQN + curriculum (1 drone, the paper's learner)"),
}
"""Training runs whose wall time ``training_costs`` reads: key -> (notebook, label)."""

METHODS = (
    "greedy_nearest",
    "hungarian_value",
    "hungarian_exact",
    "policy_optimal",
    "ga",
    "ga_noise_free",
)
"""The assignment methods of the fleet-size sweep."""
LABELS = {
    "greedy_nearest": "greedy nearest",
    "hungarian_value": "Hungarian on the critic's values",
    "hungarian_exact": "Hungarian on exact values",
    "policy_optimal": "Hungarian on the policy's exact values",
    "ga": "GA (paper, K rollouts)",
    "ga_noise_free": "GA, noise-free fitness",
}

RATES = (0.1, 0.3, 0.6)
"""Packet arrival rates (per step and episode) of the continuous-operation runs."""
DISPATCH_METRICS = (
    "deliveries_per_100",
    "sustained_per_100",
    "mean_delivery_time",
    "waiting",
    "lost",
    "refuels",
    "idle_share",
)
"""The per-episode metrics of ``continuous_rows`` (``sustained_per_100``: deliveries per 100
steps over the second half of the run; ``idle_share``: ``DispatchResult.idle_share``)."""
WINDOW = 100
"""Steps per window of ``continuous_rows``' deliveries per 100 steps over the run."""
STRANDED_SPACE = (-1.0, -3.0, -10.0, -30.0)
"""The stranded costs the fuel-aware dispatcher's protocol chooses among (``stranded_protocol``)."""
FRONTIER_STRANDED = (-2.0, -3.0, -5.0, -7.0, -10.0, -15.0, -30.0)
"""The stranded costs ``stranded_frontier`` runs: from a fleet that spends its drones to one
that refuses most packets."""
RISK_THRESHOLDS = (0.001, 0.01, 0.05, 0.2)
"""Least-risk levels whose share of the map's tasks ``risk_summary`` reports."""


# ------------------------------------------------------------------------- state spaces
def space_rows(width: int = 10, height: int = 10, f_max: int = 10, agents=range(1, 11)) -> list:
    """One row per drone count: exact ``states`` and ``state_actions`` (Python ints), their
    ``log10`` and the paper's quoted powers of ten where it gives one (else None)."""
    rows = []
    for n in agents:
        states = joint_states(width, height, f_max, n)
        pairs = joint_state_actions(width, height, f_max, n)
        rows.append(
            {
                "n_agents": int(n),
                "states": states,
                "state_actions": pairs,
                "states_log10": math.log10(states),
                "state_actions_log10": math.log10(pairs),
                "paper_states_log10": PAPER_STATES_LOG10.get(int(n)),
                "paper_state_actions_log10": PAPER_STATE_ACTIONS_LOG10.get(int(n)),
            }
        )
    return rows


def _wall_s(data: dict, notebook: str, key: str):
    metrics = data.get("metrics", {})
    if notebook == "04_correction":
        setting = metrics.get("settings", {}).get(key)
        return None if setting is None else setting["wall_s"]["mean"]
    if key == "ppo_policy":
        return metrics.get("policy", {}).get("train_wall_s")
    return metrics.get("dqn_policy", {}).get("train_wall_s")


def training_costs(results_dir) -> list[dict]:
    """Training wall time of every run in ``TRAINING_RUNS``, read from ``results_dir``'s
    results files: rows ``{key, label, notebook, wall_s, profile, status}``; ``wall_s`` is None
    and ``status`` "not run yet" where the file (or the setting in it) is missing. A file that
    holds another notebook's results stops with ``CorruptFileError`` naming it."""
    results_dir = Path(results_dir)
    rows = []
    for key, (notebook, label) in TRAINING_RUNS.items():
        path = results_dir / f"{notebook}.json"
        wall_s, profile = None, None
        if path.is_file():
            what = f"the results of notebook {notebook}"
            data = read_json(path, what)
            if data.get("notebook") != notebook:
                reason = f"it holds the results of {data.get('notebook')!r}"
                raise CorruptFileError(path, what, reason)
            wall_s, profile = _wall_s(data, notebook, key), data.get("profile")
        rows.append(
            {
                "key": key,
                "label": label,
                "notebook": notebook,
                "wall_s": None if wall_s is None else float(wall_s),
                "profile": profile,
                "status": "not run yet" if wall_s is None else "ok",
            }
        )
    return rows


# ------------------------------------------------------------------------------ fleets
def fleet_config(base: DeliveryConfig, n: int) -> DeliveryConfig:
    """``base`` with ``n_agents = n``, cells shared when the map has too few for 3n distinct."""
    shared = base.shared_cells or base.grid.n_free < 3 * n
    return base.with_(n_agents=int(n), shared_cells=shared)


def draw_fleet(config: DeliveryConfig, seed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n,) flat start cells, packets and delivery points of one random fleet of
    ``config.n_agents`` drones (``DeliveryEnv``'s random spawn)."""
    env = DeliveryEnv(config, batch_size=1, seed=seed)
    return env.cell[0].copy(), env.task_packet[0].copy(), env.task_dest[0].copy()


@dataclass(frozen=True)
class FleetConfig:
    """One fleet size of the sweep (``fleet_run``): which methods run on it."""

    n_agents: int
    """Drones (and packets) in the fleet."""
    model: str
    """Path of the drone network (``load_q_network``)."""
    critic: str = ""
    """Path of the drone network's critic (``study.drone_policy.load_or_fit_critic``'s file),
    which ``hungarian_value`` reads."""
    map: str = "delivery_10x10"
    methods: tuple = METHODS
    """Methods to run (``METHODS``)."""
    ga_generations: int = GAConfig.generations
    """Generations at most of both GAs."""
    reference: bool = True
    """Compute the policy's exact value matrix and score every method by it (as a fraction of
    ``policy_optimal``); False: times only (the fleets where that matrix is too dear)."""

    def __post_init__(self):
        check_int("n_agents", self.n_agents, 1)
        check_int("ga_generations", self.ga_generations, 0)
        unknown = set(self.methods) - set(METHODS)
        if unknown:
            raise ValueError(f"methods must be among {METHODS}, got {sorted(unknown)}")


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def fleet_run(config: FleetConfig, seed: int) -> dict:
    """Time and score every method of ``config`` on one random fleet drawn from ``seed``.

    Returns ``n_agents``, ``shared_cells``, ``distinct_tasks`` and per method ``<m>_s`` (its
    decision time: value matrix and search, from the cells to the assignment) and, with
    ``reference``, ``<m>_return`` (exact expected return of its assignment flown by the
    network) and ``<m>_fraction`` (of ``policy_optimal``'s, the best for this network); with
    ``hungarian_exact``, ``<m>_exact_return`` (flown by the exact optimal policy). Only
    ``greedy_nearest`` and ``hungarian_exact`` without ``reference`` run with no network
    (``model=""``).
    The GA's time includes tabulating the policy; the noise-free GA's, the policy matrix.
    """
    methods = set(config.methods)
    q_network, obs = None, None
    if config.reference or methods - {"greedy_nearest", "hungarian_exact"}:
        if not config.model:
            raise ValueError("model: these methods (or reference=True) need the drone network")
        q_network, _, meta = load_q_network(config.model)
        obs = meta["obs"]
    cfg = fleet_config(DeliveryConfig(config.map), config.n_agents)
    starts, packets, dests = draw_fleet(cfg, [int(seed), config.n_agents])
    ga_config = GAConfig(seed=int(seed), generations=config.ga_generations)
    out: dict = {
        "n_agents": config.n_agents,
        "shared_cells": cfg.shared_cells,
        "distinct_tasks": int(distinct_tasks(cfg, packets, dests)[0].size),
    }
    perms: dict[str, np.ndarray] = {}
    policy_m = exact_m = None
    if "greedy_nearest" in methods:
        perms["greedy_nearest"], out["greedy_nearest_s"] = _timed(
            greedy_nearest_assignment, cfg.grid, starts, packets
        )
    if "hungarian_value" in methods:
        if not config.critic:
            raise ValueError("critic: hungarian_value needs the drone network's critic file")
        critic = load_q_network(config.critic, "critic file")[0]
        t0 = time.perf_counter()
        critic_m = critic_value_matrix(critic, cfg, starts, packets, dests, obs)
        perms["hungarian_value"] = optimal_assignment(critic_m)[0]
        out["hungarian_value_s"] = time.perf_counter() - t0
    if "hungarian_exact" in methods:
        t0 = time.perf_counter()
        exact_m = exact_value_matrix(cfg, starts, packets, dests)[0]
        perms["hungarian_exact"] = optimal_assignment(exact_m)[0]
        out["hungarian_exact_s"] = time.perf_counter() - t0
    if config.reference or methods & {"policy_optimal", "ga_noise_free"}:
        policy_m, matrix_s = _timed(
            policy_value_matrix, q_network, cfg, starts, packets, dests, obs
        )
        out["policy_matrix_s"] = matrix_s
        perms["policy_optimal"], lap_s = _timed(lambda m: optimal_assignment(m)[0], policy_m)
        out["policy_optimal_s"] = matrix_s + lap_s
    if "ga_noise_free" in methods:
        result = evolve_on_values(policy_m, ga_config)
        perms["ga_noise_free"] = result.perm
        out["ga_noise_free_s"] = out["policy_matrix_s"] + result.wall_s
        out["ga_noise_free_search_s"] = result.wall_s
    if "ga" in methods:
        xy = [
            np.stack(np.divmod(a, cfg.grid.width)[::-1], axis=1) for a in (starts, packets, dests)
        ]
        t0 = time.perf_counter()
        table = greedy_table_policy(q_network, cfg, packets, dests, obs)
        result = evolve(Scenario(*xy, shared_cells=cfg.shared_cells), table, ga_config, cfg)
        perms["ga"] = result.perm
        out["ga_s"] = time.perf_counter() - t0
        out["ga_generations_run"] = len(result.history) - 1
    if exact_m is not None:  # every assignment flown by the exact optimal policy instead
        for method, perm in perms.items():
            out[f"{method}_exact_return"] = assignment_value(exact_m, perm)
    if policy_m is not None:
        best = assignment_value(policy_m, perms["policy_optimal"])
        for method, perm in perms.items():
            out[f"{method}_return"] = assignment_value(policy_m, perm)
            out[f"{method}_fraction"] = out[f"{method}_return"] / best if best > 0 else None
    return out


def fleet_configs(
    sizes, model, ga_max_agents: int, ga_generations: int, full_max: int = 1000, critic=""
):
    """The sweep's configs: every method up to ``full_max`` drones (the paper's GA up to
    ``ga_max_agents``; ``hungarian_value`` where a ``critic`` file is given), only greedy
    nearest and no reference above (time only)."""
    out = []
    for n in sizes:
        if n > full_max:
            out.append(FleetConfig(n, str(model), methods=("greedy_nearest",), reference=False))
            continue
        methods = tuple(
            m
            for m in METHODS
            if (m != "ga" or n <= ga_max_agents) and (m != "hungarian_value" or critic)
        )
        out.append(
            FleetConfig(n, str(model), str(critic), methods=methods, ga_generations=ga_generations)
        )
    return out


def fleet_table(rows: list[dict]) -> list[dict]:
    """Per fleet size and method: the mean decision time and mean fraction of the best
    assignment for the network, each with its 95% interval over the seeds (None where not
    run). Rows with status "error" raise, naming the fleet size and the error."""
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        raise RuntimeError(f"fleet run n_agents={bad[0]['n_agents']} failed:\n{bad[0]['error']}")
    table = []
    for n in sorted({r["n_agents"] for r in rows}):
        group = [r for r in rows if r["n_agents"] == n]
        for method in METHODS:
            times = [r[f"{method}_s"] for r in group if f"{method}_s" in r]
            if not times:
                continue
            fractions = [r.get(f"{method}_fraction") for r in group]
            fractions = [f for f in fractions if f is not None]
            table.append(
                {
                    "n_agents": n,
                    "method": method,
                    "seconds": mean_ci95(times),
                    "fraction": mean_ci95(fractions) if fractions else None,
                    "runs": len(times),
                }
            )
    return table


# -------------------------------------------------------------------- continuous operation
def _summary(values: np.ndarray) -> dict:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"mean": None, "ci95": None, "episodes": 0}
    mean, lo, hi = mean_ci95(finite)
    return {"mean": mean, "ci95": [lo, hi], "episodes": int(finite.size)}


def _filled_tables(config: DeliveryConfig, dispatch, expected_arrivals: float):
    """``tables_for(config, dispatch)``, filled with every task of the map up front when the
    runs' expected arrivals exceed a quarter of them: solving tasks as they come costs a
    backward induction per dispatch event that meets a new one, while solving them all in
    large chunks is cheaper once the arrivals will meet a good share anyway (same values)."""
    tables = tables_for(config, dispatch)
    packets, dests = map_tasks(tables.config)
    if expected_arrivals > packets.size / 4:
        tables.rows(packets, dests)
    return tables


def continuous_rows(
    config: DeliveryConfig,
    rates,
    episodes: int,
    steps: int,
    seed: int,
    dispatchers: dict,
    progress=None,
    window: int = WINDOW,
    tables: dict | None = None,
) -> list[dict]:
    """``simulate`` at each arrival rate for each dispatcher: rows ``{rate, dispatcher, steps,
    <metric>: {mean, ci95, episodes}}`` over the ``episodes`` independent episodes (one seed
    stream each; ``mean_delivery_time`` over the episodes that delivered), plus ``wall_s``,
    ``upper_bound`` (the fluid bound, ``solve.fuel_aware.throughput_upper_bound``, in
    deliveries per 100 steps), ``upper_bound_fraction`` (each episode's deliveries per 100
    steps over it) and ``windows`` (deliveries per 100 steps in each ``window`` of steps, one
    summary per window).

    ``dispatchers``: name -> ``(dispatch, policy)``: a dispatcher or its name in
    ``dispatch.DISPATCHERS``, and the policy flying the drones (None: ``ExactPolicy``). Every
    dispatcher sees the same arrivals at a rate (one seed per rate); the dispatchers that read
    the same values share one ``ExactTables`` cache (``_filled_tables``); ``tables``: those
    caches to reuse (and fill), by ``dispatch.tables_key``.
    """
    resolved = {name: (resolve_dispatcher(d), policy) for name, (d, policy) in dispatchers.items()}
    expected = sum(rates) * steps * episodes
    tables = {} if tables is None else tables
    for dispatch, _ in resolved.values():
        key = tables_key(dispatch)
        if key not in tables:
            tables[key] = _filled_tables(config, dispatch, expected)
    bounds = {rate: 100.0 * throughput_upper_bound(config, config.n_agents, rate) for rate in rates}
    jobs = [(rate, name) for rate in rates for name in resolved]
    rows = []
    for rate, name in progress(jobs, desc="continuous operation") if progress else jobs:
        dispatch, policy = resolved[name]
        t0 = time.perf_counter()
        result = simulate(
            config,
            episodes,
            steps,
            rate,
            dispatch=dispatch,
            policy=policy,
            seed=[int(seed), int(round(1000 * rate))],
            tables=tables[tables_key(dispatch)],
        )
        row = {
            "rate": float(rate),
            "dispatcher": name,
            "steps": int(steps),
            "wall_s": time.perf_counter() - t0,
        }
        per_episode = {"sustained_per_100": result.deliveries_per_100_after(steps // 2)}
        for metric in DISPATCH_METRICS:
            values = per_episode[metric] if metric in per_episode else getattr(result, metric)
            row[metric] = _summary(np.asarray(values, np.float64))
        row["upper_bound"] = bounds[rate]
        fraction = result.deliveries_per_100 / bounds[rate] if bounds[rate] > 0 else np.nan
        row["upper_bound_fraction"] = _summary(np.atleast_1d(np.asarray(fraction, np.float64)))
        row["windows"] = [_summary(w) for w in result.deliveries_per_window(window).T]
        rows.append(row)
    return rows


def stranded_frontier(
    config: DeliveryConfig,
    rates,
    episodes: int,
    steps: int,
    seed: int,
    costs=FRONTIER_STRANDED,
    replan: bool = False,
    progress=None,
    tasks: int | None = None,
) -> list[dict]:
    """The trade-off the stranded cost sets: ``continuous_rows`` of the fuel-aware dispatcher
    (``replan`` as given, flown by the exact fuel-aware policy) at each cost of ``costs``, on
    the same arrivals, each row with its ``stranded``. The throughput a fleet keeps against the
    drones it loses, cost by cost, is the curve a fuel-aware dispatcher with one fixed cost
    moves along; the protocol (``stranded_protocol``) picks its point on tuning seeds.

    Each row also has ``acceptance_share``, the share of the map's tasks (all, or a fixed
    sample of ``tasks``) the dispatcher takes from a drone waiting full on a station
    (``FuelAwareDispatcher.takes_from_stations``), and ``acceptance_per_100``, ``rate`` times
    that share per 100 steps: the deliveries a fleet that keeps up would make if it took
    exactly those tasks, what the cost lets through."""
    costs = [float(c) for c in costs]
    names = {f"stranded {c:g}": c for c in costs}
    dispatchers = {name: FuelAwareDispatcher(c, replan) for name, c in names.items()}
    tables = {
        tables_key(d): _filled_tables(config, d, sum(rates) * steps * episodes)
        for d in dispatchers.values()
    }
    sample = map_sample(config, tasks)
    shares = {
        name: float(d.takes_from_stations(tables[tables_key(d)], *sample).mean())
        for name, d in dispatchers.items()
    }
    rows = continuous_rows(
        config,
        rates,
        episodes,
        steps,
        seed,
        {name: (d, None) for name, d in dispatchers.items()},
        progress,
        tables=tables,
    )
    for row in rows:
        row["stranded"] = names[row["dispatcher"]]
        row["acceptance_share"] = shares[row["dispatcher"]]
        row["acceptance_per_100"] = 100.0 * row["rate"] * shares[row["dispatcher"]]
    return rows


def stranded_protocol(seed: int, episodes: int, steps: int, rates=RATES) -> TuningProtocol:
    """The declared protocol choosing the fuel-aware dispatcher's stranded cost: every value of
    ``STRANDED_SPACE``, on two tuning seeds, scored by the deliveries per 100 steps over the
    second half of each run, the pace a fleet keeps once the start is behind it (a lost drone
    delivers nothing more, a refused packet neither), averaged over the arrival rates, the
    exact fuel-aware policy flying; reported on ``seed``."""
    return TuningProtocol(
        claim="stranded",
        space={"stranded": STRANDED_SPACE},
        budget=(
            f"{episodes} episodes of {steps} steps at each arrival rate {list(rates)} per "
            "tuning seed, the same arrivals for every value"
        ),
        metric=(
            "deliveries per 100 steps over the second half of each run, mean over the arrival "
            "rates and episodes"
        ),
        tuning_seeds=tuple(tuning_seeds(seed, 2)),
        seeds=(int(seed),),
    )


def tune_stranded(
    config: DeliveryConfig,
    protocol: TuningProtocol,
    episodes: int,
    steps: int,
    rates=RATES,
    progress=None,
) -> dict:
    """Run ``protocol`` (``stranded_protocol``) on ``config`` and return its tuning record."""
    trials = protocol.trials()
    scores = []
    for settings in progress(trials, desc="stranded cost") if progress else trials:
        dispatch = FuelAwareDispatcher(settings["stranded"])
        tables = _filled_tables(config, dispatch, sum(rates) * steps * episodes * 2)
        per_seed = []
        for s in protocol.tuning_seeds:
            runs = [
                simulate(
                    config,
                    episodes,
                    steps,
                    rate,
                    dispatch=dispatch,
                    seed=[int(s), int(round(1000 * rate))],
                    tables=tables,
                )
                .deliveries_per_100_after(steps // 2)
                .mean()
                for rate in rates
            ]
            per_seed.append(float(np.mean(runs)))
        scores.append(per_seed)
    return protocol.record(scores)


def map_sample(config: DeliveryConfig, tasks: int | None = None, seed: int = 0):
    """The map's tasks (``solve.fuel_aware.map_tasks``), all or a fixed sample of ``tasks``."""
    packets, dests = map_tasks(config)
    if tasks is not None and tasks < packets.size:
        pick = np.sort(np.random.default_rng(seed).choice(packets.size, tasks, replace=False))
        packets, dests = packets[pick], dests[pick]
    return packets, dests


def risk_summary(config: DeliveryConfig, tasks: int | None = None, seed: int = 0) -> dict:
    """The least risk (``solve.fuel_aware.least_risk``) of the map's tasks (all, or a fixed
    sample of ``tasks``): ``{tasks, median, mean, share_at_most: {threshold: share}}``."""
    risk = least_risk(config, *map_sample(config, tasks, seed))
    return {
        "tasks": int(risk.size),
        "of": int(map_tasks(config)[0].size),
        "median": float(np.median(risk)),
        "mean": float(risk.mean()),
        "share_at_most": {str(t): float((risk <= t).mean()) for t in RISK_THRESHOLDS},
    }
