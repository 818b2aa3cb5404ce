"""Text and matplotlib renderings of the problems, in the style of the paper's Figs. 3, 4 and 18.

Every function here is plain: it takes an environment (or a problem and its values) and draws it,
so figures never need widgets (``dronelib.viz.widgets`` only wraps these).

Delivery pictures (Figs. 4, 18)
    Row 0 at the top, ``(x, y)`` = (column, row). Blocked cells are dark, fuel stations pale
    yellow with an ``F``. Drone ``i`` has its own colour (tab10 up to 10 drones, tab20 up to 20):
    the drone is a filled circle with its index, its packet a square, its delivery point a hollow
    star, each labelled with the same index. A drone carrying its packet wears a small square
    badge (the packet is no longer drawn on the map); a drone that has delivered is drawn as a
    filled star on its delivery point; a drone out of fuel (and not delivered) has a red dashed
    rim. Fuel is the number at the drone's lower right. Several things in one cell are laid out
    side by side, smaller, so that none hides another. In continuous operation
    (``draw_delivery(continuous=True)``) a drone that has delivered is idle: a pale circle with a
    dotted rim and its fuel; one on a refuel trip wears a yellow "F" badge.

Text: ``dronelib.env.text.text_delivery`` (Gymnasium's ``ansi`` render mode uses it).
"""

from __future__ import annotations

import textwrap
from collections import defaultdict
from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import colormaps
from matplotlib.colors import Normalize, to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, PathPatch, Rectangle
from matplotlib.path import Path
from matplotlib.transforms import Affine2D

from dronelib.common.io import to_jsonable
from dronelib.env.delivery import DeliveryEnv
from dronelib.env.moves import DELTAS
from dronelib.env.text import episode_view
from dronelib.study.tuning import check_record, trial_label

BLOCKED_COLOR = "#3b3b3b"
FUEL_COLOR = "#fff0a0"
FUEL_TEXT_COLOR = "#a07800"
GRID_COLOR = "#b0b0b0"
GOAL_COLOR = "#2ca02c"
PENALTY_COLOR = "#d62728"
STUCK_COLOR = "#d62728"

# Letters of drones 0-9 in the text render; "f" is skipped so that no delivery point reads as
# a fuel station "F".


# ------------------------------------------------------------------------------ helpers
def drone_colors(n: int) -> list[tuple[float, float, float]]:
    """n distinct RGB colours: tab10 up to 10 drones, tab20 up to 20, then a hue wheel."""
    if n <= 10:
        cmap = colormaps["tab10"]
        return [cmap(i)[:3] for i in range(n)]
    if n <= 20:
        # tab20 pairs dark and light shades; dark shades first keeps neighbours distinct.
        cmap = colormaps["tab20"]
        order = [*range(0, 20, 2), *range(1, 20, 2)]
        return [cmap(order[i])[:3] for i in range(n)]
    cmap = colormaps["hsv"]
    return [cmap(i / n)[:3] for i in range(n)]


def _ink(color) -> str:
    """Black or white text, whichever reads better on ``color``."""
    r, g, b = to_rgb(color)
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.55 else "white"


def _cell_points(ax, n_cols: int) -> float:
    """Width of one grid cell in typographic points (font sizes scale with the picture)."""
    fig = ax.figure
    width_in = ax.get_position().width * fig.get_figwidth()
    height_in = ax.get_position().height * fig.get_figheight()
    # The axes are square-celled (aspect equal), so the tighter side decides.
    return 72.0 * min(width_in / n_cols, height_in / max(1, _rows_of(ax)))


def _rows_of(ax) -> int:
    lo, hi = sorted(ax.get_ylim())
    return round(hi - lo)


def _draw_board(ax, grid, fuel_letter: bool = True) -> float:
    """Cells, blocked cells, fuel stations and grid lines; returns the cell size in points."""
    w, h = grid.width, grid.height
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)  # row 0 at the top
    ax.set_aspect("equal")
    ax.set_facecolor("white")
    cell_pt = _cell_points(ax, w)
    for y, x in zip(*np.nonzero(grid.blocked), strict=True):
        ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, color=BLOCKED_COLOR, zorder=1))
    for y, x in zip(*np.nonzero(grid.fuel), strict=True):
        ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, color=FUEL_COLOR, zorder=1))
        if fuel_letter:
            # In the corner, so that a drone on the station leaves it readable.
            ax.text(
                x - 0.44,
                y - 0.42,
                "F",
                ha="left",
                va="top",
                fontsize=0.3 * cell_pt,
                fontweight="bold",
                color=FUEL_TEXT_COLOR,
                zorder=2,
            )
    ax.hlines(np.arange(h + 1) - 0.5, -0.5, w - 0.5, color=GRID_COLOR, lw=0.6, zorder=1.5)
    ax.vlines(np.arange(w + 1) - 0.5, -0.5, h - 0.5, color=GRID_COLOR, lw=0.6, zorder=1.5)
    ax.set_xticks(range(w))
    ax.set_yticks(range(h))
    ax.tick_params(length=0, labelsize=max(5.0, min(9.0, 0.28 * cell_pt)), pad=2)
    for side in ax.spines.values():
        side.set_color(GRID_COLOR)
    return cell_pt


def _slots(k: int) -> tuple[list[tuple[float, float]], float]:
    """Offsets of k things sharing a cell (rows of ceil(sqrt k), centred) and their scale."""
    if k <= 1:
        return [(0.0, 0.0)], 1.0
    m = int(np.ceil(np.sqrt(k)))
    rows = int(np.ceil(k / m))
    step = 0.92 / m
    out = []
    for r in range(rows):
        in_row = min(m, k - r * m)
        y = (r - (rows - 1) / 2) * step
        for c in range(in_row):
            out.append(((c - (in_row - 1) / 2) * step, y))
    # Two things side by side have room for more than half the size.
    return out, {2: 0.7, 3: 0.58, 4: 0.58}.get(k, 1.1 / m)


def _star(cx: float, cy: float, radius: float, **kw) -> PathPatch:
    # Flip y: the axes are inverted (row 0 at the top), the star should still point up.
    path = Path.unit_regular_star(5, 0.45)
    tr = Affine2D().scale(radius, -radius).translate(cx, cy)
    return PathPatch(tr.transform_path(path), **kw)


# ---------------------------------------------------------------------- delivery: matplotlib
def delivery_legend_handles(color="0.45") -> list:
    """Proxy artists explaining the delivery symbols (the paper's Fig. 4c legend)."""
    dot = dict(linestyle="none", markeredgecolor="black", markeredgewidth=0.8)
    return [
        Line2D([], [], marker="o", markersize=10, markerfacecolor=color, label="drone", **dot),
        Line2D([], [], marker="s", markersize=7, markerfacecolor=color, label="packet", **dot),
        Line2D(
            [],
            [],
            marker="*",
            markersize=12,
            markerfacecolor="white",
            markeredgecolor=color,
            markeredgewidth=1.5,
            linestyle="none",
            label="delivery point",
        ),
        (
            Line2D([], [], marker="o", markersize=10, markerfacecolor=color, **dot),
            Line2D([], [], marker="s", markersize=4, markerfacecolor=color, **dot),
        ),
        Line2D([], [], marker="*", markersize=13, markerfacecolor=color, label="delivered", **dot),
        Line2D(
            [],
            [],
            marker="o",
            markersize=10,
            markerfacecolor=color,
            markeredgecolor=STUCK_COLOR,
            markeredgewidth=1.6,
            linestyle="none",
            label="out of fuel",
        ),
        Patch(facecolor=FUEL_COLOR, edgecolor=GRID_COLOR, label="fuel station (F)"),
        Patch(facecolor=BLOCKED_COLOR, label="blocked (no-fly)"),
    ]


def add_delivery_legend(target, **kw):
    """Put the symbol legend on an Axes or Figure (``kw`` go to ``legend``)."""
    from matplotlib.legend_handler import HandlerTuple

    handles = delivery_legend_handles()
    labels = [getattr(h, "get_label", lambda: "")() for h in handles]
    labels[3] = "carrying its packet"
    # Overlay the badge on the drone for the "carrying" entry.
    kw.setdefault("handler_map", {tuple: HandlerTuple(ndivide=1, pad=0)})
    kw.setdefault("fontsize", 8)
    kw.setdefault("frameon", False)
    return target.legend(handles, labels, **kw)


def draw_delivery(
    ax,
    env: DeliveryEnv,
    episode: int = 0,
    title: str | None = None,
    show_fuel: bool = True,
    continuous: bool = False,
):
    """Snapshot of one episode of ``env`` on ``ax`` (symbols in the module docstring).

    ``title=None`` writes the step and the picked/delivered counts; ``""`` draws none.
    ``continuous``: continuous operation (``assign.dispatch.simulate``): a drone that has
    delivered is idle, drawn as a drone with its fuel (a dotted edge) and not as a delivered
    star, and a drone on a refuel trip (a task whose packet is its station) wears an "F"
    badge, with no delivery star. Returns ``ax``.
    """
    v = episode_view(env, episode)
    grid, n = env.grid, env.n_agents
    ax.cla()
    cell_pt = _draw_board(ax, grid)
    colors = drone_colors(n)
    trip = np.zeros(n, bool)
    if continuous:
        trip = v["picked"] & ~v["delivered"] & (v["packet"] == v["dest"]).all(axis=1)
    v = dict(v, refuel=trip)

    # What stands in each cell: delivery points and packets first, drones on top.
    things = defaultdict(list)
    for i in range(n):
        if not v["delivered"][i] and not trip[i]:
            things[tuple(v["dest"][i])].append(("dest", i))
    for i in range(n):
        if not v["picked"][i]:
            things[tuple(v["packet"][i])].append(("packet", i))
    for i in range(n):
        if v["delivered"][i]:
            kind = "idle" if continuous else "delivered"
        else:
            kind = "drone"
        things[tuple(v["cell"][i])].append((kind, i))

    for (x, y), items in things.items():
        offsets, scale = _slots(len(items))
        for (kind, i), (ox, oy) in zip(items, offsets, strict=True):
            _draw_thing(ax, kind, i, x + ox, y + oy, scale, colors[i], v, cell_pt, show_fuel)

    if title is None:
        title = (
            f"t = {v['t']}: picked {int(v['picked'].sum())}/{n}, "
            f"delivered {int(v['delivered'].sum())}/{n}"
        )
    if title:
        ax.set_title(title, fontsize=max(8.0, min(12.0, 0.45 * cell_pt)))
    return ax


def _label(ax, x, y, text, size, color, zorder, bold=True):
    ax.text(
        x,
        y,
        text,
        ha="center",
        va="center",
        fontsize=size,
        color=color,
        fontweight="bold" if bold else "normal",
        zorder=zorder,
    )


def _tint(color, amount: float = 0.25):
    """``color`` mixed with white (a light fill that keeps the index readable)."""
    return tuple(1 - amount * (1 - c) for c in to_rgb(color))


def _draw_thing(ax, kind, i, cx, cy, scale, color, v, cell_pt, show_fuel):
    label = str(i)
    font = cell_pt * scale * (0.36 if len(label) == 1 else 0.28)
    if kind == "dest":
        r = 0.42 * scale
        ax.add_patch(_star(cx, cy, r, facecolor=_tint(color), edgecolor=color, lw=1.8, zorder=3))
        _label(ax, cx, cy + 0.08 * r, label, 0.72 * font, "black", 3.1)
    elif kind == "packet":
        s = 0.4 * scale
        ax.add_patch(
            Rectangle(
                (cx - s / 2, cy - s / 2), s, s, facecolor=color, edgecolor="black", lw=0.7, zorder=3
            )
        )
        _label(ax, cx, cy, label, 0.75 * font, _ink(color), 3.1)
    elif kind == "delivered":
        r = 0.44 * scale
        ax.add_patch(_star(cx, cy, r, facecolor=color, edgecolor="black", lw=0.8, zorder=4))
        _label(ax, cx, cy + 0.08 * r, label, 0.8 * font, _ink(color), 4.1)
    else:  # an active, idle (continuous operation) or stuck drone
        r = 0.3 * scale
        stuck = v["fuel"][i] <= 0
        idle = kind == "idle"
        ax.add_patch(
            Circle(
                (cx, cy),
                r,
                facecolor=_tint(color, 0.6) if idle else color,
                zorder=4,
                edgecolor=STUCK_COLOR if stuck else "black",
                lw=2.0 if stuck else 0.8,
                ls=(0, (2, 1)) if stuck else ((0, (1, 1)) if idle else "-"),
            )
        )
        _label(ax, cx, cy, label, font, "black" if idle else _ink(color), 4.1)
        if v.get("refuel", np.zeros(len(v["fuel"]), bool))[i]:
            # On a refuel trip: an "F" badge (a fuel station's letter) instead of a packet.
            bx, by = cx + 0.75 * r, cy - 0.75 * r
            ax.add_patch(
                Circle(
                    (bx, by), 0.4 * r, facecolor=FUEL_COLOR, edgecolor="black", lw=0.7, zorder=4.2
                )
            )
            _label(ax, bx, by, "F", max(5.0, 0.6 * font), "black", 4.3)
        elif v["picked"][i] and not idle:
            # The carried packet as a badge at the drone's upper right.
            s = 0.55 * r
            bx, by = cx + 0.75 * r, cy - 0.75 * r
            ax.add_patch(
                Rectangle(
                    (bx - s / 2, by - s / 2),
                    s,
                    s,
                    facecolor=color,
                    edgecolor="black",
                    lw=0.7,
                    zorder=4.2,
                )
            )
        if show_fuel:
            fuel = int(v["fuel"][i])
            ax.text(
                cx + 0.55 * r,
                cy + 0.5 * r,
                str(fuel),
                ha="left",
                va="top",
                fontsize=max(5.0, 0.7 * font),
                zorder=4.3,
                color=STUCK_COLOR if fuel == 0 else "black",
                fontweight="bold" if fuel == 0 else "normal",
                bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.85),
            )


def draw_episode_strip(
    env: DeliveryEnv,
    states: Sequence[dict],
    times: Sequence | None = None,
    episode: int = 0,
    ncols: int | None = None,
    panel_size: float = 4.0,
    legend: bool = True,
    suptitle: str | None = None,
    show_fuel: bool = True,
) -> Figure:
    """Snapshots of an episode side by side, from ``env.get_state()`` copies.

    ``states``: the snapshots to draw (one panel each); ``times``: their labels (default each
    snapshot's own step t). ``ncols`` panels per row (default all in one row). The env is put
    back in the state it had. Returns the Figure.
    """
    states = list(states)
    if not states:
        raise ValueError("states is empty: give at least one env.get_state() snapshot")
    if times is not None and len(times) != len(states):
        raise ValueError(f"times has {len(times)} labels for {len(states)} states")
    k = len(states)
    ncols = k if ncols is None else max(1, min(int(ncols), k))
    nrows = int(np.ceil(k / ncols))
    aspect = env.grid.height / env.grid.width
    extra = 1.9 if legend else 0.0  # room on the right for the legend
    fig = plt.figure(figsize=(ncols * panel_size + extra, nrows * panel_size * aspect + 0.5))
    right = 1 - extra / fig.get_figwidth()
    top = 1 - (0.55 if suptitle else 0.35) / fig.get_figheight()
    axes = fig.subplots(nrows, ncols, squeeze=False)
    fig.subplots_adjust(left=0.03, right=right - 0.01, bottom=0.04, top=top, wspace=0.12)
    saved = env.get_state()
    try:
        for j, ax in enumerate(axes.flat):
            if j >= k:
                ax.set_axis_off()
                continue
            env.set_state(states[j])
            n = env.n_agents
            t = int(env.t[episode]) if times is None else times[j]
            picked, delivered = env.picked[episode].sum(), env.delivered[episode].sum()
            title = f"t = {t}: picked {picked}/{n}, delivered {delivered}/{n}"
            draw_delivery(ax, env, episode, title=title, show_fuel=show_fuel)
    finally:
        env.set_state(saved)
    if legend:
        add_delivery_legend(fig, loc="center left", bbox_to_anchor=(right, 0.5))
    if suptitle:
        fig.suptitle(suptitle)
    return fig


# ------------------------------------------------------------------------- tabular problems
def _value_text(value: float) -> str:
    return f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"


def _value_image(ax, on_grid: np.ndarray, cmap, norm, colorbar: bool) -> None:
    """Values per cell as a colour image under the board, with an optional V* colour bar."""
    h, w = on_grid.shape
    image = ax.imshow(
        on_grid,
        cmap=cmap,
        norm=norm,
        extent=(-0.5, w - 0.5, h - 0.5, -0.5),
        zorder=0.5,
        interpolation="nearest",
    )
    if colorbar:
        ax.figure.colorbar(image, ax=ax, fraction=0.046, pad=0.03, label="V*(s)")


def draw_gridworld(ax, gridworld, values=None, policy=None, title=None, colorbar: bool = True):
    """The grid world of Fig. 3a: blocked cells, goal (+1) and penalty (-1) cells, values and
    policy arrows (``1`` up, ``2`` down, ``3`` left, ``4`` right, ``0`` a dot).

    ``values`` and ``policy`` are per state (``value_iteration``'s V and policy). Returns ``ax``.
    """
    grid = gridworld.grid
    cell_pt = _draw_board(ax, grid, fuel_letter=False)
    terminal = set(gridworld.goal_states) | set(gridworld.penalty_states)
    live = np.array([s not in terminal for s in range(gridworld.n_states)])
    if values is not None:
        values = np.asarray(values, np.float64)
        if values.shape != (gridworld.n_states,):
            raise ValueError(f"values must have shape ({gridworld.n_states},), got {values.shape}")
        shown = np.where(live, values, np.nan)
        lo, hi = np.nanmin(shown), np.nanmax(shown)
        norm = Normalize(lo, hi if hi > lo else lo + 1e-9)
        cmap = colormaps["Blues"]
        _value_image(ax, gridworld.values_on_grid(shown), cmap, norm, colorbar)
    if policy is not None:
        policy = np.asarray(policy)
        if policy.shape != (gridworld.n_states,):
            raise ValueError(f"policy must have shape ({gridworld.n_states},), got {policy.shape}")
    font = max(6.0, min(11.0, 0.2 * cell_pt))
    for s in range(gridworld.n_states):
        x, y = gridworld.cell_of(s)
        if not live[s]:
            goal = s in gridworld.goal_states
            ax.add_patch(
                Rectangle(
                    (x - 0.5, y - 0.5), 1, 1, zorder=1, color=GOAL_COLOR if goal else PENALTY_COLOR
                )
            )
            ax.text(
                x,
                y,
                "+1" if goal else "-1",
                ha="center",
                va="center",
                color="white",
                fontsize=1.6 * font,
                fontweight="bold",
                zorder=3,
            )
            continue
        ink = "black"
        if values is not None:
            ink = _ink(cmap(norm(values[s])))
        # With both, the value sits above the arrow; with one, it takes the whole cell.
        vy = y - 0.22 if policy is not None else y
        ay = y + 0.16 if values is not None else y
        if values is not None:
            ax.text(
                x,
                vy,
                _value_text(values[s]),
                ha="center",
                va="center",
                fontsize=font,
                color=ink,
                zorder=3,
            )
        if policy is not None:
            a = int(policy[s])
            if a == 0:
                ax.plot([x], [ay], "o", color=ink, markersize=0.15 * cell_pt, zorder=3)
            else:
                dx, dy = DELTAS[a] * 0.22
                ax.annotate(
                    "",
                    xy=(x + dx, ay + dy),
                    xytext=(x - dx, ay - dy),
                    arrowprops=dict(
                        arrowstyle="-|>", color=ink, lw=1.4, mutation_scale=0.35 * cell_pt
                    ),
                    zorder=3,
                )
    sx, sy = gridworld.cell_of(gridworld.start_state)
    ax.text(
        sx - 0.45,
        sy + 0.45,
        "start",
        ha="left",
        va="bottom",
        fontsize=0.8 * font,
        color="0.35",
        style="italic",
        zorder=3,
    )
    if title:
        ax.set_title(title)
    return ax


def draw_rendezvous_values(ax, rendezvous, V, fixed_agent_cell=None, title=None, colorbar=True):
    """Heat map of the 2-agent rendezvous value V over agent 1's cell, agent 0 held fixed.

    ``V``: per joint state (``value_iteration``'s V of ``rendezvous.table()``).
    ``fixed_agent_cell``: agent 0's (x, y) cell, default the top-left free corner. The meeting
    cell is outlined and marked R, agent 0 drawn as a circle. Returns ``ax``.
    """
    if rendezvous.n_agents != 2:
        raise ValueError(f"draw_rendezvous_values needs 2 agents, got {rendezvous.n_agents}")
    V = np.asarray(V, np.float64)
    if V.shape != (rendezvous.n_states,):
        raise ValueError(f"V must have shape ({rendezvous.n_states},), got {V.shape}")
    grid = rendezvous.grid
    cells = grid.free_cells
    if fixed_agent_cell is None:
        fixed_agent_cell = tuple(int(c) for c in cells[0])  # first free cell: top-left corner
    fx, fy = (int(c) for c in fixed_agent_cell)
    match = np.nonzero((cells[:, 0] == fx) & (cells[:, 1] == fy))[0]
    if match.size == 0:
        raise ValueError(f"fixed_agent_cell must be a free (x, y) cell, got {fixed_agent_cell!r}")
    c0, n_cells = int(match[0]), rendezvous.n_cells
    values = V[c0 + np.arange(n_cells) * n_cells]  # joint state c0 + c1 * C over every c1
    w, h = grid.width, grid.height
    on_grid = np.full((h, w), np.nan)
    on_grid[cells[:, 1], cells[:, 0]] = values
    cell_pt = _draw_board(ax, grid, fuel_letter=False)
    cmap = colormaps["viridis"]
    norm = Normalize(np.nanmin(values), max(np.nanmax(values), np.nanmin(values) + 1e-9))
    _value_image(ax, on_grid, cmap, norm, colorbar)
    font = max(6.0, min(11.0, 0.2 * cell_pt))
    for c in range(n_cells):
        x, y = cells[c]
        ax.text(
            x,
            y + 0.25,
            _value_text(values[c]),
            ha="center",
            va="center",
            fontsize=font,
            color=_ink(cmap(norm(values[c]))),
            zorder=3,
        )
    mx, my = cells[rendezvous.meeting_cell]
    ax.add_patch(
        Rectangle((mx - 0.46, my - 0.46), 0.92, 0.92, fill=False, ec="red", lw=2.2, zorder=3)
    )
    ax.text(
        mx,
        my - 0.12,
        "R",
        ha="center",
        va="center",
        color="red",
        fontsize=1.4 * font,
        fontweight="bold",
        zorder=3,
    )
    ax.add_patch(Circle((fx, fy - 0.1), 0.2, fc="white", ec="black", lw=1.2, zorder=4))
    ax.text(
        fx, fy - 0.1, "0", ha="center", va="center", fontsize=font, fontweight="bold", zorder=4.1
    )
    if title is None:
        title = f"V* over agent 1's cell, agent 0 at ({fx}, {fy})"
    if title:
        ax.set_title(title, fontsize=10)
    return ax


# ---------------------------------------------------------------------------- learning curves
def plot_learning_curve(
    ax,
    x,
    y_mean,
    y_lo=None,
    y_hi=None,
    optimum=None,
    label=None,
    color=None,
    optimum_label: str = "exact optimum",
    band_label: str | None = None,
    xlabel: str | None = None,
    ylabel: str | None = None,
    logx: bool = False,
    **line_kw,
):
    """A mean curve with its 95% band (``y_lo``..``y_hi``) and a dashed optimum line.

    ``optimum``: a number (horizontal line) or one value per x. The optimum's legend entry is
    added once per Axes even when several curves share it. Returns ``ax``.
    """
    x, y_mean = np.asarray(x, np.float64), np.asarray(y_mean, np.float64)
    if x.shape != y_mean.shape:
        raise ValueError(f"x and y_mean must have the same shape, got {x.shape} and {y_mean.shape}")
    (line,) = ax.plot(x, y_mean, label=label, color=color, **line_kw)
    if (y_lo is None) != (y_hi is None):
        raise ValueError("give y_lo and y_hi together, or neither")
    if y_lo is not None:
        ax.fill_between(x, y_lo, y_hi, color=line.get_color(), alpha=0.22, lw=0, label=band_label)
    if optimum is not None:
        seen = optimum_label in [a.get_label() for a in ax.get_lines()]
        opt_kw = dict(color="black", ls="--", lw=1.2, zorder=1.5)
        opt_kw["label"] = "_nolegend_" if seen else optimum_label
        if np.ndim(optimum) == 0:
            ax.axhline(float(optimum), **opt_kw)
        else:
            ax.plot(x, np.broadcast_to(np.asarray(optimum, np.float64), x.shape), **opt_kw)
    if logx:
        ax.set_xscale("log")
    if xlabel:
        ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel(ylabel)
    return ax


def plot_regret_histogram(ax, regrets: dict, bins: int = 40, xlabel: str | None = None):
    """Histograms of per-task regret (optimum minus the policy's exact value), one per named
    array of ``regrets``, on shared bins, with each mean as a dashed line. Returns ``ax``."""
    arrays = {name: np.asarray(r, np.float64).ravel() for name, r in regrets.items()}
    if not arrays or any(a.size == 0 for a in arrays.values()):
        raise ValueError("plot_regret_histogram needs a non-empty array per name")
    top = max(float(a.max()) for a in arrays.values())
    low = min(0.0, min(float(a.min()) for a in arrays.values()))
    edges = np.linspace(low, top if top > low else low + 1.0, bins + 1)
    for k, (name, a) in enumerate(arrays.items()):
        color = f"C{k}"
        ax.hist(a, bins=edges, alpha=0.55, color=color, label=f"{name} (mean {a.mean():.4f})")
        ax.axvline(a.mean(), color=color, ls="--", lw=1)
    ax.set(xlabel=xlabel or "regret per task (exact optimum - exact value)", ylabel="tasks")
    ax.set_yscale("log")
    ax.legend()
    return ax


def plot_trials(ax, record: dict, labels=None, marks: dict | None = None):
    """Every trial of a tuning record (``study.tuning``), best first: its mean score as a bar
    (the chosen trial in green), each tuning seed's score as a point, and ``marks`` (a dict
    label -> settings, e.g. a former hand-set choice) written inside the bars of those
    trials. ``labels(settings) -> str`` names the trials on the x-axis (default
    ``tuning.trial_label``). Returns ``ax``."""
    record = check_record(record)
    marks = to_jsonable(marks or {})
    labels = labels or trial_label
    trials = sorted(record["trials"], key=lambda t: -t["score"])
    x = np.arange(len(trials))
    colors = ["tab:green" if t["settings"] == record["chosen"] else "0.75" for t in trials]
    ax.bar(x, [t["score"] for t in trials], color=colors, width=0.75, zorder=1)
    for i, trial in enumerate(trials):
        ax.scatter([i] * len(trial["scores"]), trial["scores"], color="k", s=10, zorder=3)
    for name, settings in marks.items():
        for i, trial in enumerate(trials):
            if trial["settings"] == settings:
                # Inside the bar, from its foot up: clear of the title whatever the scores.
                ax.text(
                    i,
                    0.03,
                    name,
                    transform=ax.get_xaxis_transform(),
                    ha="center",
                    va="bottom",
                    fontsize=7,
                    color="tab:red",
                    rotation=90,
                )
    ax.set_xticks(x, [labels(t["settings"]) for t in trials], rotation=75, ha="right", fontsize=7)
    ax.set_ylabel(textwrap.fill(record["metric"], 40), fontsize=8)
    ax.set_title(
        f"{record['claim']}: {len(trials)} trials on tuning seeds {record['tuning_seeds']} "
        f"(chosen in green; dots: seeds)",
        fontsize=9,
    )
    return ax
