"""Published task suites: fixed single-drone tasks with their exact optima.

A suite is described in one place (``SUITES``): its map and constants (a ``DeliveryConfig``),
how many tasks, and the seed they are drawn with (``DeliveryEnv(config, n_tasks, seed)``: each
task a start cell, a packet cell and a delivery cell, every drone starting with full fuel). Its
``content_hash`` covers the constants and the drawn cells; ``PUBLISHED_HASHES`` holds each
suite's hash as published, and the tests check that the library still draws exactly those
tasks. A suite never changes once published: a change to its map, constants, seed or count
(or to how the env draws tasks) makes a new name ending ``-v2``, and the old one stays.

Each suite's exact references (the optimum of every task, the uniformly random policy's value
and the optimal policy's probability of a delivery) ship with the package in
``benchmark/data/<suite>.npz``, so scoring reads them instead of solving; ``solve_references``
computes them (the tests check the shipped ones against it), and a shipped file whose hash is
not the suite's is refused. ``export_suite`` writes a suite with its references to ``.npz``
(arrays) and ``.json`` (the same as lists, with the map as text), so people outside Python can
score against it.
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dronelib.common.io import CorruptFileError, atomic_write
from dronelib.env.delivery import DeliveryConfig, single_drone_tasks
from dronelib.solve.single_drone import SingleDroneModel

BENCHMARK_VERSION = 1
"""The scoring report's format version (``score``'s ``benchmark_version``)."""

CONSTANTS = (
    "f_max",
    "horizon",
    "p_act",
    "gamma",
    "r_deliver",
    "r_pick",
    "r_refuel",
    "r_move",
    "fuel_limit",
    "start_carrying",
)
"""The ``DeliveryConfig`` fields a suite fixes besides its map (and hashes)."""


@dataclass(frozen=True)
class Suite:
    """One published suite (module docstring)."""

    name: str
    """``<problem>-<map>-v<version>``, e.g. ``delivery-10x10-v1``."""
    map: str
    """The map's name (``dronelib.env.maps``)."""
    n_tasks: int
    """Tasks in the suite."""
    seed: int
    """The seed the tasks are drawn with."""
    description: str
    """One line for a leaderboard."""
    config: DeliveryConfig = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "config", DeliveryConfig(self.map))

    def tasks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(starts, packets, destinations), each (n_tasks,) flat cells (``y * width + x``)."""
        return _tasks(self)

    def optima(self) -> np.ndarray:
        """(n_tasks,) the exact optimal value of each task from its start with full fuel."""
        return references(self)["optima"]

    def random_values(self) -> np.ndarray:
        """(n_tasks,) the exact value of the uniformly random policy (a normalized score's 0)."""
        return references(self)["random_values"]

    def optimal_success(self) -> np.ndarray:
        """(n_tasks,) the optimal policy's exact probability of delivering within the horizon."""
        return references(self)["optimal_success"]

    def constants(self) -> dict:
        """The map as text and the constants of ``CONSTANTS``."""
        cfg = self.config
        return {"map": cfg.grid.text(), **{k: getattr(cfg, k) for k in CONSTANTS}}

    def content_hash(self) -> str:
        """SHA-256 of the constants, the count, the seed and the drawn cells."""
        head = json.dumps(
            {"name": self.name, "n_tasks": self.n_tasks, "seed": self.seed, **self.constants()},
            sort_keys=True,
            separators=(",", ":"),
        )
        digest = hashlib.sha256(head.encode())
        for cells in self.tasks():
            digest.update(np.ascontiguousarray(cells, np.int64).tobytes())
        return digest.hexdigest()


@functools.cache
def _tasks(suite: Suite):
    out = single_drone_tasks(suite.config, suite.n_tasks, suite.seed)
    for a in out:
        a.flags.writeable = False
    return out


def success_config(config: DeliveryConfig) -> DeliveryConfig:
    """``config`` rewarding a delivery with 1 and nothing else, undiscounted: a policy's value
    under it is its probability of delivering within the horizon."""
    return config.with_(gamma=1.0, r_deliver=1.0, r_pick=0.0, r_refuel=0.0, r_move=0.0)


REFERENCES = ("optima", "random_values", "optimal_success")
"""The exact references of a suite, each (n_tasks,)."""
DATA = Path(__file__).parent / "data"


def solve_references(suite: Suite, index=None) -> dict[str, np.ndarray]:
    """The suite's ``REFERENCES``, solved: backward induction over its tasks (a few tens of
    seconds for 1000 tasks on 10x10), or over the tasks ``index`` selects."""
    starts, packets, dests = (a if index is None else a[index] for a in suite.tasks())
    model = SingleDroneModel.of(suite.config)
    optimal = model.optimal(packets, dests, with_policy=True)
    success = SingleDroneModel.of(success_config(suite.config))
    return {
        "optima": optimal.start_value(starts),
        "random_values": model.uniform_random(packets, dests).start_value(starts),
        "optimal_success": success.evaluate(packets, dests, optimal.policy).start_value(starts),
    }


@functools.cache
def references(suite: Suite) -> dict[str, np.ndarray]:
    """The suite's ``REFERENCES``, read from its shipped file when there is one (``DATA``),
    else solved; read-only arrays."""
    path = DATA / f"{suite.name}.npz"
    if path.is_file():
        try:
            with np.load(path) as saved:
                stored = {k: saved[k] for k in (*REFERENCES, "content_hash")}
        except (OSError, KeyError, ValueError) as error:
            raise CorruptFileError(path, "benchmark suite file", str(error)) from error
        if str(stored.pop("content_hash")) != suite.content_hash():
            raise CorruptFileError(
                path, "benchmark suite file", f"it holds another suite than {suite.name}"
            )
    else:
        stored = solve_references(suite)
    for a in stored.values():
        a.flags.writeable = False
    return stored


def write_references(suite: Suite, out_dir=DATA) -> Path:
    """Solve and write ``<out_dir>/<suite>.npz`` (the shipped references, with the hash)."""
    path = Path(out_dir) / f"{suite.name}.npz"
    arrays = {**solve_references(suite), "content_hash": np.array(suite.content_hash())}
    atomic_write(path, lambda f: np.savez(f, **arrays), binary=True)
    return path


SUITES = {
    s.name: s
    for s in (
        Suite(
            "delivery-10x10-v1",
            "delivery_10x10",
            1000,
            20_261_221,
            "the study's 10x10 map with its refuelling stations, 1000 single-drone tasks",
        ),
        Suite(
            "delivery-5x5-v1",
            "delivery_5x5",
            1000,
            20_261_222,
            "the study's 5x5 map, 1000 single-drone tasks",
        ),
    )
}
"""Every published suite by name."""

PUBLISHED_HASHES = {
    "delivery-10x10-v1": "08a91b54de5f710dc19dc541f8b5b8ccee5dd1d642c9edb87c55e722f16624d2",
    "delivery-5x5-v1": "79de0521e35946c38779f11a36acf83488243b3266b97a4a6effaf2dbf4ca100",
}
"""Each suite's ``content_hash`` as published (the tests hold the library to them)."""


def suite(name) -> Suite:
    """The published suite ``name`` (one of ``SUITES``); a ``Suite`` passes through."""
    if isinstance(name, Suite):
        return name
    if name not in SUITES:
        raise ValueError(f"suite must be one of {sorted(SUITES)}, got {name!r}")
    return SUITES[name]


def export_suite(name, out_dir) -> tuple[Path, Path]:
    """Write ``<out_dir>/<suite>.npz`` (starts, packets, destinations and ``REFERENCES``)
    and ``<out_dir>/<suite>.json`` (the same as lists, the constants and the hash); returns
    both paths. Cells are flat, ``y * width + x``."""
    s = suite(name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    starts, packets, dests = s.tasks()
    arrays = {
        "starts": starts,
        "packets": packets,
        "destinations": dests,
        **{k: references(s)[k] for k in REFERENCES},
    }
    npz, doc = out / f"{s.name}.npz", out / f"{s.name}.json"
    atomic_write(npz, lambda f: np.savez(f, **arrays), binary=True)
    meta = {
        "suite": s.name,
        "description": s.description,
        "content_hash": s.content_hash(),
        "n_tasks": s.n_tasks,
        "seed": s.seed,
        "cells": "flat, y * width + x",
        **s.constants(),
        **{k: v.tolist() for k, v in arrays.items()},
    }
    atomic_write(doc, lambda f: f.write(json.dumps(meta, indent=1) + "\n"))
    return npz, doc
