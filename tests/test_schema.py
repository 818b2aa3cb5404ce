"""The results schema (``dronelib.study.schema``): checked where a metric is written
(``StudyRun.metric``) and where a results file is read (``pipeline.read_results_file``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dronelib.common.io import CorruptFileError
from dronelib.study.pipeline import read_results_file
from dronelib.study.results import StudyRun
from dronelib.study.schema import NOTEBOOK_METRICS, SchemaError, check_metric, check_value

REPO_ROOT = Path(__file__).resolve().parents[1]
CRITIC = {"n_tasks": 10, "critic": {"corr": 0.99, "rmse": 0.04}, "logits": {"corr": 0.1, "rmse": 9}}


def test_every_notebook_has_a_schema_and_every_committed_results_file_fits_it():
    stems = {p.stem for p in (REPO_ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb")}
    assert stems == set(NOTEBOOK_METRICS)
    for path in sorted((REPO_ROOT / "results").glob("[0-9][0-9]_*.json")):
        read_results_file(path)  # raises, naming the file and the key, if it does not fit


def test_a_metric_the_notebook_does_not_declare_is_refused_where_it_is_written(tmp_path):
    run = StudyRun("06_ga", "smoke", tmp_path, seeds=[0])
    run.metric("critic", CRITIC)
    with pytest.raises(SchemaError, match=r"06_ga declares no metric 'critc'.*'critic'"):
        run.metric("critc", CRITIC)
    assert set(run.metrics) == {"critic"}


def test_a_metric_of_the_wrong_shape_names_the_key(tmp_path):
    run = StudyRun("06_ga", "smoke", tmp_path, seeds=[0])
    with pytest.raises(SchemaError, match=r"metrics\.critic lacks \['logits'\]"):
        run.metric("critic", {k: v for k, v in CRITIC.items() if k != "logits"})
    with pytest.raises(SchemaError, match=r"metrics\.critic\.critic\.corr must be float"):
        run.metric("critic", {**CRITIC, "critic": {"corr": "high", "rmse": 0.1}})
    # Other keys may sit beside the declared ones; a user's own notebook is free-form.
    run.metric("critic", {**CRITIC, "fit_wall_s": 170.2})
    StudyRun("99_mine", "smoke", tmp_path, seeds=[0]).metric("anything", {"x": [1, None]})


def test_scalar_types():
    check_value(1, float, "x")  # JSON writes 1.0 as 1
    for bad, kind in ((True, float), (True, int), (1.5, int), (None, float), ("1", float)):
        with pytest.raises(SchemaError, match="x must be"):
            check_value(bad, kind, "x")
    check_value(None, float | None, "x")
    check_value([1.0, None], list[float | None], "x")
    with pytest.raises(SchemaError, match=r"x\[1\] must be"):
        check_value([1.0, "a"], list[float | None], "x")


def test_a_results_file_that_does_not_fit_stops_the_report_and_names_file_and_key(tmp_path):
    path = tmp_path / "06_ga.json"
    payload = {
        "notebook": "06_ga",
        "profile": "smoke",
        "seeds": [0],
        "wall_s": 1.0,
        "metrics": {"critic": {"n_tasks": 10}},
        "claims": {},
    }
    path.write_text(json.dumps(payload))
    with pytest.raises(CorruptFileError, match=r"06_ga\.json.*metrics\.critic lacks"):
        read_results_file(path)
    other = tmp_path / "05_curriculum.json"
    other.write_text(json.dumps({**payload, "metrics": {"critic": CRITIC}}))
    with pytest.raises(CorruptFileError, match="holds the results of '06_ga'"):
        read_results_file(other)


def test_check_metric_reads_the_declared_types():
    check_metric("07_scaling", "fleet_seeds", 5)
    with pytest.raises(SchemaError, match="metrics.fleet_seeds must be int"):
        check_metric("07_scaling", "fleet_seeds", "five")
