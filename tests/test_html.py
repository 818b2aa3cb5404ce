"""The study's notebooks rendered as HTML pages (``dronelib.study.html``, ``python -m
dronelib.study html``), and the committed ``docs/``."""

from __future__ import annotations

import base64
import re
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from dronelib.common.io import CorruptFileError
from dronelib.study.html import INDEX, export, summary_line

REPO_ROOT = Path(__file__).resolve().parents[1]
# A 1x1 PNG, as matplotlib's inline backend stores a figure (base64 in the output's data).
PIXEL = base64.b64encode(
    bytes.fromhex(
        "89504e470d0a1a0a0000000d4948445200000001000000010806000000"
        "1f15c4890000000d49444154789c6360000002000001e221bc330000000049454e44ae426082"
    )
).decode()


def notebook(title: str, with_figure: bool) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.cells = [
        nbformat.v4.new_markdown_cell(f"# {title}\nThe `first` sentence. The second one."),
        nbformat.v4.new_code_cell("print('a printed result: 0.8814')"),
    ]
    nb.cells[1].outputs = [nbformat.v4.new_output("stream", name="stdout", text="0.8814\n")]
    if with_figure:
        figure = nbformat.v4.new_code_cell("plt.plot([0, 1])")
        figure.outputs = [nbformat.v4.new_output("display_data", data={"image/png": PIXEL})]
        nb.cells.append(figure)
    return nb


@pytest.fixture
def study(tmp_path):
    """A notebooks folder of three notebooks, two of them executed (one with a figure)."""
    source, executed = tmp_path / "notebooks", tmp_path / "executed"
    source.mkdir()
    executed.mkdir()
    for stem, title in (("01_a", "01 · First"), ("02_b", "02 · Second"), ("03_c", "03 · Third")):
        nbformat.write(notebook(title, False), source / f"{stem}.ipynb")
    nbformat.write(notebook("01 · First", True), executed / "01_a.ipynb")
    nbformat.write(notebook("02 · Second", False), executed / "02_b.ipynb")
    return source, executed, tmp_path / "docs"


def test_each_executed_notebook_becomes_a_page_with_its_figures_inline(study):
    source, executed, docs = study
    written = export(executed, docs, source)
    assert [p.name for p in written] == ["01_a.html", "02_b.html", INDEX]
    page = (docs / "01_a.html").read_text(encoding="utf-8")
    assert f"data:image/png;base64,{PIXEL}" in page
    assert "0.8814" in page
    assert not list(docs.glob("*.png")), "figures sit inside the page"


def test_the_index_lists_every_notebook_with_one_line_and_links_the_rendered_ones(study):
    source, executed, docs = study
    export(executed, docs, source)
    index = (docs / INDEX).read_text(encoding="utf-8")
    items = re.findall(r"<li>(.*?)</li>", index)
    assert len(items) == 3
    assert items[0] == '<a href="01_a.html">01 · First</a>: The first sentence.'
    assert items[1].startswith('<a href="02_b.html">')
    assert "href" not in items[2] and "not rendered yet" in items[2]


def test_summary_line_reads_the_first_heading_and_sentence():
    nb = notebook("04 · Deep [correction](x.md)", False)
    assert summary_line(nb, "fallback") == ("04 · Deep correction", "The first sentence.")
    assert summary_line({"cells": []}, "fallback") == ("fallback", "")


def test_a_broken_executed_notebook_stops_the_export_and_names_it(study):
    source, executed, docs = study
    broken = executed / "03_c.ipynb"
    broken.write_text('{"cells": [', encoding="utf-8")
    with pytest.raises(CorruptFileError, match="03_c.ipynb"):
        export(executed, docs, source)
    assert broken.read_text(encoding="utf-8") == '{"cells": ['
    with pytest.raises(FileNotFoundError, match="notebooks"):
        export(executed, docs, source / "missing")


def test_the_cli_writes_the_pages(study):
    source, executed, docs = study
    args = ["--executed", executed, "--docs", docs, "--notebooks-dir", source]
    done = subprocess.run(
        [sys.executable, "-m", "dronelib.study", "html", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "wrote" in done.stdout and (docs / INDEX).is_file()


def test_the_committed_docs_index_every_page_and_stay_small():
    docs = REPO_ROOT / "docs"
    index = docs / INDEX
    if not index.is_file():
        pytest.skip("no rendered study yet (make all writes docs/)")
    text = index.read_text(encoding="utf-8")
    linked = set(re.findall(r'href="([^"]+\.html)"', text))
    pages = {p.name for p in docs.glob("*.html") if p.name != INDEX}
    assert linked == pages
    stems = {p.stem for p in (REPO_ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb")}
    assert {Path(p).stem for p in pages} <= stems
    assert sum(p.stat().st_size for p in docs.rglob("*") if p.is_file()) < 20e6
    readme = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    targets = re.findall(r"\]\((docs/[^)]+)\)", readme)
    for target in targets:
        assert (REPO_ROOT / target).is_file(), f"README links {target}, which is missing"
    # Once every notebook has its page, the README links each one.
    if {Path(p).stem for p in pages} == stems:
        assert {f"docs/{stem}.html" for stem in stems} <= set(targets)
