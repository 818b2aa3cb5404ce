"""Grid maps parsed from ASCII text, and the templates of STUDY.md.

Text has one line per row, row 0 at the top. ``.`` is a free cell, ``#`` a blocked cell (a
no-fly zone), ``F`` a fuel station (free). Environments may allow extra symbols, e.g. ``G``
(goal) and ``P`` (penalty) for the grid world, ``R`` (rendezvous) for the rendezvous problem;
those cells are free and their positions are kept in ``GridMap.marks``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from dronelib.env.moves import DELTAS, N_ACTIONS

DELIVERY_SYMBOLS = ".#F"


@dataclass(frozen=True, eq=False)
class GridMap:
    """A rectangular grid: blocked cells, fuel stations and other marked cells."""

    blocked: np.ndarray
    """(height, width) bool: True where the cell is blocked."""
    fuel: np.ndarray
    """(height, width) bool: True where a fuel station stands."""
    marks: dict[str, tuple[tuple[int, int], ...]] = field(default_factory=dict)
    """Extra symbol -> the (x, y) cells that carry it, in row-major order."""
    name: str = ""
    """Template name, or empty for a map parsed from user text."""

    @property
    def height(self) -> int:
        return int(self.blocked.shape[0])

    @property
    def width(self) -> int:
        return int(self.blocked.shape[1])

    @property
    def n_cells(self) -> int:
        return self.height * self.width

    @cached_property
    def free_cells(self) -> np.ndarray:
        """(k, 2) int64 array of the free (x, y) cells, row-major."""
        ys, xs = np.nonzero(~self.blocked)
        return np.stack([xs, ys], axis=1).astype(np.int64)

    @property
    def n_free(self) -> int:
        return int(self.free_cells.shape[0])

    @cached_property
    def fuel_cells(self) -> np.ndarray:
        ys, xs = np.nonzero(self.fuel)
        return np.stack([xs, ys], axis=1).astype(np.int64)

    @cached_property
    def next_cell(self) -> np.ndarray:
        """(n_cells, 5) int64: flat cell index reached by each move; walls and blocks stay put.

        Flat index is ``y * width + x``. Rows of blocked cells are filled but never used.
        """
        ys, xs = np.divmod(np.arange(self.n_cells), self.width)
        nx = xs[:, None] + DELTAS[None, :, 0]
        ny = ys[:, None] + DELTAS[None, :, 1]
        inside = (nx >= 0) & (nx < self.width) & (ny >= 0) & (ny < self.height)
        nxc, nyc = np.clip(nx, 0, self.width - 1), np.clip(ny, 0, self.height - 1)
        ok = inside & ~self.blocked[nyc, nxc]
        stay = np.arange(self.n_cells)[:, None].repeat(N_ACTIONS, axis=1)
        return np.where(ok, nyc * self.width + nxc, stay)

    def check_flat(self, name: str, cells) -> np.ndarray:
        """``cells`` (flat indices ``y * width + x``, any shape) as int64, or a ValueError naming
        ``name`` and the first cell that is not an integer free cell of this map."""
        arr = np.asarray(cells)
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{name} must be integer flat cells y * width + x, got {arr.dtype}")
        arr = arr.astype(np.int64)
        outside = (arr < 0) | (arr >= self.n_cells)
        bad = outside.copy()
        bad[~outside] = self.blocked.reshape(-1)[arr[~outside]]
        if bad.any():
            k = tuple(int(i) for i in np.argwhere(bad)[0])
            where = f"{name}[{', '.join(map(str, k))}]" if arr.ndim else name
            raise ValueError(
                f"{where} = {arr[k]} is not a free cell of the {self.width}x{self.height} map "
                f"(flat cells are 0..{self.n_cells - 1}, y * {self.width} + x, off blocked cells)"
            )
        return arr

    def text(self) -> str:
        """The map as ASCII text (marks drawn with their symbols)."""
        rows = np.full((self.height, self.width), ".", dtype="<U1")
        rows[self.blocked] = "#"
        rows[self.fuel] = "F"
        for symbol, cells in self.marks.items():
            for x, y in cells:
                rows[y, x] = symbol
        return "\n".join("".join(r) for r in rows)

    def __repr__(self) -> str:
        label = f" {self.name!r}" if self.name else ""
        return f"GridMap{label}({self.width}x{self.height}, {self.n_free} free)"


def parse_map(text: str, symbols: str = DELIVERY_SYMBOLS, name: str = "") -> GridMap:
    """Parse ASCII map text into a GridMap.

    ``symbols`` lists the allowed characters; ``.`` and ``#`` and ``F`` keep their meaning, any
    other allowed symbol marks a free cell. Raises ValueError naming the row, column and symbol.
    """
    if not isinstance(text, str):
        raise ValueError(f"map text must be a str, got {type(text).__name__}")
    lines = [line.strip() for line in text.splitlines()]
    # Blank lines around the map are layout; a blank line inside it is a ragged row.
    while lines and not lines[0]:
        lines.pop(0)
    while lines and not lines[-1]:
        lines.pop()
    if not lines:
        raise ValueError("map text is empty: give one line of symbols per row")
    width = len(lines[0])
    allowed = ", ".join(repr(s) for s in symbols)
    for row, line in enumerate(lines):
        if len(line) != width:
            raise ValueError(
                f"map row {row} has {len(line)} columns but row 0 has {width}: "
                "every row must have the same width"
            )
        for col, symbol in enumerate(line):
            if symbol not in symbols:
                raise ValueError(
                    f"map row {row}, column {col}: unknown symbol {symbol!r} (allowed: {allowed})"
                )
    grid = np.array([list(line) for line in lines])
    blocked = grid == "#"
    if blocked.all():
        raise ValueError("map has no free cell: every cell is '#'")
    marks = {}
    for symbol in symbols:
        if symbol in ".#F":
            continue
        ys, xs = np.nonzero(grid == symbol)
        marks[symbol] = tuple((int(x), int(y)) for x, y in zip(xs, ys, strict=True))
    return GridMap(blocked=blocked, fuel=grid == "F", marks=marks, name=name)


# Templates of STUDY.md; row 0 at the top.
AIMA_4X3 = """
...G
.#.P
....
"""
GRIDWORLD_5X5 = """
....G
.##.P
.....
.#.#.
.....
"""
RENDEZVOUS_5X5 = """
.....
.....
..R..
.....
.....
"""
DELIVERY_5X5 = """
.....
.#...
...F.
.....
.....
"""
DELIVERY_10X10 = """
..........
.......F..
..###.....
..........
....F...#.
........#.
......##..
..F...#...
.##.....F.
..........
"""

TEMPLATES = {
    "aima_4x3": (AIMA_4X3, ".#GP"),
    "gridworld_5x5": (GRIDWORLD_5X5, ".#GP"),
    "rendezvous_5x5": (RENDEZVOUS_5X5, ".#R"),
    "delivery_5x5": (DELIVERY_5X5, DELIVERY_SYMBOLS),
    "delivery_10x10": (DELIVERY_10X10, DELIVERY_SYMBOLS),
}


def load_template(name: str) -> GridMap:
    """One of the STUDY.md templates by name (see ``TEMPLATES``)."""
    if name not in TEMPLATES:
        raise ValueError(f"map template must be one of {sorted(TEMPLATES)}, got {name!r}")
    text, symbols = TEMPLATES[name]
    return parse_map(text, symbols=symbols, name=name)


def as_map(spec: GridMap | str, symbols: str = DELIVERY_SYMBOLS) -> GridMap:
    """A GridMap from a GridMap, a template name, or map text."""
    if isinstance(spec, GridMap):
        return spec
    if isinstance(spec, str) and spec in TEMPLATES:
        return load_template(spec)
    if isinstance(spec, str) and "\n" in spec.strip():
        return parse_map(spec, symbols=symbols)
    if isinstance(spec, str) and len(spec.strip()) > 0 and set(spec.strip()) <= set(symbols):
        return parse_map(spec, symbols=symbols)
    raise ValueError(
        f"map must be a GridMap, map text, or a template name in {sorted(TEMPLATES)}; got {spec!r}"
    )
