"""Map parsing, the STUDY.md templates, move tables and config validation.

Every expected coordinate is read off STUDY.md by hand, as (x, y) with x the column and y the
row, row 0 at the top.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dronelib.env.delivery import DeliveryConfig
from dronelib.env.maps import TEMPLATES, GridMap, as_map, load_template, parse_map
from dronelib.env.moves import DELTAS, OUTCOMES, outcome_probs, realized_action

# The 10x10 template exactly as printed in STUDY.md (Fig. 18a).
STUDY_10X10 = [
    "..........",
    ".......F..",
    "..###.....",
    "..........",
    "....F...#.",
    "........#.",
    "......##..",
    "..F...#...",
    ".##.....F.",
    "..........",
]
STUDY_5X5 = [".....", ".#...", "...F.", ".....", "....."]


def cells(mask: np.ndarray) -> set[tuple[int, int]]:
    """(x, y) cells where a (height, width) mask is True."""
    ys, xs = np.nonzero(mask)
    return {(int(x), int(y)) for x, y in zip(xs, ys, strict=True)}


# ------------------------------------------------------------------------------ templates
def test_delivery_10x10_template_matches_study():
    g = load_template("delivery_10x10")
    assert (g.width, g.height, g.n_cells) == (10, 10, 100)
    assert g.text().splitlines() == STUDY_10X10
    assert cells(g.fuel) == {(7, 1), (4, 4), (2, 7), (8, 8)}
    blocked = {(2, 2), (3, 2), (4, 2), (8, 4), (8, 5), (6, 6), (7, 6), (6, 7), (1, 8), (2, 8)}
    assert cells(g.blocked) == blocked
    assert g.n_free == 100 - len(blocked) == 90
    assert not (g.fuel & g.blocked).any()
    assert set(map(tuple, g.fuel_cells.tolist())) == cells(g.fuel)
    assert g.name == "delivery_10x10"


def test_delivery_5x5_template_matches_study():
    g = load_template("delivery_5x5")
    assert (g.width, g.height) == (5, 5)
    assert g.text().splitlines() == STUDY_5X5
    assert cells(g.blocked) == {(1, 1)}
    assert cells(g.fuel) == {(3, 2)}
    assert g.n_free == 24


def test_aima_4x3_template():
    g = load_template("aima_4x3")
    assert (g.width, g.height) == (4, 3)
    assert cells(g.blocked) == {(1, 1)}
    assert g.marks["G"] == ((3, 0),)  # goal top right
    assert g.marks["P"] == ((3, 1),)  # penalty just below it
    assert not g.fuel.any()
    assert g.n_free == 11


def test_gridworld_and_rendezvous_templates():
    g = load_template("gridworld_5x5")
    assert (g.width, g.height) == (5, 5)
    assert len(g.marks["G"]) == 1 and len(g.marks["P"]) == 1
    for x, y in g.marks["G"] + g.marks["P"]:
        assert not g.blocked[y, x]
    r = load_template("rendezvous_5x5")
    assert (r.width, r.height) == (5, 5)
    assert not r.blocked.any() and not r.fuel.any()
    assert r.marks["R"] == ((2, 2),)


@pytest.mark.parametrize("name", sorted(TEMPLATES))
def test_every_template_round_trips(name):
    g = load_template(name)
    text, symbols = TEMPLATES[name]
    assert g.text() == text.strip("\n")
    again = parse_map(g.text(), symbols=symbols)
    assert np.array_equal(again.blocked, g.blocked)
    assert np.array_equal(again.fuel, g.fuel)
    assert again.marks == g.marks
    # free_cells is row-major and excludes exactly the blocked cells
    free = g.free_cells
    assert len(free) == g.n_free == int((~g.blocked).sum())
    assert list(map(tuple, free.tolist())) == sorted(
        ((x, y) for x in range(g.width) for y in range(g.height) if not g.blocked[y, x]),
        key=lambda c: (c[1], c[0]),
    )
    assert as_map(name).text() == g.text()
    assert name in repr(g)


def test_study_defaults_per_template():
    big = DeliveryConfig(map="delivery_10x10")
    assert (big.f_max, big.horizon, big.gamma, big.p_act) == (10, 100, 0.99, 0.8)
    small = DeliveryConfig(map="delivery_5x5")
    assert (small.f_max, small.horizon) == (5, 50)
    assert (small.r_deliver, small.r_pick, small.r_refuel, small.r_move) == (1.0, 0.1, 0.05, -0.04)


# ------------------------------------------------------------------------------ next_cell
def brute_next_cell(g: GridMap) -> dict[tuple[int, int], list[int]]:
    """Free cell index -> flat cell reached by each of the 5 actions, one cell at a time."""
    step = {0: (0, 0), 1: (0, -1), 2: (0, 1), 3: (-1, 0), 4: (1, 0)}  # noop, up, down, left, right
    out = {}
    for y in range(g.height):
        for x in range(g.width):
            if g.blocked[y, x]:
                continue
            row = []
            for a in range(5):
                nx, ny = x + step[a][0], y + step[a][1]
                if 0 <= nx < g.width and 0 <= ny < g.height and not g.blocked[ny, nx]:
                    row.append(ny * g.width + nx)
                else:
                    row.append(y * g.width + x)
            out[(x, y)] = row
    return out


@st.composite
def map_texts(draw):
    width, height = draw(st.integers(1, 7)), draw(st.integers(1, 7))
    symbols = draw(
        st.lists(st.sampled_from(".#F"), min_size=width * height, max_size=width * height)
    )
    if all(s == "#" for s in symbols):
        symbols[draw(st.integers(0, width * height - 1))] = "."
    return "\n".join("".join(symbols[r * width : (r + 1) * width]) for r in range(height))


@pytest.mark.parametrize("name", sorted(TEMPLATES))
def test_next_cell_templates_brute_force(name):
    g = load_template(name)
    for (x, y), row in brute_next_cell(g).items():
        assert g.next_cell[y * g.width + x].tolist() == row, (x, y)


@settings(max_examples=150, deadline=None)
@given(map_texts())
def test_next_cell_random_maps_brute_force(text):
    g = parse_map(text)
    rows = text.splitlines()
    assert (g.height, g.width) == (len(rows), len(rows[0]))
    for y, line in enumerate(rows):
        for x, s in enumerate(line):
            assert g.blocked[y, x] == (s == "#")
            assert g.fuel[y, x] == (s == "F")
    assert g.text() == text
    nc = g.next_cell
    assert nc.shape == (g.n_cells, 5) and nc.dtype == np.int64
    for (x, y), row in brute_next_cell(g).items():
        assert nc[y * g.width + x].tolist() == row, (x, y)


def test_move_model_tables():
    # deltas: up is y - 1 (row 0 on top), down y + 1, left x - 1, right x + 1
    assert DELTAS.tolist() == [[0, 0], [0, -1], [0, 1], [-1, 0], [1, 0]]
    # up/down drift left first then right; left/right drift up first then down
    assert OUTCOMES.tolist() == [[0, 0, 0], [1, 3, 4], [2, 3, 4], [3, 1, 2], [4, 1, 2]]
    p = outcome_probs(0.8)
    assert np.allclose(p[0], [1, 0, 0]) and np.allclose(p[1:], [0.8, 0.1, 0.1])
    assert np.allclose(p.sum(axis=1), 1.0)
    draws = np.array([0.0, 0.79, 0.8, 0.89, 0.95, 0.999])
    assert realized_action(np.full(6, 1), draws, 0.8).tolist() == [1, 1, 3, 3, 4, 4]
    assert realized_action(np.full(6, 4), draws, 0.8).tolist() == [4, 4, 1, 1, 2, 2]
    assert realized_action(np.zeros(6, np.int64), draws, 0.8).tolist() == [0] * 6
    assert realized_action(np.full(6, 2), draws, 1.0).tolist() == [2] * 6
    assert realized_action(np.full(6, 3), draws, 0.0).tolist() == [1, 2, 2, 2, 2, 2]


# ------------------------------------------------------------------------------ bad text
@pytest.mark.parametrize(
    ("text", "row", "col", "symbol"),
    [
        ("...\n.x.\n...", 1, 1, "x"),
        ("..?", 0, 2, "?"),
        ("...\n...\nG..", 2, 0, "G"),  # G is no delivery symbol
        ("....\n...F\n#..5", 2, 3, "5"),
    ],
)
def test_unknown_symbol_names_row_column_symbol(text, row, col, symbol):
    with pytest.raises(ValueError) as err:
        parse_map(text)
    msg = str(err.value)
    assert f"row {row}" in msg and f"column {col}" in msg and repr(symbol) in msg


def test_marks_need_their_symbol_set():
    g = parse_map("..G\n.P.", symbols=".#GP")
    assert g.marks == {"G": ((2, 0),), "P": ((1, 1),)}
    assert not g.blocked.any()
    with pytest.raises(ValueError, match="unknown symbol 'F'"):
        parse_map("F..", symbols=".#GP")


@pytest.mark.parametrize(("text", "row"), [("...\n..\n...", 1), ("..\n..\n...", 2), ("..\n.", 1)])
def test_ragged_rows_name_the_row(text, row):
    with pytest.raises(ValueError, match=f"row {row} has"):
        parse_map(text)


@pytest.mark.parametrize("text", ["", "\n\n", "   \n  "])
def test_empty_text(text):
    with pytest.raises(ValueError, match="empty"):
        parse_map(text)


@pytest.mark.parametrize("text", ["#", "##\n##", "###\n###\n###"])
def test_no_free_cell(text):
    with pytest.raises(ValueError, match="no free cell"):
        parse_map(text)


def test_non_string_text():
    with pytest.raises(ValueError, match="str"):
        parse_map(None)


def test_as_map_rejects_unknown_names():
    for spec in ("delivery_7x7", "nope", "", 42):
        with pytest.raises(ValueError, match="map must be"):
            as_map(spec)


# ------------------------------------------------------------------------------ config
def test_too_few_free_cells_for_agents():
    assert DeliveryConfig(map="delivery_5x5", n_agents=8).n_agents == 8  # 24 free = 3 * 8
    with pytest.raises(ValueError, match="n_agents=9 needs 27 distinct free cells") as err:
        DeliveryConfig(map="delivery_5x5", n_agents=9)
    assert "24" in str(err.value)
    assert DeliveryConfig(map="..\n.#", n_agents=1).grid.n_free == 3  # exactly enough
    with pytest.raises(ValueError, match="n_agents"):
        DeliveryConfig(map="..\n##", n_agents=1)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("p_act", -0.1),
        ("p_act", 1.5),
        ("p_act", float("nan")),
        ("p_act", "high"),
        ("f_max", 0),
        ("f_max", -3),
        ("f_max", 2.5),
        ("horizon", 0),
        ("horizon", -1),
        ("horizon", True),
        ("gamma", 0.0),
        ("gamma", 1.5),
        ("gamma", -0.5),
        ("gamma", None),
        ("gamma", "high"),
        ("n_agents", 0),
        ("n_agents", -1),
        ("n_agents", 1.0),
        ("map", "delivery_3x3"),
    ],
)
def test_bad_config_fields_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        DeliveryConfig(**{"map": "delivery_5x5", field: value})


def test_config_edges_accepted():
    assert DeliveryConfig(map="delivery_5x5", p_act=0.0).p_act == 0.0
    assert DeliveryConfig(map="delivery_5x5", p_act=1).p_act == 1.0
    assert DeliveryConfig(map="delivery_5x5", gamma=1.0).gamma == 1.0
    cfg = DeliveryConfig(map="delivery_5x5", f_max=np.int64(1), horizon=1)
    assert (cfg.f_max, cfg.horizon) == (1, 1)
    assert cfg.with_(n_agents=2).grid is cfg.grid


def test_with_new_map_keeps_study_defaults():
    """f_max and horizon left to their defaults follow the map when ``with_`` changes it."""
    big = DeliveryConfig(map="delivery_10x10")
    small = big.with_(map="delivery_5x5")
    assert (small.f_max, small.horizon) == (5, 50)  # STUDY.md: F_max 5, T 50 on 5x5
    fixed = DeliveryConfig(map="delivery_10x10", f_max=7, horizon=30).with_(map="delivery_5x5")
    assert (fixed.f_max, fixed.horizon) == (7, 30)  # explicit values stay
    assert big.with_(n_agents=3).f_max == 10
