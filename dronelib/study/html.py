"""The study, readable without running it: each executed notebook as one HTML page, and an index.

    python -m dronelib.study html [--executed build/full/notebooks] [--docs docs]

``make all`` executes the notebooks in the full profile (``build/full/notebooks/``, with their
outputs), then calls this: every executed notebook becomes ``docs/<notebook>.html``
(nbconvert's ``lab`` template; matplotlib's figures are PNG outputs, so they sit inline in the
page, and no file beside it is needed), and ``docs/index.html`` lists every notebook of
``notebooks/`` with one line each: its title, linked to its page, and the first sentence of its
introduction. A notebook that has no executed copy yet is listed without a link. The source
notebooks stay without outputs; ``docs/`` is what a reader on a code host opens.

Pages are written whole or not at all (``common.io.atomic_write``), as UTF-8.
"""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

from dronelib.common.io import CorruptFileError, atomic_write

INDEX = "index.html"
TEMPLATE = "lab"
"""nbconvert's template: JupyterLab's look, figures inline."""
_NOTEBOOK_FILE = re.compile(r"^\d{2}_\w+\.ipynb$")
# A sentence ends at . ! or ? before a space, but not after an abbreviation the notebooks use.
_SENTENCE_END = re.compile(
    r"(?<!\bFig\.)(?<!\bFigs\.)(?<!\beq\.)(?<!\beqs\.)(?<!e\.g\.)(?<!i\.e\.)(?<=[.!?])\s"
)
SUMMARY_CHARS = 200
"""An index line's summary is cut at a word boundary after this many characters."""
_MARKDOWN_INLINE = re.compile(r"[`*_]|\[([^\]]*)\]\([^)]*\)")


def read_notebook(path: Path) -> dict:
    """A notebook's JSON; a file that is not one raises CorruptFileError naming it."""
    hint = "re-run the notebook (python -m dronelib.study run --profile full --only NN)"
    try:
        notebook = json.loads(Path(path).read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CorruptFileError(path, "notebook", f"not JSON ({error})", hint) from error
    if not isinstance(notebook, dict) or not isinstance(notebook.get("cells"), list):
        raise CorruptFileError(path, "notebook", "it has no list of cells", hint)
    return notebook


def _plain(markdown: str) -> str:
    """Markdown inline marks removed (code ticks, emphasis; a link keeps its text)."""
    return _MARKDOWN_INLINE.sub(lambda m: m.group(1) or "", markdown).strip()


def summary_line(notebook: dict, fallback: str) -> tuple[str, str]:
    """``(title, first sentence)`` of a notebook: its first markdown heading, and the first
    sentence of the paragraph after it (either empty when there is none)."""
    for cell in notebook["cells"]:
        if cell.get("cell_type") != "markdown":
            continue
        source = cell.get("source", "")
        text = "".join(source) if isinstance(source, list) else str(source)
        lines = text.strip().splitlines()
        if not lines or not lines[0].startswith("#"):
            continue
        title = _plain(lines[0].lstrip("#"))
        paragraph = " ".join(line.strip() for line in lines[1:]).strip()
        first = _plain(_SENTENCE_END.split(paragraph, maxsplit=1)[0]) if paragraph else ""
        if len(first) > SUMMARY_CHARS:
            first = first[:SUMMARY_CHARS].rsplit(" ", 1)[0] + " ..."
        return title, first
    return fallback, ""


def render_page(executed: Path) -> str:
    """One executed notebook as a standalone HTML page (nbconvert, ``TEMPLATE``)."""
    import nbconvert  # deferred: the rest of the study needs no nbconvert
    import nbformat

    read_notebook(executed)  # a clear error for a file that is not a notebook
    node = nbformat.read(str(executed), as_version=4)
    body, _ = nbconvert.HTMLExporter(template_name=TEMPLATE).from_notebook_node(node)
    return body


def render_index(notebooks_dir: Path, pages: set[str]) -> str:
    """The index page: every ``NN_*.ipynb`` of ``notebooks_dir``, in order, one line each;
    ``pages`` are the stems that have a rendered page."""
    items = []
    for path in sorted(p for p in Path(notebooks_dir).iterdir() if _NOTEBOOK_FILE.match(p.name)):
        title, first = summary_line(read_notebook(path), path.stem)
        name = html.escape(title)
        link = f'<a href="{path.stem}.html">{name}</a>' if path.stem in pages else name
        missing = "" if path.stem in pages else " <em>(not rendered yet: make all writes it)</em>"
        rest = f": {html.escape(first)}" if first else ""
        items.append(f"  <li>{link}{rest}{missing}</li>")
    return "\n".join(
        [
            "<!doctype html>",
            '<html lang="en">',
            "<head>",
            '<meta charset="utf-8">',
            "<title>dronelib: the study, rendered</title>",
            "<style>body{font-family:sans-serif;max-width:60em;margin:2em auto;line-height:1.5}"
            "li{margin:0.4em 0}</style>",
            "</head>",
            "<body>",
            "<h1>dronelib: the study, rendered</h1>",
            "<p>Each page is one notebook as <code>make all</code> executed it (the full "
            "profile), with its figures and printed results. The notebooks themselves are kept "
            "without outputs under <code>notebooks/</code>; the numbers are in "
            "<code>results/</code>.</p>",
            "<ul>",
            *items,
            "</ul>",
            "</body>",
            "</html>",
            "",
        ]
    )


def _write(path: Path, text: str) -> None:
    data = text.encode("utf-8")
    atomic_write(path, lambda handle: handle.write(data), binary=True)


def export(executed_dir: Path, docs_dir: Path, notebooks_dir: Path) -> list[Path]:
    """Render every executed ``NN_*.ipynb`` of ``executed_dir`` into ``docs_dir`` and rewrite
    the index over ``notebooks_dir``'s notebooks. Returns the pages written, index last."""
    executed_dir, docs_dir = Path(executed_dir), Path(docs_dir)
    if not Path(notebooks_dir).is_dir():
        raise FileNotFoundError(f"no notebooks folder at {notebooks_dir}")
    docs_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if executed_dir.is_dir():
        for path in sorted(executed_dir.iterdir()):
            if _NOTEBOOK_FILE.match(path.name):
                page = docs_dir / f"{path.stem}.html"
                _write(page, render_page(path))
                written.append(page)
    pages = {p.stem for p in docs_dir.glob("*.html") if p.name != INDEX}
    index = docs_dir / INDEX
    _write(index, render_index(notebooks_dir, pages))
    return [*written, index]
