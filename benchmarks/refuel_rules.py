"""When the fuel-aware dispatcher sends idle drones to refuel: does the rule set its throughput?

In notebook 07 the fuel-aware dispatcher's fleet is idle for much of the run while packets
wait (``DispatchResult.idle_share``), and most idle drones hover off a station with fuel to
spare. One could read that as refuel trips not sent: a drone waiting full on a station might
take packets that it refuses where it hovers. This script runs the dispatcher (stranded cost
``STRANDED``, flown by the exact fuel-aware policy) with three refuel rules on the same
arrivals, on the tuning seeds of notebook 07's stranded-cost protocol:

- ``map average``: the study's rule (``ExactTables.refuel_table``: a trip pays where it
  raises what the drone is worth for a next task drawn at random);
- ``never``: no refuel trips (a drone refuels only where a task's own policy passes a station);
- ``whenever idle``: every idle drone off a station with fuel left flies to the station of its
  best trip.

It prints, per rule and rate: deliveries per 100 steps over the whole run and its second half,
drones lost to fuel by the end, the idle share of drone-steps and the refuel trips, each the
mean over the episodes and seeds, beside the arrival rate times the share of the map's tasks
the dispatcher takes from a drone waiting full on a station
(``FuelAwareDispatcher.takes_from_stations``).

``--gamma`` values the tasks (and flies them) in a fuel-aware model with another discount
than the env's 0.99: with most of the fleet idle, time is cheap, and a model that discounts
less might fly more safely.

Run: ``python benchmarks/refuel_rules.py [--rates 0.1 0.3 0.6] [--seeds 10000 10001]
[--episodes 8] [--steps 1000] [--gamma 0.99]`` (about 1 min on 2 cores).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from dronelib.assign.dispatch import ExactTables, FuelAwareDispatcher, tables_key
from dronelib.env.delivery import DeliveryConfig
from dronelib.solve.fuel_aware import STRANDED, FuelAwareModel, map_tasks
from dronelib.study.scaling import continuous_rows
from dronelib.study.tuning import tuning_seeds


@dataclass
class NeverRefuel(FuelAwareDispatcher):
    """The fuel-aware dispatcher without refuel trips."""

    def refuel(self, cells, fuel, tables: ExactTables):
        cells = np.asarray(cells)
        return np.zeros(cells.shape, bool), np.zeros(cells.shape, np.int64)


@dataclass
class RefuelWheneverIdle(FuelAwareDispatcher):
    """The fuel-aware dispatcher sending every idle drone off a station to refuel."""

    def refuel(self, cells, fuel, tables: ExactTables):
        fa = tables.need_fuel_aware("RefuelWheneverIdle")
        cells, fuel = np.asarray(cells, np.int64), np.asarray(fuel, np.int64)
        go = (fuel > 0) & ~np.isin(cells, fa.stations)
        return go, fa.stations[fa.trips[:, fuel, cells].argmax(axis=0)]


RULES = {
    "map average": FuelAwareDispatcher,
    "never": NeverRefuel,
    "whenever idle": RefuelWheneverIdle,
}
"""Name -> dispatcher class (each built with the same stranded cost)."""


def run_arguments(description: str) -> argparse.ArgumentParser:
    """A parser with the runs' arguments: rates, tuning seeds, episodes and steps."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--rates", type=float, nargs="+", default=[0.1, 0.3, 0.6])
    parser.add_argument("--seeds", type=int, nargs="+", default=tuning_seeds(0, 2))
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=1000)
    return parser


def seed_means(config, args, dispatchers: dict, tables: ExactTables, metrics) -> dict:
    """Notebook 07's runs (``scaling.continuous_rows``, the exact policy flying) of each
    dispatcher (name -> dispatcher, all reading ``tables``) at every rate of ``args.rates``, on
    each seed of ``args.seeds``: ``(rate, name) -> {metric: episode mean, averaged over the
    seeds}`` for each of ``metrics`` (row fields with a ``mean``)."""
    rows: dict = {}
    for seed in args.seeds:
        for row in continuous_rows(
            config,
            args.rates,
            args.episodes,
            args.steps,
            seed,
            {name: (dispatch, None) for name, dispatch in dispatchers.items()},
            tables={tables_key(d): tables for d in dispatchers.values()},
        ):
            rows.setdefault((row["rate"], row["dispatcher"]), []).append(row)
    return {
        key: {m: float(np.mean([r[m]["mean"] for r in runs])) for m in metrics}
        for key, runs in rows.items()
    }


def main() -> None:
    parser = run_arguments(__doc__.splitlines()[0])
    parser.add_argument("--gamma", type=float, default=None)
    args = parser.parse_args()
    config = DeliveryConfig("delivery_10x10").with_(n_agents=10, shared_cells=True)
    study_rule = FuelAwareDispatcher(STRANDED)
    valued = config if args.gamma is None else config.with_(gamma=args.gamma)
    tables = ExactTables(config, FuelAwareModel.of(valued, STRANDED))
    share = study_rule.takes_from_stations(tables, *map_tasks(config)).mean()
    print(
        f"stranded cost {STRANDED:g}, discount {valued.gamma:g}: the dispatcher takes "
        f"{share:.3f} of the map's tasks from a drone waiting full on a station"
    )
    print(
        f"{'rate':>5} {'rule':<15}{'whole run':>10}{'2nd half':>10}{'lost':>7}{'idle':>7}"
        f"{'refuels':>9}{'rate x share':>14}"
    )
    metrics = ("deliveries_per_100", "sustained_per_100", "lost", "idle_share", "refuels")
    means = seed_means(
        config, args, {name: rule(STRANDED) for name, rule in RULES.items()}, tables, metrics
    )
    for rate in args.rates:
        for name in RULES:
            m = means[(rate, name)]
            print(
                f"{rate:>5g} {name:<15}{m['deliveries_per_100']:>10.2f}"
                f"{m['sustained_per_100']:>10.2f}{m['lost']:>7.2f}{m['idle_share']:>7.2f}"
                f"{m['refuels']:>9.1f}{100 * rate * share:>14.2f}"
            )


if __name__ == "__main__":
    main()
