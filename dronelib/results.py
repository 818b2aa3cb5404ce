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

import json
import math
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

PROFILES = ("smoke", "full")
VERDICTS = ("reproduced", "partly", "not reproduced")
CLAIM_IDS = tuple(f"C{i}" for i in range(1, 13))
NOTEBOOK_NAME = re.compile(r"^(\d{2})_\w+$")
FIGURE_NAME = re.compile(r"^[\w.-]+$")


def to_jsonable(value: Any) -> Any:
    """``value`` as plain JSON types: numpy/torch scalars and arrays become numbers and lists.

    Non-finite floats become None, so the files stay strict JSON that any reader accepts.
    """
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(key): to_jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(item) for item in value]
    # numpy scalars and arrays, and torch tensors, all know how to become Python values.
    if hasattr(value, "tolist"):
        return to_jsonable(value.tolist())
    raise TypeError(f"cannot record a value of type {type(value).__name__} as JSON: {value!r}")


def mean_ci95(values) -> tuple[float, float, float]:
    """Mean of ``values`` and the 95% t-interval of the mean: ``(mean, lo, hi)``."""
    data = np.asarray(values, dtype=float).ravel()
    if data.size == 0:
        raise ValueError("mean_ci95 needs at least one value")
    mean = float(data.mean())
    if data.size == 1:
        return mean, mean, mean
    half_width = stats.t.ppf(0.975, data.size - 1) * data.std(ddof=1) / math.sqrt(data.size)
    return mean, float(mean - half_width), float(mean + half_width)


def write_json_atomically(path: Path, payload: dict, sort_keys: bool = False) -> None:
    """Write ``payload`` so that readers see the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle = tempfile.NamedTemporaryFile(
        "w", dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp", delete=False
    )
    try:
        os.chmod(handle.name, 0o644)  # the temp file is owner-only; results files are shared
        with handle:
            json.dump(payload, handle, indent=2, allow_nan=False, sort_keys=sort_keys)
            handle.write("\n")
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(handle.name, path)
    except BaseException:
        Path(handle.name).unlink(missing_ok=True)
        raise


def update_json(path: Path, values: dict) -> None:
    """Read-modify-write of a JSON object file (``results/benchmarks.json``): only the keys of
    ``values`` change, the others are kept; written atomically with sorted keys."""
    path = Path(path)
    data = json.loads(path.read_text()) if path.exists() else {}
    data.update(to_jsonable(values))
    write_json_atomically(path, data, sort_keys=True)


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
        self.seeds = [int(seed) for seed in seeds]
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
        """Record a named number, list or dict; a second call with the same name replaces it."""
        if not name:
            raise ValueError("metric name must not be empty")
        self.metrics[name] = to_jsonable(value)
        return self.metrics[name]

    def claim(self, cid, paper, ours, ci95, optimum, verdict, note: str = "") -> dict[str, Any]:
        """Record the verdict on one of STUDY.md's claims C1..C12."""
        if cid not in CLAIM_IDS:
            raise ValueError(f"cid must be one of C1..C12, got {cid!r}")
        if verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {list(VERDICTS)}, got {verdict!r}")
        if ci95 is not None and len(ci95) != 2:
            raise ValueError(f"ci95 must be (lo, hi) or None, got {ci95!r}")
        self.claims[cid] = to_jsonable(
            {
                "paper": paper,
                "ours": ours,
                "ci95": None if ci95 is None else list(ci95),
                "optimum": optimum,
                "verdict": verdict,
                "note": note,
            }
        )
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
