"""Batched multi-agent delivery by drone (paper Section 4, STUDY.md "Delivery by drone").

Description
    ``n_agents`` drones fly on a grid with blocked cells (no-fly zones) and fuel stations. Each
    drone has its own packet to pick up and a delivery point to bring it to. Drones do not
    interact (no collisions), so rewards add up. ``DeliveryEnv`` holds ``batch_size``
    independent episodes x ``n_agents`` drones in numpy arrays; one ``step`` advances all of them
    with no Python loop over agents or episodes.

Actions (per drone, 4.1.2)
    ``0`` do nothing, ``1`` up, ``2`` down, ``3`` left, ``4`` right. While a drone has not
    delivered and has fuel, only the four moves are allowed; otherwise only do-nothing.
    ``action_mask()`` gives the allowed set as a (B, n, 5) bool array; a step with a forbidden
    action raises ValueError. A move goes the intended way with probability ``p_act`` and to each
    perpendicular direction with ``(1 - p_act) / 2``; into a wall or a blocked cell it stays.

Observations (eq. 16)
    ``state()`` is (B, n, 7) int64: ``x, y, f, px, py, dx, dy`` per drone, with ``px = py = -1``
    once the packet is picked up and ``dx = dy = -1`` once delivered. ``dronelib.env.encoders``
    turns it into the raw float vector or the one-hot encoding used by networks.

Dynamics (4.1.3)
    Fuel drops by 1 only when the drone changes cell. On a fuel station fuel becomes ``F_max``.
    At ``f = 0`` (off a station) the drone is stuck for good. Reaching the packet picks it up;
    reaching the delivery point with the packet delivers it, and the drone stays there.

Rewards (eq. 19), summed over drones; each term is also reported per drone in ``info``
    ``r_deliver = +1.0`` per delivery, ``r_pick = +0.1`` per pick-up, ``r_refuel = +0.05`` per
    arrival at a station that raises the fuel (after the move's cost), ``r_move = -0.04`` per move
    action (a move into a wall counts; do-nothing does not).

Episode end
    A drone is done when it has delivered or is out of fuel. The episode is *terminated* when
    every drone is done, *truncated* at the horizon ``T`` otherwise.

Starting state
    Drones, packets and delivery points on distinct free cells drawn from a seeded
    ``numpy.random.Generator`` (fuel stations count as free), every drone at ``F_max``; or given
    explicitly to ``reset``. With ``shared_cells`` (a cell fits several drones, as in the paper)
    each cell is drawn uniformly from the free cells on its own, so drones, packets and delivery
    points of different drones may share cells; only each drone's own start, packet and delivery
    point stay three different cells. Cells given to ``reset`` need three different cells per
    drone without ``shared_cells``; with it only a packet apart from its delivery point (a start
    on the drone's own packet picks it up only on arriving there after a step).

Continuous operation
    ``assign_tasks`` hands idle drones (delivered, fuel left: ``idle()``) a new packet and
    delivery point mid-episode; the drone flies on from where it stands with the fuel it has.
    Termination is unchanged (every drone done), so a dispatcher simply keeps stepping
    (``dronelib.assign.dispatch``).

Arguments (``DeliveryConfig``)
    ``map`` (GridMap, template name or text), ``n_agents``, ``f_max`` (default ``max(W, H)``:
    10 on 10x10, 5 on 5x5), ``horizon`` (default ``10 * max(W, H)``: 100 on 10x10, 50 on 5x5),
    ``p_act = 0.8``, ``gamma = 0.99``, the four reward weights, and two switches for the
    curriculum: ``fuel_limit = False`` (moves burn no fuel) and ``start_carrying = True`` (the
    packet starts picked up, so the task is to navigate to the delivery point); and
    ``shared_cells = False``: True lets drones, packets and delivery points share cells, so any
    number of drones fits a map with 3 free cells (off, the map needs ``3 * n_agents``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from dronelib.common.checks import (
    check_bool,
    check_finite,
    check_gamma,
    check_indices,
    check_int,
)
from dronelib.env.maps import GridMap, as_map
from dronelib.env.moves import N_ACTIONS, NOOP, OUTCOMES, check_p_act

REWARD_TERMS = ("deliver", "pick", "refuel", "move")


@dataclass(frozen=True)
class DeliveryConfig:
    """Every constant of the delivery problem; defaults follow STUDY.md."""

    map: GridMap | str = "delivery_10x10"
    """GridMap, template name (see ``dronelib.env.maps.TEMPLATES``) or ASCII map text."""
    n_agents: int = 1
    """Number of drones, each with its own packet."""
    f_max: int | None = None
    """Fuel capacity F_max; None: max(width, height) (10 on 10x10, 5 on 5x5)."""
    horizon: int | None = None
    """Horizon T (steps); None: 10 * max(width, height) (100 on 10x10, 50 on 5x5)."""
    p_act: float = 0.8
    """Probability that a move goes the intended way."""
    gamma: float = 0.99
    """Discount factor of returns and exact values."""
    r_deliver: float = 1.0
    """R_d, per delivery."""
    r_pick: float = 0.1
    """R_p, per pick-up."""
    r_refuel: float = 0.05
    """R_f, per refuel that raises fuel."""
    r_move: float = -0.04
    """R_m, per move action."""
    fuel_limit: bool = True
    """False: moves burn no fuel (curriculum level 2); fuel stays at F_max."""
    start_carrying: bool = False
    """True: every drone starts with its packet picked up (curriculum level 1: navigate to a
    cell, the delivery point)."""
    shared_cells: bool = False
    """True: drones, packets and delivery points may share cells (a cell fits several drones);
    each drone's own start, packet and delivery point stay three different cells. False: all
    3 * n_agents cells of an episode are distinct, so the map needs that many free cells."""
    grid: GridMap = field(init=False, repr=False, compare=False)
    _given: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        # f_max / horizon as given (None = map default), so that with_(map=...) re-derives them.
        object.__setattr__(self, "_given", (self.f_max, self.horizon))
        grid = as_map(self.map)
        object.__setattr__(self, "grid", grid)
        check_int("n_agents", self.n_agents, 1)
        side = max(grid.width, grid.height)
        f_max = side if self.f_max is None else check_int("f_max", self.f_max, 1)
        horizon = 10 * side if self.horizon is None else check_int("horizon", self.horizon, 1)
        object.__setattr__(self, "f_max", f_max)
        object.__setattr__(self, "horizon", horizon)
        object.__setattr__(self, "p_act", check_p_act(self.p_act))
        object.__setattr__(self, "gamma", check_gamma(self.gamma))
        for term in REWARD_TERMS:
            name = f"r_{term}"
            object.__setattr__(self, name, check_finite(name, getattr(self, name)))
        check_bool("fuel_limit", self.fuel_limit)
        check_bool("start_carrying", self.start_carrying)
        check_bool("shared_cells", self.shared_cells)
        if self.shared_cells:
            if grid.n_free < 3:
                raise ValueError(
                    f"shared_cells=True still needs 3 free cells (each drone's start, packet "
                    f"and delivery point differ) but the map has {grid.n_free}"
                )
        elif grid.n_free < 3 * self.n_agents:
            raise ValueError(
                f"n_agents={self.n_agents} needs {3 * self.n_agents} distinct free cells (a "
                f"start, a packet and a delivery point each) but the map has {grid.n_free}; "
                "pass shared_cells=True to let drones, packets and delivery points share cells"
            )

    def with_(self, **changes) -> DeliveryConfig:
        """A copy with some fields changed. An unchanged map keeps its spec and its parsed grid:
        a template name stays a name, so the copy equals (and hashes as) the config built from
        it, and caches keyed by configs find it."""
        if "map" in changes:
            changes.setdefault("f_max", self._given[0])
            changes.setdefault("horizon", self._given[1])
            return replace(self, **changes)
        copy = replace(self, **changes)
        object.__setattr__(copy, "grid", self.grid)  # the same map: keep its cached tables
        return copy


class DeliveryEnv:
    """B independent delivery episodes x n drones, stepped together (see the module docstring).

    Cells are held as flat indices ``y * width + x``; packets and delivery points as the task
    (replaced only by ``assign_tasks``) plus ``picked`` / ``delivered`` flags, from which
    ``state()`` builds the -1 sentinels of eq. 16.
    """

    def __init__(self, config: DeliveryConfig | None = None, batch_size: int = 1, seed=None):
        self.config = config if config is not None else DeliveryConfig()
        self.batch_size = check_int("batch_size", batch_size, 1)
        grid = self.config.grid
        self.grid = grid
        self.n_agents = self.config.n_agents
        self._next_cell = grid.next_cell
        # (cell, intended action, outcome slot) -> the cell reached, flat: one gather per step
        # instead of the realized action and then the next cell.
        self._move_cell = grid.next_cell[:, OUTCOMES].reshape(-1)
        self._station = grid.fuel.reshape(-1)
        self._free_flat = grid.free_cells[:, 1] * grid.width + grid.free_cells[:, 0]
        self.rng = np.random.default_rng(seed)
        shape = (self.batch_size, self.n_agents)
        self.cell = np.zeros(shape, np.int64)
        self.fuel = np.zeros(shape, np.int64)
        self.task_packet = np.zeros(shape, np.int64)
        self.task_dest = np.zeros(shape, np.int64)
        self.picked = np.zeros(shape, bool)
        self.delivered = np.zeros(shape, bool)
        self.t = np.zeros(self.batch_size, np.int64)
        self.reset()

    # ----------------------------------------------------------------------------- reset
    def reset(
        self, seed=None, mask=None, starts=None, packets=None, destinations=None, observe=True
    ):
        """Start new episodes; returns ``state()`` (None with ``observe=False``, which saves
        building it when only a few episodes restart).

        ``seed`` reseeds the generator. ``mask`` (B,) bool restarts only those episodes (the rest
        keep going). ``starts``, ``packets``, ``destinations``: explicit (x, y) cells, shape
        (n, 2) for every restarted episode or (k, n, 2) for the k restarted episodes in order;
        all three or none.
        """
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        if mask is None:
            rows, k = slice(None), self.batch_size
        else:
            mask = np.asarray(mask, bool)
            if mask.shape != (self.batch_size,):
                raise ValueError(f"mask must have shape ({self.batch_size},), got {mask.shape}")
            rows = np.flatnonzero(mask)  # integer rows: far cheaper to assign than a bool mask
            k = rows.size
        if k == 0:
            return self.state() if observe else None
        given = [x is not None for x in (starts, packets, destinations)]
        if any(given) and not all(given):
            raise ValueError("give starts, packets and destinations together, or none of them")
        if all(given):
            start = self._explicit_cells("starts", starts, k)
            packet = self._explicit_cells("packets", packets, k)
            dest = self._explicit_cells("destinations", destinations, k)
            if np.any(packet == dest):
                raise ValueError("packets and destinations: a packet needs its own delivery point")
            # With shared cells any drone may be handed any packet (an assignment), so a start
            # may lie on the drone's own packet or delivery point: neither counts until the drone
            # arrives there after a step (a move into a wall included), as in the exact model.
            if not self.config.shared_cells and (np.any(start == packet) or np.any(start == dest)):
                raise ValueError(
                    "starts, packets and destinations: each drone needs three different cells "
                    "(with shared_cells=True a start may lie on its packet or delivery point)"
                )
        else:
            start, packet, dest = self._random_cells(k)
        self.cell[rows] = start
        self.task_packet[rows] = packet
        self.task_dest[rows] = dest
        self.fuel[rows] = self.config.f_max
        self.picked[rows] = self.config.start_carrying
        self.delivered[rows] = False
        self.t[rows] = 0
        return self.state() if observe else None

    def _random_cells(self, k: int):
        if self.config.shared_cells:
            return self._shared_random_cells(k)
        # 3n distinct free cells per episode, drawn column by column: each column uniform over
        # the cells its row has not used yet (redraw on a clash), i.e. sampling without
        # replacement, vectorized over episodes (much cheaper than a per-row permutation).
        n, m = self.n_agents, self._free_flat.size
        idx = np.empty((k, 3 * n), np.int64)
        for j in range(3 * n):
            col = self.rng.integers(0, m, size=k)
            clash = (idx[:, :j] == col[:, None]).any(axis=1)
            while clash.any():
                col[clash] = self.rng.integers(0, m, size=int(clash.sum()))
                clash = (idx[:, :j] == col[:, None]).any(axis=1)
            idx[:, j] = col
        cells = self._free_flat[idx]
        return cells[:, :n], cells[:, n : 2 * n], cells[:, 2 * n :]

    def _shared_random_cells(self, k: int):
        # Each drone on its own: a start uniform over the m free cells, a packet uniform over
        # the other m - 1, a delivery point uniform over the remaining m - 2 (drawn as an index
        # among fewer cells, then shifted past the ones taken), independently across drones and
        # episodes, so cells of different drones may coincide.
        shape, m = (k, self.n_agents), self._free_flat.size
        start = self.rng.integers(0, m, size=shape)
        packet = self.rng.integers(0, m - 1, size=shape)
        packet += packet >= start
        dest = self.rng.integers(0, m - 2, size=shape)
        low, high = np.minimum(start, packet), np.maximum(start, packet)
        dest += dest >= low
        dest += dest >= high
        return self._free_flat[start], self._free_flat[packet], self._free_flat[dest]

    def _explicit_cells(self, name: str, value, k: int) -> np.ndarray:
        xy = np.asarray(value)
        n = self.n_agents
        if xy.shape == (n, 2):
            xy = np.broadcast_to(xy, (k, n, 2))
        if xy.shape != (k, n, 2) or not np.issubdtype(xy.dtype, np.integer):
            raise ValueError(
                f"{name} must be integer (x, y) cells of shape ({n}, 2) or "
                f"({k}, {n}, 2), got shape {xy.shape} dtype {xy.dtype}"
            )
        x, y = xy[..., 0], xy[..., 1]
        g = self.grid
        bad = (x < 0) | (x >= g.width) | (y < 0) | (y >= g.height)
        if not bad.any():
            bad = g.blocked[y, x]
        if bad.any():
            b, i = map(int, np.argwhere(bad)[0])
            raise ValueError(
                f"{name}[{b}, {i}] = ({x[b, i]}, {y[b, i]}) is not a free cell of "
                f"the {g.width}x{g.height} map"
            )
        return (y * g.width + x).astype(np.int64)

    # ------------------------------------------------------------------------------ step
    def active(self) -> np.ndarray:
        """(B, n) bool: drones that may still move (not delivered, fuel left)."""
        return ~self.delivered & (self.fuel > 0)

    def idle(self) -> np.ndarray:
        """(B, n) bool: drones that have delivered and have fuel left, free for a new task
        (``assign_tasks``)."""
        return self.delivered & (self.fuel > 0)

    def assign_tasks(self, episodes, agents, packets, destinations) -> None:
        """Give idle drones new tasks mid-episode (continuous operation).

        Drone ``agents[k]`` of episode ``episodes[k]`` is to pick up a packet at flat cell
        ``packets[k]`` and bring it to ``destinations[k]``; all four are 1-D integer arrays of
        one length K. Each named drone must be idle (``idle()``: delivered, fuel > 0), appear
        once, and stand off its new packet's cell; packet and delivery point are different free
        cells. The drone's task is replaced and it is back to collecting (``picked`` and
        ``delivered`` False, also with ``start_carrying``); its cell, fuel and the episode's
        ``t`` stay as they are. A bad argument raises ValueError naming it (or the first
        offending drone) and changes nothing.
        """
        names = ("episodes", "agents", "packets", "destinations")
        arrays = []
        for name, value in zip(names, (episodes, agents, packets, destinations), strict=True):
            arr = np.asarray(value)
            if arr.ndim != 1 or (arr.size and not np.issubdtype(arr.dtype, np.integer)):
                raise ValueError(
                    f"{name} must be a 1-D integer array, got shape {arr.shape} dtype {arr.dtype}"
                )
            arrays.append(arr.astype(np.int64))
        lengths = {name: arr.size for name, arr in zip(names, arrays, strict=True)}
        if len(set(lengths.values())) != 1:
            raise ValueError(
                f"episodes, agents, packets and destinations differ in length: {lengths}"
            )
        if arrays[0].size == 0:
            return
        ep = check_indices(arrays[0], self.batch_size, "episodes")
        ag = check_indices(arrays[1], self.n_agents, "agents")
        packet = self.grid.check_flat("packets", arrays[2])
        dest = self.grid.check_flat("destinations", arrays[3])
        same = np.flatnonzero(packet == dest)
        if same.size:
            k = int(same[0])
            raise ValueError(
                f"packets[{k}] = destinations[{k}] = {packet[k]}: a packet and its delivery point "
                "must be different cells"
            )
        key = ep * self.n_agents + ag
        _, first, counts = np.unique(key, return_index=True, return_counts=True)
        if (counts > 1).any():
            k = int(first[np.argmax(counts > 1)])
            raise ValueError(
                f"drone {ag[k]} of episode {ep[k]} is named more than once (episodes, agents): "
                "one new task per drone and call"
            )
        idle = self.idle()[ep, ag]
        if not idle.all():
            k = int(np.argmin(idle))
            b, i = ep[k], ag[k]
            why = (
                "has not delivered its packet yet" if not self.delivered[b, i] else "is out of fuel"
            )
            raise ValueError(
                f"episodes[{k}], agents[{k}]: drone {i} of episode {b} {why}; only idle drones "
                "(idle(): delivered, fuel > 0) take a new task"
            )
        on = np.flatnonzero(packet == self.cell[ep, ag])
        if on.size:
            k = int(on[0])
            raise ValueError(
                f"packets[{k}] = {packet[k]} is the cell drone {ag[k]} of episode {ep[k]} stands "
                "on: a new packet must be on another cell (a pick-up happens on arrival)"
            )
        self.task_packet[ep, ag] = packet
        self.task_dest[ep, ag] = dest
        self.picked[ep, ag] = False
        self.delivered[ep, ag] = False

    def action_mask(self) -> np.ndarray:
        """(B, n, 5) bool: allowed actions per 4.1.2 (moves while active, else do-nothing)."""
        active = self.active()[..., None]
        mask = np.empty((self.batch_size, self.n_agents, N_ACTIONS), bool)
        mask[..., NOOP : NOOP + 1] = ~active
        mask[..., 1:] = active
        return mask

    def step(self, actions, draws=None):
        """Advance every episode one step.

        ``actions``: (B, n) ints allowed by ``action_mask()``. ``draws``: optional (B, n) uniforms
        in [0, 1) deciding the drift (drawn from the env's generator when None).
        Returns ``reward`` (B,), ``terminated`` (B,), ``truncated`` (B,), ``info`` with the
        per-drone terms ``reward_deliver``, ``reward_pick``, ``reward_refuel``, ``reward_move``
        (B, n) and ``agent_done`` (B, n).
        """
        cfg = self.config
        actions = np.asarray(actions)
        shape = (self.batch_size, self.n_agents)
        if actions.shape != shape or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(
                f"actions must be integers of shape {shape}, got shape "
                f"{actions.shape} dtype {actions.dtype}"
            )
        active = self.active()
        allowed = np.where(active, (actions >= 1) & (actions <= 4), actions == NOOP)
        if not allowed.all():
            b, i = map(int, np.argwhere(~allowed)[0])
            legal = "1-4 (up, down, left, right)" if active[b, i] else "0 (do nothing)"
            raise ValueError(
                f"actions[{b}, {i}] = {actions[b, i]} is not allowed: drone {i} of "
                f"episode {b} may only take {legal} (see action_mask())"
            )
        if draws is None:
            draws = self.rng.random(shape)
        elif np.shape(draws) != shape:
            raise ValueError(f"draws must have shape {shape}, got {np.shape(draws)}")
        # The outcome slot as in moves.realized_action (intended, first or second drift).
        index = self.cell * (3 * N_ACTIONS) + 3 * actions
        index += draws >= cfg.p_act
        index += draws >= cfg.p_act + (1.0 - cfg.p_act) / 2.0
        new = self._move_cell.take(index)
        fuel = self.fuel - (new != self.cell) if cfg.fuel_limit else self.fuel.copy()
        at_station = self._station.take(new)
        refuel = at_station & (fuel < cfg.f_max)
        np.putmask(fuel, at_station, cfg.f_max)
        pick = ~self.picked & (new == self.task_packet)
        deliver = self.picked & ~self.delivered & (new == self.task_dest)
        self.cell, self.fuel = new, fuel
        self.picked |= pick
        self.delivered |= deliver

        terms = {
            "reward_deliver": cfg.r_deliver * deliver,
            "reward_pick": cfg.r_pick * pick,
            "reward_refuel": cfg.r_refuel * refuel,
            "reward_move": cfg.r_move * (actions != NOOP),
        }
        reward = sum(terms.values()).sum(axis=1)
        agent_done = ~self.active()
        terminated = agent_done.all(axis=1)
        self.t += 1
        # Truncation only where the episode did not also terminate on this step.
        truncated = (self.t >= cfg.horizon) & ~terminated
        info = dict(terms, agent_done=agent_done)
        return reward, terminated, truncated, info

    # -------------------------------------------------------------------------- views
    @property
    def horizon(self) -> int:
        """T, the step at which an episode is truncated."""
        return self.config.horizon

    @property
    def gamma(self) -> float:
        """The discount of returns and exact values."""
        return self.config.gamma

    def outcome(self) -> dict:
        """What a rollout keeps of each episode's end: ``delivered`` and ``picked`` (B, n)."""
        return {"delivered": self.delivered, "picked": self.picked}

    def xy(self, flat: np.ndarray) -> np.ndarray:
        """(..., 2) (x, y) cells of flat indices."""
        y, x = np.divmod(flat, self.grid.width)
        return np.stack([x, y], axis=-1)

    def state(self) -> np.ndarray:
        """(B, n, 7) int64 state of eq. 16: x, y, f, px, py, dx, dy (-1 once picked/delivered)."""
        out = np.empty((self.batch_size, self.n_agents, 7), np.int64)
        out[..., 0:2] = self.xy(self.cell)
        out[..., 2] = self.fuel
        out[..., 3:5] = np.where(self.picked[..., None], -1, self.xy(self.task_packet))
        out[..., 5:7] = np.where(self.delivered[..., None], -1, self.xy(self.task_dest))
        return out

    def done(self) -> np.ndarray:
        """(B,) bool: every drone of the episode is done (the episode has terminated)."""
        return ~self.active().any(axis=1)

    def get_state(self) -> dict:
        """A copy of the full mutable state (for snapshots, checkpoints and tests)."""
        names = ("cell", "fuel", "task_packet", "task_dest", "picked", "delivered", "t")
        out = {k: getattr(self, k).copy() for k in names}
        out["rng"] = self.rng.bit_generator.state
        return out

    def set_state(self, saved: dict) -> None:
        """Restore a ``get_state()`` copy."""
        for k, v in saved.items():
            if k == "rng":
                self.rng.bit_generator.state = v
            else:
                setattr(self, k, np.array(v, copy=True))


def single_drone_tasks(config: DeliveryConfig, n: int, seed) -> tuple[np.ndarray, ...]:
    """``n`` one-drone tasks as ``DeliveryEnv(config with one drone, n, seed)`` draws them:
    (starts, packets, destinations), each (n,) flat cells (``y * width + x``)."""
    env = DeliveryEnv(config.with_(n_agents=1), n, seed)
    return env.cell[:, 0].copy(), env.task_packet[:, 0].copy(), env.task_dest[:, 0].copy()
