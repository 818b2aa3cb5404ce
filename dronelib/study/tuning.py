"""The tuning protocol: how the study chooses a knob the paper leaves open.

A verdict of "not reproduced" must be about the paper, not about a setting the study picked by
hand. So wherever the paper is silent, the knob is chosen by a protocol that is declared before
any run and that a reader can check in the results file:

- ``space``: the values each open knob may take; the trials are their grid, in the order
  ``itertools.product`` gives (the first knob varies slowest);
- ``budget``: what each trial may spend, the same for every trial (in words: env steps,
  Bellman updates);
- ``metric``: the one selection score, higher is better, fixed in advance;
- ``tuning_seeds``: the seeds the trials run on, disjoint from ``seeds``, the seeds the
  chosen setting is then reported on.

``TuningProtocol.record(scores)`` turns each trial's per-seed scores into the tuning record a
results file keeps as ``metrics.tuning.<claim>``::

    {"claim", "space", "budget", "metric", "trials": [{"settings", "scores", "score"}],
     "chosen", "tuning_seeds", "seeds"}

The trial with the highest mean score is chosen; a tie goes to the earlier trial in the grid's
order, so that the choice never depends on float noise in a sort.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronelib.common.checks import check_int
from dronelib.common.io import CorruptFileError, read_json, to_jsonable, write_json_atomically
from dronelib.learn.policy import config_hash

LOG = logging.getLogger(__name__)

TUNING_SEED_OFFSET = 10_000
"""Tuning seeds start here above a notebook's ``seed``: disjoint from its reported seeds
``seed, seed + 1, ...`` as long as a notebook reports fewer than this many."""

RECORD_KEYS = ("claim", "space", "budget", "metric", "trials", "chosen", "tuning_seeds", "seeds")
"""The keys of every tuning record (``TuningProtocol.record``)."""


def _seeds(name: str, seeds) -> tuple[int, ...]:
    if isinstance(seeds, str | bytes) or not isinstance(seeds, Sequence) or not seeds:
        raise ValueError(f"{name} must be a non-empty sequence of seeds >= 0, got {seeds!r}")
    out = tuple(check_int(f"{name}[{i}]", s, 0) for i, s in enumerate(seeds))
    if len(set(out)) != len(out):
        raise ValueError(f"{name} must not repeat a seed, got {list(out)}")
    return out


@dataclass(frozen=True)
class TuningProtocol:
    """One claim's declared search: the space, the budget, the metric and the seeds."""

    claim: str
    """The claim the tuned setting serves (``"C1"``) or the knob's name (``"delta_l2"``)."""
    space: Mapping[str, Sequence]
    """Each open knob and the values it may take (JSON-able: numbers, strings, lists)."""
    budget: str
    """What each trial spends, in words (the same for every trial)."""
    metric: str
    """The selection score, in words; higher is better."""
    tuning_seeds: tuple[int, ...]
    """The seeds every trial runs on."""
    seeds: tuple[int, ...]
    """The seeds the chosen setting is reported on; disjoint from ``tuning_seeds``."""

    def __post_init__(self):
        if not isinstance(self.claim, str) or not self.claim:
            raise ValueError(f"claim must be a non-empty string, got {self.claim!r}")
        if not isinstance(self.space, Mapping) or not self.space:
            raise ValueError(
                f"space must be a non-empty mapping of knob -> values, got {self.space!r}"
            )
        space = {}
        for knob, values in self.space.items():
            if not isinstance(knob, str) or not knob:
                raise ValueError(f"space's knobs must be non-empty strings, got {knob!r}")
            if isinstance(values, str | bytes) or not isinstance(values, Sequence) or not values:
                raise ValueError(
                    f"space[{knob!r}] must be a non-empty sequence of values, got {values!r}"
                )
            space[knob] = tuple(values)
        object.__setattr__(self, "space", space)
        for name in ("budget", "metric"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(
                    f"{name} must be a non-empty description, got {getattr(self, name)!r}"
                )
        tuning, reported = _seeds("tuning_seeds", self.tuning_seeds), _seeds("seeds", self.seeds)
        shared = sorted(set(tuning) & set(reported))
        if shared:
            raise ValueError(
                f"tuning_seeds and seeds must be disjoint (a setting is not reported on the "
                f"seeds that chose it), both hold {shared}"
            )
        object.__setattr__(self, "tuning_seeds", tuning)
        object.__setattr__(self, "seeds", reported)

    def trials(self) -> list[dict]:
        """Every setting of the grid, in order: one dict of knob -> value per trial, in the JSON
        form a record keeps (lists for tuples), so a trial compares equal to its record."""
        return grid(self.space)

    def record(self, scores) -> dict:
        """The tuning record: ``scores[k]`` holds trial k's score on each tuning seed, in the
        order of ``tuning_seeds`` (``trials()``'s order). Raises ValueError for a missing or
        non-finite score."""
        trials = self.trials()
        if len(scores) != len(trials):
            raise ValueError(
                f"scores must hold one entry per trial ({len(trials)}), got {len(scores)}"
            )
        rows, best = [], None
        for k, (settings, per_seed) in enumerate(zip(trials, scores, strict=True)):
            per_seed = [float(s) for s in per_seed]
            if len(per_seed) != len(self.tuning_seeds):
                raise ValueError(
                    f"scores[{k}] must hold one score per tuning seed ({len(self.tuning_seeds)}), "
                    f"got {len(per_seed)}"
                )
            if not all(math.isfinite(s) for s in per_seed):
                raise ValueError(f"scores[{k}] must be finite, got {per_seed}")
            score = sum(per_seed) / len(per_seed)
            rows.append({"settings": settings, "scores": per_seed, "score": score})
            if best is None or score > rows[best]["score"]:  # strict: a tie keeps the earlier
                best = k
        return to_jsonable(
            {
                "claim": self.claim,
                "space": {knob: list(values) for knob, values in self.space.items()},
                "budget": self.budget,
                "metric": self.metric,
                "trials": rows,
                "chosen": rows[best]["settings"],
                "tuning_seeds": list(self.tuning_seeds),
                "seeds": list(self.seeds),
            }
        )


def grid(space: Mapping[str, Sequence]) -> list[dict]:
    """Every setting of ``space`` (knob -> values) in product order, in JSON form."""
    knobs = list(space)
    return [
        to_jsonable(dict(zip(knobs, values, strict=True)))
        for values in itertools.product(*space.values())
    ]


def check_knobs(settings: Mapping, space: Mapping) -> None:
    """ValueError naming any knob of ``settings`` that ``space`` does not hold."""
    unknown = sorted(set(settings) - set(space))
    if unknown:
        raise ValueError(f"settings hold unknown knob(s) {unknown}; known: {list(space)}")


def trial_scores(rows, n_trials: int, n_seeds: int, score, claim: str) -> list[list[float]]:
    """Each trial's score on each tuning seed, for ``TuningProtocol.record``, from a sweep's
    rows in ``run_sweep``'s order (config by config, each over the tuning seeds): a trial's runs
    are consecutive configs, and its score on a seed is the mean of ``score(row)`` over them.
    A failed run stops with its traceback (RuntimeError naming ``claim``)."""
    failed = [r["error"] for r in rows if r["status"] != "ok"]
    if failed:
        raise RuntimeError(f"a {claim} tuning run failed:\n{failed[0]}")
    values = np.array([score(r) for r in rows], np.float64).reshape(n_trials, -1, n_seeds)
    return values.mean(axis=1).tolist()


def tuning_seeds(seed: int, n: int) -> list[int]:
    """The ``n`` tuning seeds of a notebook run with ``seed``."""
    seed, n = check_int("seed", seed, 0), check_int("n", n, 1)
    return [TUNING_SEED_OFFSET + seed + i for i in range(n)]


def check_record(record, name: str = "record") -> dict:
    """``record`` if it is a tuning record (``TuningProtocol.record``'s keys, the chosen setting
    among the trials, disjoint seeds); ValueError naming what is wrong otherwise."""
    if not isinstance(record, Mapping):
        raise ValueError(f"{name} must be a tuning record (a mapping), got {type(record).__name__}")
    missing = [key for key in RECORD_KEYS if key not in record]
    if missing:
        raise ValueError(f"{name} lacks the key(s) {missing}")
    if record["chosen"] not in [t["settings"] for t in record["trials"]]:
        raise ValueError(f"{name}'s chosen setting {record['chosen']} is none of its trials")
    if set(record["tuning_seeds"]) & set(record["seeds"]):
        raise ValueError(f"{name}'s tuning_seeds and seeds overlap")
    return dict(record)


def trial_label(settings: Mapping, short: Mapping[str, str] | None = None) -> str:
    """A compact label of one trial's settings (``short`` renames knobs), for figures."""
    short = short or {}

    def text(value):
        if isinstance(value, float):
            return f"{value:g}"
        if isinstance(value, list | tuple):
            return "/".join(text(v) for v in value)
        return str(value)

    return " ".join(f"{short.get(k, k)}{text(v)}" for k, v in settings.items())


def load_or_tune(
    protocol: TuningProtocol, runs, path, tune: Callable[[], dict]
) -> tuple[dict, bool]:
    """``(record, loaded)``: ``protocol``'s tuning record, read back from ``path`` when the file
    holds the record of this very protocol and these trial runs, else ``tune()``'s record,
    written there. ``runs`` describes every trial's runs (any JSON-able value: their configs,
    the tasks they are scored on); it is hashed with the protocol into the file's ``key``, so a
    changed knob, budget or seed tunes again. A readable file of another key is replaced
    (logged); a corrupt one stops with ``CorruptFileError`` naming it."""
    path = Path(path)
    key = config_hash({"protocol": dataclasses.asdict(protocol), **dict(runs)})
    if path.exists():
        saved = read_json(path, f"{protocol.claim} tuning record (JSON object)")
        try:
            record = check_record(saved.get("record"), f"{path}'s record")
        except ValueError as error:
            raise CorruptFileError(path, f"{protocol.claim} tuning record", str(error)) from error
        if saved.get("key") == key:
            return record, True
        LOG.warning("%s holds another protocol's record: tuning again and replacing it", path)
    record = check_record(tune())
    write_json_atomically(path, {"key": key, "record": record})
    return record, False
