"""Where a single-drone policy loses against the optimum, computed exactly.

Every function takes a policy table (``dronelib.solve.single_drone``'s format: actions per
task, phase, fuel and cell, with or without a time axis), so it serves any policy: a network's
greedy one (``dronelib.learn.policy.greedy_table``), a heuristic, or the optimum itself.

- ``task_kinds``: what each task needs, from shortest paths with the intended moves: reachable
  on the first tank, a fuel station on a shortest path, a refuelling detour, or infeasible.
- ``outcomes``: the exact probabilities of how the policy's episodes end (delivered, out of
  fuel before or after the pick-up, still flying at the horizon) and the expected step of the
  delivery, by propagating the state distribution forward through the model.
- ``regret_split``: the regret ``V* - V^pi`` of each task split exactly into the part lost
  before the pick-up and the part lost after it: ``V* - V^(pi, then optimal after pick-up)``
  and the rest.
- ``regret_report``: all of it per task, with summaries by phase and by task kind.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from dronelib.common.stats import mean_ci95
from dronelib.env.delivery import DeliveryConfig
from dronelib.solve.single_drone import SingleDroneModel

TASK_KINDS = ("first tank", "station on the way", "refuelling detour", "infeasible")
"""What a task needs, by shortest paths with the intended moves (``task_kinds``)."""


def _flat_tasks(starts, packets, destinations) -> tuple[np.ndarray, ...]:
    return tuple(np.asarray(a, np.int64).reshape(-1) for a in (starts, packets, destinations))


def _move_matrix(model: SingleDroneModel) -> sparse.csr_matrix:
    """(S, S) 0/1: flat (fuel, cell) -> flat (fuel, cell) by some intended move, from active
    states (fuel >= 1); S = (F + 1) C."""
    cfg = model.config
    n_cells, f_max = cfg.grid.n_cells, cfg.f_max
    src = np.arange(n_cells, (f_max + 1) * n_cells).reshape(f_max, n_cells)
    rows = np.repeat(src[..., None], 4, axis=2).reshape(-1)
    cols = model.next_state[0].reshape(-1)  # outcome 0: the intended move
    size = (f_max + 1) * n_cells
    return sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(size, size))


def shortest_delivery(config: DeliveryConfig, starts, packets, destinations) -> np.ndarray:
    """(K,) fewest moves from a full tank at the start to the delivery, with the intended moves
    only and the config's fuel rules; -1 where no route delivers within the horizon."""
    model = SingleDroneModel.of(config)
    n_cells, f_max = config.grid.n_cells, config.f_max
    starts, packets, dests = _flat_tasks(starts, packets, destinations)
    k = len(starts)
    move = _move_matrix(model)
    rows = np.arange(k)
    phase0 = np.zeros((k, (f_max + 1) * n_cells), bool)
    phase1 = np.zeros_like(phase0)
    (phase1 if config.start_carrying else phase0)[rows, f_max * n_cells + starts] = True
    cell = np.tile(np.arange(n_cells), f_max + 1)[None]
    at_packet, at_dest = cell == packets[:, None], cell == dests[:, None]
    steps = np.full(k, -1)
    for t in range(1, config.horizon + 1):
        phase0 = (move.T @ phase0.T).T > 0
        phase1 = (move.T @ phase1.T).T > 0
        picked = phase0 & at_packet
        phase1 |= picked
        phase0 &= ~picked
        done = (phase1 & at_dest).any(axis=1) & (steps < 0)
        steps[done] = t
        if (steps >= 0).all():
            break
    return steps


def task_kinds(config: DeliveryConfig, starts, packets, destinations) -> np.ndarray:
    """(K,) index into ``TASK_KINDS`` of each task (flat cells)."""
    with_fuel = shortest_delivery(config, starts, packets, destinations)
    free = shortest_delivery(config.with_(fuel_limit=False), starts, packets, destinations)
    kinds = np.where(with_fuel == free, 1, 2)  # a station on a shortest path, or a detour
    kinds = np.where((free <= config.f_max) & (with_fuel == free), 0, kinds)
    return np.where(with_fuel < 0, 3, kinds)


def outcomes(config: DeliveryConfig, starts, packets, destinations, table) -> dict:
    """Exact end-of-episode probabilities of the policy ``table`` on each task (flat cells).

    Returns (K,) arrays: ``delivered``, ``out_of_fuel_before_pickup``,
    ``out_of_fuel_after_pickup``, ``flying_at_horizon`` (summing to 1), and
    ``delivery_step`` (the expected step of the delivery given that it happens; NaN if never).
    """
    model = SingleDroneModel.of(config)
    n_cells, f_max, horizon = config.grid.n_cells, config.f_max, config.horizon
    starts, packets, dests = _flat_tasks(starts, packets, destinations)
    table = np.asarray(table)
    timed = table.ndim == 5
    k, size = len(starts), (f_max + 1) * n_cells
    mass = np.zeros((2, k, size))
    mass[int(config.start_carrying), np.arange(k), f_max * n_cells + starts] = 1.0
    cell = np.tile(np.arange(n_cells), f_max + 1)[None]
    at_packet, at_dest = cell == packets[:, None], cell == dests[:, None]
    f_idx, c_idx = np.meshgrid(np.arange(f_max), np.arange(n_cells), indexing="ij")
    offsets = (np.arange(k) * size)[:, None, None]
    out = {
        "delivered": np.zeros(k),
        "out_of_fuel_before_pickup": np.zeros(k),
        "out_of_fuel_after_pickup": np.zeros(k),
        "delivery_step": np.zeros(k),
    }
    for t in range(horizon):
        new = np.zeros_like(mass)
        for phase in (0, 1):
            moves = (table[:, t, phase, 1:] if timed else table[:, phase, 1:]).astype(np.int64) - 1
            active = mass[phase][:, n_cells:].reshape(k, f_max, n_cells)
            for o in range(3):
                nxt = model.next_state[o][f_idx[None], c_idx[None], moves]  # (K, F, C)
                new[phase] += np.bincount(
                    (offsets + nxt).reshape(-1),
                    weights=(model.probs[o] * active).reshape(-1),
                    minlength=k * size,
                ).reshape(k, size)
        # Arriving on the packet picks it up; on the delivery point while carrying delivers.
        picked = np.where(at_packet, new[0], 0.0)
        new[0] -= picked
        arrived = np.where(at_dest, new[1], 0.0).sum(axis=1)
        new[1] = np.where(at_dest, 0.0, new[1])
        new[1] += picked
        out["delivered"] += arrived
        out["delivery_step"] += (t + 1) * arrived
        # Fuel 0 off a station: stranded for good.
        out["out_of_fuel_before_pickup"] += new[0][:, :n_cells].sum(axis=1)
        out["out_of_fuel_after_pickup"] += new[1][:, :n_cells].sum(axis=1)
        new[:, :, :n_cells] = 0.0
        mass = new
    out["flying_at_horizon"] = mass.sum(axis=(0, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        out["delivery_step"] = np.where(
            out["delivered"] > 0, out["delivery_step"] / out["delivered"], np.nan
        )
    return out


def optimal_outcomes(config: DeliveryConfig, starts, packets, destinations, chunk=128) -> dict:
    """``outcomes`` of the exact optimal policy, solved ``chunk`` tasks at a time (its table
    holds a time axis: about 220 kB per task on 10x10)."""
    model = SingleDroneModel.of(config)
    starts, packets, dests = _flat_tasks(starts, packets, destinations)
    parts = []
    for lo in range(0, len(starts), chunk):
        sl = slice(lo, lo + chunk)
        table = model.optimal(packets[sl], dests[sl], with_policy=True).policy
        parts.append(outcomes(config, starts[sl], packets[sl], dests[sl], table))
    return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}


def regret_split(
    config: DeliveryConfig, starts, packets, destinations, table, chunk: int = 64
) -> dict:
    """(K,) exact ``optimum``, ``value`` of the policy and its regret split by phase:
    ``regret_before_pickup = V* - V^(pi, optimal after the pick-up)`` and
    ``regret_after_pickup = V^(pi, optimal after) - V^pi`` (they sum to the regret)."""
    model = SingleDroneModel.of(config)
    starts, packets, dests = _flat_tasks(starts, packets, destinations)
    table = np.asarray(table)
    out = {key: np.zeros(len(starts)) for key in ("optimum", "value", "hybrid")}
    for lo in range(0, len(starts), chunk):
        sl = slice(lo, lo + chunk)
        s, p, d, tab = starts[sl], packets[sl], dests[sl], table[sl]
        rows = np.arange(len(s))
        best = model.optimal(p, d, with_policy=True)
        own = model.evaluate(p, d, tab)
        hybrid_table = best.policy.copy()  # (k, T, 2, F + 1, C)
        hybrid_table[:, :, 0] = tab[:, :, 0] if tab.ndim == 5 else tab[:, None, 0]
        hybrid = model.evaluate(p, d, hybrid_table)
        for key, sol in (("optimum", best), ("value", own), ("hybrid", hybrid)):
            out[key][sl] = sol.start_values()[rows, s]
    return {
        "optimum": out["optimum"],
        "value": out["value"],
        "regret_before_pickup": out["optimum"] - out["hybrid"],
        "regret_after_pickup": out["hybrid"] - out["value"],
    }


def regret_report(config: DeliveryConfig, starts, packets, destinations, table) -> dict:
    """Per task (K,) arrays of ``regret_split``, ``outcomes`` (the policy's and the optimum's,
    prefixed ``optimal_``) and ``kind``; and ``summary``: the mean regret, its split by phase,
    and per task kind the share of tasks, the mean regret and the share of the total regret."""
    split = regret_split(config, starts, packets, destinations, table)
    mine = outcomes(config, starts, packets, destinations, table)
    best = optimal_outcomes(config, starts, packets, destinations)
    kinds = task_kinds(config, starts, packets, destinations)
    regret = split["optimum"] - split["value"]
    total = regret.sum()
    by_kind = {}
    for i, name in enumerate(TASK_KINDS):
        sel = kinds == i
        by_kind[name] = {
            "tasks": float(sel.mean()),
            "regret_mean": float(regret[sel].mean()) if sel.any() else float("nan"),
            "share_of_regret": float(regret[sel].sum() / total) if total else float("nan"),
        }
    worst = np.sort(regret)[::-1][: max(1, len(regret) // 10)]
    summary = {
        "regret_mean": float(regret.mean()),
        "regret_before_pickup": float(split["regret_before_pickup"].mean()),
        "regret_after_pickup": float(split["regret_after_pickup"].mean()),
        "worst_10pct_share": float(worst.sum() / total) if total else float("nan"),
        "by_kind": by_kind,
        "delivered": float(mine["delivered"].mean()),
        "optimal_delivered": float(best["delivered"].mean()),
        "out_of_fuel": float(
            (mine["out_of_fuel_before_pickup"] + mine["out_of_fuel_after_pickup"]).mean()
        ),
        "optimal_out_of_fuel": float(
            (best["out_of_fuel_before_pickup"] + best["out_of_fuel_after_pickup"]).mean()
        ),
        "flying_at_horizon": float(mine["flying_at_horizon"].mean()),
        "late_delivery_steps": float(np.nanmean(mine["delivery_step"] - best["delivery_step"])),
    }
    return {
        **split,
        "regret": regret,
        "kind": kinds,
        **mine,
        **{f"optimal_{k}": v for k, v in best.items()},
        "summary": summary,
    }


def score_summary(value, optimum, random_value, success, optimal_success) -> dict:
    """The exact scores of a policy from per-task (K,) arrays: its values, the optima, the
    uniformly random policy's values, and the exact delivery probabilities of the policy and
    of the optimal one. ``return_mean`` / ``return_ci95`` (interval over tasks),
    ``optimum_mean``, ``random_mean``, ``ratio_to_optimum``, ``regret_mean`` / ``regret_ci95``
    (optimum minus value, per task), ``normalized_score`` = (V - V_random) / (V* - V_random),
    ``success_rate``, ``optimal_success_rate`` and ``regret`` (the (K,) array)."""
    value, optimum, random_value = (
        np.asarray(a, np.float64) for a in (value, optimum, random_value)
    )
    regret = optimum - value
    mean, lo, hi = mean_ci95(value)
    r_mean, r_lo, r_hi = mean_ci95(regret)
    v, v_star, v_random = value.mean(), optimum.mean(), random_value.mean()
    return {
        "return_mean": mean,
        "return_ci95": [lo, hi],
        "optimum_mean": float(v_star),
        "random_mean": float(v_random),
        "ratio_to_optimum": float(v / v_star),
        "regret_mean": r_mean,
        "regret_ci95": [r_lo, r_hi],
        "normalized_score": float((v - v_random) / (v_star - v_random)),
        "success_rate": float(np.mean(success)),
        "optimal_success_rate": float(np.mean(optimal_success)),
        "regret": regret,
    }
