"""A stranded cost that falls over the run: what it buys in continuous operation, and how.

``FuelAwareDispatcher`` values a stranded drone at one fixed cost, and notebook 07's frontier
(``scaling.stranded_frontier``) shows that no fixed cost both keeps the fleet and reaches the
most deliveries. A drone lost early costs every delivery it would still have made; one lost
near the end of a run costs almost nothing *within the run*. This script runs the fuel-aware
dispatcher with a cost that steps down over the run (``SCHEDULES``: from the start step of
each stage, the dispatcher values tasks and the exact fuel-aware policy flies the drones at
that stage's cost) beside fixed costs, on the same arrivals, on tuning seeds.

It prints, per schedule and rate: deliveries per 100 steps over the whole run and over its
second half, drones lost to fuel by the end, each the mean over the episodes. A schedule that
ends low spends the fleet near the end of the window: a run that went on would pay for it, so
this measures what the horizon is worth, not a fleet that lasts.

Run: ``python benchmarks/stranded_schedule.py [--rates 0.6] [--seeds 10000 10001]
[--episodes 8] [--steps 1000]`` (about 90 s a schedule and rate on 2 cores).
"""

from __future__ import annotations

import argparse

import numpy as np

from dronelib.assign.dispatch import ExactPolicy, ExactTables, FuelAwareDispatcher, simulate
from dronelib.env.delivery import DeliveryConfig

SCHEDULES = {
    "fixed -10 (07's protocol)": ((0.0, -10.0),),
    "fixed -5": ((0.0, -5.0),),
    "-15, -10, -5, -3": ((0.0, -15.0), (0.25, -10.0), (0.5, -5.0), (0.75, -3.0)),
    "-10, -7, -5, -3": ((0.0, -10.0), (0.25, -7.0), (0.5, -5.0), (0.75, -3.0)),
    "-30, -15, -7, -3": ((0.0, -30.0), (0.25, -15.0), (0.5, -7.0), (0.75, -3.0)),
}
"""Name -> stages (start as a fraction of the run, stranded cost), starts ascending from 0."""


class ScheduledDispatcher:
    """``FuelAwareDispatcher`` at the cost of the stage the run is in, and the policy that flies
    its drones (``act``: the exact fuel-aware policy at that cost). ``simulate`` dispatches
    before it asks the policy to move at each step, so ``act`` counts the run's steps."""

    def __init__(self, config: DeliveryConfig, stages, steps: int):
        self.starts = np.array([round(start * steps) for start, _ in stages])
        self.inner = [FuelAwareDispatcher(float(cost)) for _, cost in stages]
        self.tables = [ExactTables(config, d.model(config)) for d in self.inner]
        self.flyers = [ExactPolicy(tables) for tables in self.tables]
        self.t = 0

    def stage(self) -> int:
        return int(np.searchsorted(self.starts, self.t, side="right")) - 1

    def __call__(self, idle_cells, idle_fuel, packet_cells, dest_cells, tables):
        i = self.stage()
        return self.inner[i](idle_cells, idle_fuel, packet_cells, dest_cells, self.tables[i])

    def refuel(self, cells, fuel, tables):
        i = self.stage()
        return self.inner[i].refuel(cells, fuel, self.tables[i])

    def act(self, env):
        actions = self.flyers[self.stage()].act(env)
        self.t += 1
        return actions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", type=float, nargs="+", default=[0.6])
    parser.add_argument("--seeds", type=int, nargs="+", default=[10_000, 10_001])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    config = DeliveryConfig("delivery_10x10").with_(n_agents=10, shared_cells=True)
    print(f"{'rate':>5} {'schedule':<28}{'whole run':>10}{'2nd half':>10}{'lost':>7}")
    for rate in args.rates:
        for name, stages in SCHEDULES.items():
            whole, late, lost = [], [], []
            for seed in args.seeds:
                dispatch = ScheduledDispatcher(config, stages, args.steps)
                result = simulate(
                    config,
                    args.episodes,
                    args.steps,
                    rate,
                    dispatch=dispatch,
                    policy=dispatch,
                    seed=seed,
                    tables=dispatch.tables[0],
                )
                whole.append(result.deliveries_per_100)
                late.append(result.deliveries_per_100_after(args.steps // 2))
                lost.append(result.lost)
            means = [np.concatenate(x).mean() for x in (whole, late, lost)]
            print(f"{rate:>5g} {name:<28}" + "".join(f"{m:>10.2f}" for m in means[:2]), end="")
            print(f"{means[2]:>7.2f}", flush=True)


if __name__ == "__main__":
    main()
