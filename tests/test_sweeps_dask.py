"""run_sweep on a Dask LocalCluster's executor gives the rows of the default process pool."""

from __future__ import annotations

import pytest

from dronelib.study.scaling import FleetConfig, fleet_run
from dronelib.study.sweeps import run_sweep

distributed = pytest.importorskip("distributed")

TIMES = ("greedy_nearest_s", "hungarian_exact_s")


def without_times(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIMES} for row in rows]


def test_a_tiny_fleet_sweep_on_dask_matches_the_process_pool():
    # No network: greedy nearest and Hungarian on exact values, scored by the exact values.
    configs = [
        FleetConfig(n, "", methods=("greedy_nearest", "hungarian_exact"), reference=False)
        for n in (3, 40)
    ]
    seeds = [0, 1]
    local = run_sweep(configs, seeds, fleet_run, progress=False)
    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        on_dask = run_sweep(configs, seeds, fleet_run, executor=client.get_executor())
    assert all(row["status"] == "ok" for row in local + on_dask), [r["error"] for r in local]
    assert without_times(on_dask) == without_times(local)
    assert [r["n_agents"] for r in local] == [3, 3, 40, 40]
    assert local[2]["shared_cells"] is True
    assert all(r["hungarian_exact_exact_return"] >= r["greedy_nearest_exact_return"] for r in local)
