"""A plain-text picture of a delivery episode (Gymnasium's ``ansi`` render mode).

One character per cell up to 10 drones: ``#`` blocked, ``F`` fuel station, ``.`` free; drone
``i`` is the digit ``i``, its packet the lowercase letter ``"abcdeghijk"[i]`` and its
delivery point the uppercase one (no ``f``: it would read as a fuel station); ``*`` marks a
cell with several drones. With more than 10 drones every cell is 3 characters wide, cells
separated by a space (``12`` drone 12, ``p12`` its packet, ``d12`` its delivery point,
``**`` several drones). Drones cover packets, packets cover delivery points, which cover the
map; the legend below the map gives every drone's full status.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from dronelib.env.delivery import DeliveryEnv

DRONE_LETTERS = "abcdeghijk"
"""Packet letters of drones 0-9 (no ``f``: it would read as a fuel station)."""


def episode_view(env: DeliveryEnv, episode: int) -> dict:
    if not 0 <= episode < env.batch_size:
        raise ValueError(f"episode must be in 0..{env.batch_size - 1}, got {episode!r}")
    b = episode
    return {
        "cell": env.xy(env.cell[b]),
        "fuel": env.fuel[b],
        "packet": env.xy(env.task_packet[b]),
        "dest": env.xy(env.task_dest[b]),
        "picked": env.picked[b],
        "delivered": env.delivered[b],
        "t": int(env.t[b]),
    }


def drone_status(picked: bool, delivered: bool, fuel: int) -> str:
    if delivered:
        return "delivered"
    if fuel <= 0:
        return "out of fuel (stuck)" + (", carrying" if picked else "")
    return "carrying" if picked else "to pick up"


def text_delivery(env: DeliveryEnv, episode: int = 0) -> str:
    """Plain-text picture of one episode: a header, the map, and one legend line per drone.

    Symbols are in the module docstring. Returns the text (no trailing newline).
    """
    v = episode_view(env, episode)
    grid, n = env.grid, env.n_agents
    wide = n > len(DRONE_LETTERS)
    base = np.full((grid.height, grid.width), ".", dtype=object)
    base[grid.blocked] = "#"
    base[grid.fuel] = "F"
    if wide:
        lookup = {".": " . ", "#": "###", "F": " F "}
        base = np.vectorize(lookup.get, otypes=[object])(base)

    def tag(kind: str, i: int) -> str:
        if wide:
            return {"drone": f"{i:^3}", "packet": f"p{i:<2}", "dest": f"d{i:<2}"}[kind]
        return {"drone": str(i), "packet": DRONE_LETTERS[i], "dest": DRONE_LETTERS[i].upper()}[kind]

    cells = base.copy()
    # Painted lowest priority first: delivery points, then packets, then drones.
    for i in range(n):
        if not v["delivered"][i]:
            x, y = v["dest"][i]
            cells[y, x] = tag("dest", i)
    for i in range(n):
        if not v["picked"][i]:
            x, y = v["packet"][i]
            cells[y, x] = tag("packet", i)
    count = defaultdict(int)
    for i in range(n):
        x, y = v["cell"][i]
        count[x, y] += 1
        cells[y, x] = tag("drone", i) if count[x, y] == 1 else (" **" if wide else "*")
    rows = [(" " if wide else "").join(r) for r in cells]

    horizon, f_max = env.config.horizon, env.config.f_max
    head = (
        f"t = {v['t']}/{horizon}  picked {int(v['picked'].sum())}/{n}  "
        f"delivered {int(v['delivered'].sum())}/{n}  (episode {episode})"
    )
    iw, fw = len(str(n - 1)), len(str(f_max))  # aligned columns
    legend = []
    for i in range(n):
        x, y = v["cell"][i]
        px, py = v["packet"][i]
        dx, dy = v["dest"][i]
        fuel = int(v["fuel"][i])
        p_sym, d_sym = tag("packet", i).strip(), tag("dest", i).strip()
        status = drone_status(bool(v["picked"][i]), bool(v["delivered"][i]), fuel)
        legend.append(
            f"drone {i:>{iw}} at ({x}, {y})  fuel {fuel:>{fw}}/{f_max}  "
            f"packet {p_sym} ({px}, {py}) -> delivery {d_sym} ({dx}, {dy})  {status}  t = {v['t']}"
        )
    return "\n".join([head, *rows, *legend])
