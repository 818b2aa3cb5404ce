"""What the map's constants do to continuous operation: the fuel capacity and the drift against
the tasks' least risk, the drones lost and the throughput.

Notebook 07's fuel-aware fleet (10 drones on 10x10, STUDY.md's ``F_max = 10`` and ``p_act =
0.8``) loses drones at every arrival rate, and it refuses three quarters of the map's tasks
from a station: nearly every task has a least risk of stranding above 0
(``solve.fuel_aware.least_risk``), so no dispatcher can serve it safely. This script asks how
much of that is the map's: it changes one constant at a time, a larger ``F_max`` or less drift
(``p_act``), and runs the same dispatcher (``FuelAwareDispatcher`` at the protocol's stranded
cost ``STRANDED``, or ``--stranded``, not re-tuned for the variant, flown by the exact
fuel-aware policy) on the tuning seeds of notebook 07's stranded-cost protocol. The study's
constants stay as STUDY.md fixes them; this is evidence for whoever owns them.

Per variant it prints the least risk over every task of the map (its minimum, median, and the
share of tasks under ``--safe``), the share of tasks the dispatcher takes from a drone waiting
full on a station (``FuelAwareDispatcher.takes_from_stations``), and per rate the deliveries
per 100 steps, their fraction of the fluid upper bound (``throughput_upper_bound``), and the
drones lost to fuel by the end (means over the episodes and seeds).

Run: ``python benchmarks/task_risk.py [--rates 0.1 0.3 0.6] [--seeds 10000 10001]
[--episodes 8] [--steps 1000] [--stranded -10] [--only NAME ...]`` (a few minutes on 2 cores).
"""

from __future__ import annotations

import numpy as np
from refuel_rules import run_arguments, seed_means

from dronelib.assign.dispatch import ExactTables, FuelAwareDispatcher
from dronelib.env.delivery import DeliveryConfig
from dronelib.solve.fuel_aware import STRANDED, FuelAwareModel, least_risk, map_tasks

VARIANTS = {
    "study (F_max 10, p_act 0.8)": {},
    "F_max 12": {"f_max": 12},
    "F_max 15": {"f_max": 15},
    "p_act 0.9": {"p_act": 0.9},
    "p_act 1.0 (no drift)": {"p_act": 1.0},
}
"""Name -> change to notebook 07's continuous-operation config."""


def main() -> None:
    parser = run_arguments(__doc__.splitlines()[0])
    parser.add_argument("--safe", type=float, default=1e-3, help="least risk counted as safe")
    parser.add_argument("--stranded", type=float, default=STRANDED, help="stranded cost (< 0)")
    parser.add_argument("--only", nargs="+", choices=sorted(VARIANTS), default=None)
    args = parser.parse_args()
    study = DeliveryConfig("delivery_10x10").with_(n_agents=10, shared_cells=True)
    print(f"stranded cost {args.stranded:g}; {args.episodes} episodes x {args.steps} steps a seed")
    print(
        f"{'variant':<30}{'least risk: min':>16}{'median':>8}{f'< {args.safe:g}':>9}"
        f"{'taken':>7}{'rate':>6}{'per 100':>9}{'of bound':>10}{'lost':>7}"
    )
    for name in args.only or list(VARIANTS):
        config = study.with_(**VARIANTS[name])
        tasks = map_tasks(config)
        risk = least_risk(config, *tasks)
        tables = ExactTables(config, FuelAwareModel.of(config, args.stranded))
        taken = FuelAwareDispatcher(args.stranded).takes_from_stations(tables, *tasks).mean()
        head = (
            f"{name:<30}{risk.min():>16.2g}{np.median(risk):>8.3f}"
            f"{(risk < args.safe).mean():>9.3f}{taken:>7.3f}"
        )
        metrics = ("deliveries_per_100", "upper_bound_fraction", "lost")
        means = seed_means(
            config, args, {name: FuelAwareDispatcher(args.stranded)}, tables, metrics
        )
        for rate in args.rates:
            m = means[(rate, name)]
            print(
                f"{head}{rate:>6g}{m['deliveries_per_100']:>9.2f}"
                f"{m['upper_bound_fraction']:>10.3f}{m['lost']:>7.2f}"
            )
            head = " " * len(head)


if __name__ == "__main__":
    main()
