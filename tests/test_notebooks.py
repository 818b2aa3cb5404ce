"""The study's notebooks: committed clean, parametrized, and each one runs in the smoke profile."""

from __future__ import annotations

import ast
import json

import nbformat
import pytest

from dronelib.study.pipeline import NOTEBOOK_FILE, REPO_ROOT, run_notebooks

NOTEBOOKS_DIR = REPO_ROOT / "notebooks"
ALL_NOTEBOOKS = sorted(NOTEBOOKS_DIR.glob("*.ipynb"))
STUDY_NOTEBOOKS = [path for path in ALL_NOTEBOOKS if NOTEBOOK_FILE.match(path.name)]
CONTRACT_KEYS = {"notebook", "profile", "seeds", "wall_s", "metrics", "claims"}
NO_NOTEBOOKS = pytest.mark.skip(reason="notebooks/ holds no notebook yet")


def notebook_params(paths):
    """One test per notebook, named by it; a single skipped one while there are none."""
    if not paths:
        return [pytest.param(None, marks=NO_NOTEBOOKS, id="no-notebooks")]
    return [pytest.param(path, id=path.stem) for path in paths]


def assigned_names(source: str) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(source)):
        targets = node.targets if isinstance(node, ast.Assign) else []
        if isinstance(node, ast.AnnAssign):
            targets = [node.target]
        names |= {target.id for target in targets if isinstance(target, ast.Name)}
    return names


@pytest.mark.parametrize("path", notebook_params(ALL_NOTEBOOKS))
def test_notebook_is_committed_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    dirty = [
        index
        for index, cell in enumerate(notebook.cells)
        if cell.cell_type == "code" and (cell.get("outputs") or cell.get("execution_count"))
    ]
    assert not dirty, (
        f"{path.name}: code cells {dirty} have outputs or execution counts; clear them "
        f"before committing (jupyter nbconvert --clear-output --inplace {path.name})"
    )


@pytest.mark.parametrize("path", notebook_params(STUDY_NOTEBOOKS))
def test_notebook_has_a_parameters_cell(path):
    notebook = nbformat.read(path, as_version=4)
    tagged = [cell for cell in notebook.cells if "parameters" in cell.metadata.get("tags", [])]
    assert len(tagged) == 1, f"{path.name}: needs exactly one cell tagged 'parameters'"
    missing = {"profile", "out_dir"} - assigned_names(tagged[0].source)
    assert not missing, f"{path.name}: the parameters cell does not define {sorted(missing)}"


@pytest.mark.parametrize("path", notebook_params(STUDY_NOTEBOOKS))
def test_notebook_runs_in_the_smoke_profile(path):
    run_notebooks(profile="smoke", only=[path.name[:2]])
    results_file = REPO_ROOT / "build" / "smoke" / "results" / f"{path.stem}.json"
    assert results_file.is_file(), f"{path.name} wrote no {results_file}"
    data = json.loads(results_file.read_text())
    assert CONTRACT_KEYS <= set(data), f"{path.name}: missing {CONTRACT_KEYS - set(data)}"
    assert data["notebook"] == path.stem and data["profile"] == "smoke"
