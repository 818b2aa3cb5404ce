"""What a notebook records: its figures, named metrics and claim verdicts (STUDY.md's contract).

A notebook makes one ``StudyRun`` from its papermill parameters, saves figures and records
numbers through it, and calls ``write()`` last::

    run = StudyRun("01_mdp", profile, out_dir, seeds=[0, 1, 2])
    run.savefig(fig, "value_iteration")          # <out_dir>/figures/01_value_iteration.png
    run.metric("optimal_return", 0.71)
    run.claim("C1", paper="learns", ours=0.70, ci95=(0.65, 0.75), optimum=0.71, verdict="partly")
    run.write()                                  # <out_dir>/results/01_mdp.json
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

from dronelib.common.checks import check_int
from dronelib.common.io import to_jsonable, write_json_atomically
from dronelib.study.schema import check_metric

PROFILES = ("smoke", "full")
VERDICTS = ("reproduced", "partly", "not reproduced")
CLAIM_IDS = tuple(f"C{i}" for i in range(1, 13))
EARLIER_KEYS = ("settings", "ours", "ci95", "verdict", "note")
"""The fields of a claim's ``earlier`` verdict (``StudyRun.claim``)."""
NOTEBOOK_NAME = re.compile(r"^(\d{2})_\w+$")
FIGURE_NAME = re.compile(r"^[\w.-]+$")


class StudyRun:
    """The outputs of one notebook run, written to ``<out_dir>/results/<notebook>.json``."""

    def __init__(self, notebook: str, profile: str, out_dir: str | Path, seeds: list[int]):
        match = NOTEBOOK_NAME.match(notebook)
        if match is None:
            raise ValueError(
                f"notebook must be the notebook's file stem, 'NN_name' (e.g. '01_mdp'), "
                f"got {notebook!r}"
            )
        if profile not in PROFILES:
            raise ValueError(f"profile must be one of {list(PROFILES)}, got {profile!r}")
        self.notebook = notebook
        self.prefix = match.group(1)
        self.profile = profile
        self.out_dir = Path(out_dir)
        # The notebooks' ``seed`` parameter arrives here first: refuse a bad one before any cell
        # computes with it.
        self.seeds = [check_int(f"seed (seeds[{i}])", s, 0) for i, s in enumerate(seeds)]
        self.metrics: dict[str, Any] = {}
        self.claims: dict[str, dict[str, Any]] = {}
        self._started = time.perf_counter()

    @property
    def figures_dir(self) -> Path:
        return self.out_dir / "figures"

    @property
    def results_path(self) -> Path:
        return self.out_dir / "results" / f"{self.notebook}.json"

    def savefig(self, fig, name: str) -> Path:
        """Save a matplotlib figure as ``<out_dir>/figures/<NN>_<name>.png``."""
        if not FIGURE_NAME.match(name):
            raise ValueError(f"figure name must be letters, digits, '_', '-' or '.', got {name!r}")
        path = self.figures_dir / f"{self.prefix}_{name}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120, bbox_inches="tight")
        return path

    def metric(self, name: str, value: Any) -> Any:
        """Record a named number, list or dict; a second call with the same name replaces it.

        The name must be one the notebook declares and the value must fit its type
        (``study.schema``): a SchemaError names the metric and the key otherwise."""
        if not name:
            raise ValueError("metric name must not be empty")
        stored = to_jsonable(value)
        check_metric(self.notebook, name, stored)
        self.metrics[name] = stored
        return self.metrics[name]

    def claim(
        self, cid, paper, ours, ci95, optimum, verdict, note: str = "", earlier=None
    ) -> dict[str, Any]:
        """Record the verdict on one of STUDY.md's claims C1..C12.

        ``earlier``: the same claim judged under other settings, measured in this run (a dict
        with ``settings``, a phrase such as "under notebook 02's earlier hand-set settings",
        and ``ours``, ``ci95``, ``verdict``, ``note``); the README shows it one line below
        when its verdict differs."""
        if cid not in CLAIM_IDS:
            raise ValueError(f"cid must be one of C1..C12, got {cid!r}")
        if verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {list(VERDICTS)}, got {verdict!r}")
        if ci95 is not None and len(ci95) != 2:
            raise ValueError(f"ci95 must be (lo, hi) or None, got {ci95!r}")
        record = {
            "paper": paper,
            "ours": ours,
            "ci95": None if ci95 is None else list(ci95),
            "optimum": optimum,
            "verdict": verdict,
            "note": note,
        }
        if earlier is not None:
            missing = [k for k in EARLIER_KEYS if k not in earlier]
            if missing:
                raise ValueError(f"earlier must hold {list(EARLIER_KEYS)}; it lacks {missing}")
            if earlier["verdict"] not in VERDICTS:
                raise ValueError(
                    f"earlier's verdict must be one of {list(VERDICTS)}, got {earlier['verdict']!r}"
                )
            record["earlier"] = {k: earlier[k] for k in EARLIER_KEYS}
        self.claims[cid] = to_jsonable(record)
        return self.claims[cid]

    def write(self) -> Path:
        """Write the results file (atomically) and return its path."""
        payload = {
            "notebook": self.notebook,
            "profile": self.profile,
            "seeds": self.seeds,
            "wall_s": round(time.perf_counter() - self._started, 3),
            "metrics": self.metrics,
            "claims": dict(sorted(self.claims.items(), key=lambda item: int(item[0][1:]))),
        }
        write_json_atomically(self.results_path, payload)
        return self.results_path
