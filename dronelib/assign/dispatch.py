"""Continuous operation: packets keep arriving and a dispatcher hands them to idle drones.

The simulator
    ``simulate`` runs ONE batch of B independent episodes (one per seed stream) of
    ``DeliveryEnv`` for a fixed number of steps, with ``shared_cells`` switched on (a cell fits
    several drones). Drones start idle (no task) on their random start cells with full fuel.
    Each step, in this order: packets arrive in every episode by a Poisson process (``rate``
    packets per step), each at a uniformly random free cell with its own delivery point, drawn
    uniformly among the other free cells; every ``every`` steps (from step 0) the dispatcher
    assigns waiting packets to idle drones (``DeliveryEnv.assign_tasks``); the drones act under
    ``policy`` and the env steps. Waiting packets queue (oldest first) until a drone takes them;
    a drone that delivers is idle where it stands; a drone out of fuel off a station is lost
    (stuck for good, with its packet). The env's own termination and truncation flags are
    ignored: the simulation just keeps stepping.

Dispatchers
    A dispatcher is a callable ``dispatch(idle_cells, idle_fuel, packet_cells, dest_cells,
    tables) -> (drone_idx, packet_idx)`` called once per episode at each dispatch event where
    that episode has idle drones and waiting packets: ``idle_cells``, ``idle_fuel`` (k,) of the
    idle drones, ``packet_cells``, ``dest_cells`` (m,) of the waiting packets (oldest first),
    ``tables`` an ``ExactTables`` (``tables.config`` is the problem). It returns two equal-length
    integer arrays: idle drone ``drone_idx[j]`` takes waiting packet ``packet_idx[j]``, each
    drone and packet at most once, and never a packet on the cell its drone stands on (the env
    picks up only on arrival). ``greedy_nearest`` pairs by Manhattan distance; ``hungarian_exact``
    maximizes the total exact value of the new tasks; ``GADispatcher`` searches the same with
    the paper's GA; ``QDispatcher`` runs Hungarian on a network's own Q estimates.

Exact values and the stationary exact policy
    A new task starts from the drone's current cell and fuel (not full fuel), so its exact value
    is ``SingleDroneModel.optimal(packets, dests).values[k, 0, fuel, cell]``: the optimal
    expected discounted return over a whole horizon T from there. ``ExactTables`` solves each
    distinct (packet, delivery point) task on demand and caches its t = 0 values and policy.
    ``ExactPolicy`` flies the t = 0 policy (T steps to go) at every step, a stationary
    behaviour: in continuous operation the env's t runs past the horizon, and each task is
    fresh when it is handed out. (``dronelib.solve.table_policy.TablePolicy`` does not fit here:
    it solves the tasks it is built with and refuses others, and indexes its time-dependent
    table by the env's t, which here would soon select the last step's, myopic, policy.)

    The single-task optimum puts no value on the fuel a drone has left once it has delivered,
    so with a tight ``F_max`` drones often deliver on their last unit, or set out on a task with
    too little, and are lost: on delivery_5x5 (``F_max = 5``, 4 drones, 0.05 packets a step)
    ``greedy_nearest`` loses about half to three quarters of the drones within 100 steps,
    ``hungarian_exact`` (which declines tasks worth <= 0) a third to a half, and both most of
    them by 200 steps. A fleet that lasts needs a fuel-aware value (not here).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from dronelib.assign.baselines import greedy_nearest_pairs
from dronelib.assign.ga import GAConfig, evolve_on_values
from dronelib.common.checks import check_bool, check_float, check_indices, check_int
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import drone_states
from dronelib.env.moves import NOOP
from dronelib.learn.policy import QPolicy
from dronelib.solve.exact import best_pairs
from dronelib.solve.single_drone import SingleDroneModel

WAITING, IN_FLIGHT, DELIVERED = 0, 1, 2
"""Status codes of a packet in ``DispatchResult.packet_status``."""

SOLVE_CHUNK = 128
"""Tasks solved per ``SingleDroneModel.optimal`` call (bounds its (K, T, ...) policy array)."""


class ExactTables:
    """Exact optimal values and policy at t = 0 of single-drone tasks, solved on demand and
    cached per distinct (packet, delivery point) task of one config."""

    def __init__(self, config: DeliveryConfig):
        self.config = config
        self.model = SingleDroneModel.of(config)
        n_cells, f1 = config.grid.n_cells, config.f_max + 1
        self._row = np.full(n_cells * n_cells, -1, np.int64)
        self.values = np.zeros((0, 2, f1, n_cells))
        """(K, phase, fuel, cell) optimal values at t = 0 of the K tasks solved so far."""
        self.policy = np.zeros((0, 2, f1, n_cells), np.int8)
        """(K, phase, fuel, cell) optimal actions at t = 0 of the K tasks solved so far."""

    @property
    def n_solved(self) -> int:
        """Distinct tasks solved so far."""
        return len(self.values)

    def rows(self, packets, destinations) -> np.ndarray:
        """Row of each task (flat cells, any shape) in ``values`` / ``policy``, solving the
        ones not seen yet."""
        packets = np.asarray(packets, np.int64)
        dests = np.asarray(destinations, np.int64)
        keys = packets * self.config.grid.n_cells + dests
        new = np.unique(keys[self._row[keys] < 0])
        for lo in range(0, new.size, SOLVE_CHUNK):
            chunk = new[lo : lo + SOLVE_CHUNK]
            p, d = np.divmod(chunk, self.config.grid.n_cells)
            sol = self.model.optimal(p, d, with_policy=True)
            self._row[chunk] = self.n_solved + np.arange(chunk.size)
            self.values = np.concatenate([self.values, sol.values])
            self.policy = np.concatenate([self.policy, sol.policy[:, 0]])
        return self._row[keys]

    def task_values(self, cells, fuel, packets, destinations) -> np.ndarray:
        """(k, m) exact value of drone i (flat ``cells[i]``, ``fuel[i]`` left) setting out on
        task j (``packets[j]`` to ``destinations[j]``), solving the tasks not seen yet."""
        cells, fuel = np.asarray(cells, np.int64), np.asarray(fuel, np.int64)
        rows = self.rows(packets, destinations)
        return self.values[rows[None, :], 0, fuel[:, None], cells[:, None]]


class ExactPolicy:
    """The exact optimal single-drone policy at t = 0 for whatever tasks the env holds
    (stationary: the same table at every step; module docstring)."""

    def __init__(self, tables: ExactTables):
        self.tables = tables

    def act(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) actions: the t = 0 optimal move of active drones, do-nothing otherwise."""
        active = env.active()
        out = np.full(active.shape, NOOP, np.int64)
        if active.any():
            rows = self.tables.rows(env.task_packet[active], env.task_dest[active])
            phase = env.picked[active].astype(np.int64)
            out[active] = self.tables.policy[rows, phase, env.fuel[active], env.cell[active]]
        return out


def greedy_nearest(idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
    """Greedy nearest (``assign.baselines.greedy_nearest_pairs``) by Manhattan distance: the
    closest (idle drone, waiting packet) first (ties: lower drone, then older packet), never a
    packet on the drone's own cell, until drones or packets run out. Fuel and blocked cells
    are ignored: a cheap heuristic."""
    grid = tables.config.grid
    return greedy_nearest_pairs(grid, idle_cells, packet_cells, "manhattan", own_cell=False)


def hungarian_exact(idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
    """The pairing maximizing the total exact value of the new tasks (each from the drone's cell
    and current fuel), by the Hungarian method (``solve.exact.best_pairs``); a drone may also
    stay idle (value 0), so no task worth <= 0 (e.g. out of reach on the fuel left) is handed
    out."""
    values = tables.task_values(idle_cells, idle_fuel, packet_cells, dest_cells)
    return best_pairs(values, _not_own_cell(idle_cells, packet_cells), idle=True)


def _not_own_cell(idle_cells, packet_cells) -> np.ndarray:
    """(k, m) bool: the pairs whose packet is not on the drone's own cell."""
    return np.asarray(idle_cells)[:, None] != np.asarray(packet_cells)[None, :]


@dataclass
class QDispatcher:
    """Dispatcher by Hungarian on a network's ``max_a Q`` of each (idle drone with its fuel,
    waiting packet) pair, flown by that network (``learn.policy.QPolicy``). Every possible pair
    is made (no threshold: the network's scale is its own), never the packet on the drone's
    own cell."""

    q_network: torch.nn.Module
    obs: str = "relative"
    _policy: QPolicy | None = field(default=None, repr=False)

    def __call__(self, idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
        cfg = tables.config
        if self._policy is None:
            self._policy = QPolicy(self.q_network, cfg.with_(n_agents=1), self.obs)
        idle_cells = np.asarray(idle_cells, np.int64)
        packet_cells = np.asarray(packet_cells, np.int64)
        k, m = idle_cells.size, packet_cells.size
        states = drone_states(
            cfg.grid.width,
            np.repeat(idle_cells, m),
            np.repeat(np.asarray(idle_fuel, np.int64), m),
            np.tile(packet_cells, k),
            np.tile(np.asarray(dest_cells, np.int64), k),
            False,
        )
        q = self._policy.q_of_states(states)[:, 1:].max(axis=1).reshape(k, m).astype(np.float64)
        return best_pairs(q, _not_own_cell(idle_cells, packet_cells))


@dataclass
class GADispatcher:
    """Dispatcher by the paper's GA with a noise-free fitness (``assign.ga.evolve_on_values``)
    on the exact values ``hungarian_exact`` uses. The (idle drones x waiting packets) matrix is
    padded square with "stay idle" / "keep waiting" entries worth 0; a pair the GA makes is
    handed out only when its task is worth > 0 and the packet is not on the drone's cell, so a
    permutation's fitness is the sum of its pairs' values clipped at 0."""

    config: GAConfig = field(default_factory=GAConfig)

    def __call__(self, idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
        values = tables.task_values(idle_cells, idle_fuel, packet_cells, dest_cells)
        allowed = _not_own_cell(idle_cells, packet_cells) & (values > 0)
        k, m = values.shape
        square = np.zeros((max(k, m), max(k, m)))
        square[:k, :m] = np.where(allowed, values, 0.0)
        packet = evolve_on_values(square, self.config).perm[:k]
        drone = np.arange(k)[packet < m]
        packet = packet[packet < m]
        keep = allowed[drone, packet]
        return drone[keep].astype(np.int64), packet[keep].astype(np.int64)


DISPATCHERS = {"greedy_nearest": greedy_nearest, "hungarian_exact": hungarian_exact}


@dataclass
class DispatchResult:
    """Per-episode outcome of ``simulate`` (arrays (B,)), and the log of every packet."""

    steps: int
    """Steps simulated."""
    arrived: np.ndarray
    """(B,) packets that arrived."""
    delivered: np.ndarray
    """(B,) packets delivered."""
    deliveries_per_100: np.ndarray
    """(B,) packets delivered per 100 steps."""
    mean_delivery_time: np.ndarray
    """(B,) mean steps from a packet's arrival to its delivery (nan where none delivered)."""
    waiting: np.ndarray
    """(B,) packets still waiting for a drone at the end."""
    in_flight: np.ndarray
    """(B,) packets assigned but not delivered at the end (includes those of lost drones)."""
    lost: np.ndarray
    """(B,) drones out of fuel (stuck for good, off a station) at the end, carrying or having
    delivered on their last unit."""
    packet_episode: np.ndarray
    """(P,) episode of each packet, in order of arrival."""
    packet_cell: np.ndarray
    """(P,) flat cell of each packet."""
    packet_dest: np.ndarray
    """(P,) flat delivery cell of each packet."""
    packet_arrived: np.ndarray
    """(P,) step at which it arrived (before that step's dispatch)."""
    packet_assigned: np.ndarray
    """(P,) step at whose dispatch a drone took it; -1 if none did."""
    packet_delivered: np.ndarray
    """(P,) steps taken when it was delivered (so at least ``packet_arrived + 1``); -1 if not."""
    packet_drone: np.ndarray
    """(P,) the drone that took it; -1 if none did."""
    packet_status: np.ndarray
    """(P,) ``WAITING``, ``IN_FLIGHT`` or ``DELIVERED`` at the end."""
    final_state: dict
    """``DeliveryEnv.get_state()`` at the end."""
    states: list | None = None
    """With ``simulate(record=True)``: ``DeliveryEnv.get_state()`` after each step's dispatch
    (``states[t]``, before its move) and at the end (``states[steps]``); else None."""

    def queue_at(self, t: int, episode: int = 0) -> dict:
        """Episode ``episode``'s packets after step ``t``'s dispatch: ``waiting`` (arrived, no
        drone yet), ``in_flight`` (assigned, not delivered) and ``delivered`` packet ids, and the
        ``lost`` drones so far (from ``states``, when recorded)."""
        mine = self.packet_episode == episode
        arrived = mine & (self.packet_arrived <= t)
        assigned = arrived & (self.packet_assigned >= 0) & (self.packet_assigned <= t)
        delivered = assigned & (self.packet_delivered >= 0) & (self.packet_delivered <= t)
        out = {
            "waiting": np.flatnonzero(arrived & ~assigned),
            "in_flight": np.flatnonzero(assigned & ~delivered),
            "delivered": np.flatnonzero(delivered),
        }
        if self.states is not None:
            out["lost"] = int(
                (self.states[min(t, len(self.states) - 1)]["fuel"][episode] == 0).sum()
            )
        return out


def simulate(
    config: DeliveryConfig,
    batch_size: int,
    steps: int,
    rate: float,
    dispatch=hungarian_exact,
    policy=None,
    every: int = 1,
    seed=None,
    tables: ExactTables | None = None,
    record: bool = False,
) -> DispatchResult:
    """Continuous operation of ``batch_size`` independent episodes for ``steps`` steps (module
    docstring).

    ``config``: the problem, ``n_agents`` drones per episode (``shared_cells`` is switched on).
    ``rate``: mean packet arrivals per step and episode. ``dispatch``: a dispatcher (module
    docstring) or a name in ``DISPATCHERS``; ``every``: steps between dispatch events.
    ``policy``: any object with ``act(env) -> (B, n)`` actions; None: ``ExactPolicy``.
    ``seed`` seeds two independent streams, one for the env (starts, drift) and one for the
    arrivals, so two dispatchers on one seed see the same packets. ``tables``: an
    ``ExactTables`` of the config to reuse its cache across calls. ``record`` keeps every
    step's state (``DispatchResult.states``, for ``viz.widgets.dispatch_explorer``).
    """
    config = config.with_(shared_cells=True)
    batch_size = check_int("batch_size", batch_size, 1)
    steps = check_int("steps", steps, 0)
    rate = check_float("rate", rate, 0.0, float("inf"))
    every = check_int("every", every, 1)
    check_bool("record", record)
    if isinstance(dispatch, str):
        if dispatch not in DISPATCHERS:
            raise ValueError(f"dispatch must be one of {sorted(DISPATCHERS)}, got {dispatch!r}")
        dispatch = DISPATCHERS[dispatch]
    if not callable(dispatch):
        raise ValueError(f"dispatch must be a callable or a name, got {dispatch!r}")
    if tables is None:
        tables = ExactTables(config)
    if policy is None:
        policy = ExactPolicy(tables)
    env_seed, arrival_seed = np.random.SeedSequence(seed).spawn(2)
    env = DeliveryEnv(config, batch_size, seed=env_seed)
    arrivals = np.random.default_rng(arrival_seed)
    # Drones start idle: their drawn first tasks are set aside.
    env.picked[:] = True
    env.delivered[:] = True
    grid = config.grid
    free = grid.free_cells[:, 1] * grid.width + grid.free_cells[:, 0]
    n_free = free.size
    log = _PacketLog()
    carrying = np.full((batch_size, config.n_agents), -1, np.int64)  # packet id held by a drone
    states = [] if record else None

    for t in range(steps):
        counts = arrivals.poisson(rate, size=batch_size)
        total = int(counts.sum())
        if total:
            cell = arrivals.integers(0, n_free, size=total)
            dest = arrivals.integers(0, n_free - 1, size=total)
            dest += dest >= cell
            log.add(np.repeat(np.arange(batch_size), counts), free[cell], free[dest], t)
        if t % every == 0:
            _dispatch_event(env, log, carrying, dispatch, tables, t)
        if record:
            states.append(env.get_state())
        actions = np.where(env.active(), np.asarray(policy.act(env)), NOOP)
        before = env.delivered.copy()
        env.step(actions.astype(np.int64))
        done = env.delivered & ~before
        if done.any():
            ids = carrying[done]
            log.status[ids] = DELIVERED
            log.delivered[ids] = t + 1
            carrying[done] = -1
    result = log.result(steps, batch_size, env)
    if record:
        states.append(env.get_state())
        result.states = states
    return result


def _dispatch_event(env, log, carrying, dispatch, tables, t: int) -> None:
    """Let ``dispatch`` pair waiting packets with idle drones in every episode that has both."""
    idle = env.idle()
    waiting = np.flatnonzero(log.status[: log.size] == WAITING)
    if waiting.size == 0 or not idle.any():
        return
    waiting = waiting[idle[log.episode[waiting]].any(axis=1)]
    if waiting.size == 0:
        return
    waiting = waiting[np.argsort(log.episode[waiting], kind="stable")]  # oldest first in each
    episodes, starts = np.unique(log.episode[waiting], return_index=True)
    groups = np.split(waiting, starts[1:])
    eps, agents, ids = [], [], []
    for b, packets in zip(episodes, groups, strict=True):
        drones = np.flatnonzero(idle[b])
        di, pj = dispatch(
            env.cell[b, drones],
            env.fuel[b, drones],
            log.cell[packets],
            log.dest[packets],
            tables,
        )
        di = check_indices(di, drones.size, "dispatch's drone_idx")
        pj = check_indices(pj, packets.size, "dispatch's packet_idx")
        if di.size != pj.size or np.unique(di).size != di.size or np.unique(pj).size != pj.size:
            raise ValueError(
                "dispatch must return equal-length drone_idx and packet_idx, each index at most "
                f"once; got {di.tolist()} and {pj.tolist()}"
            )
        eps.append(np.full(di.size, b))
        agents.append(drones[di])
        ids.append(packets[pj])
    eps, agents, ids = (np.concatenate(x).astype(np.int64) for x in (eps, agents, ids))
    if ids.size == 0:
        return
    env.assign_tasks(eps, agents, log.cell[ids], log.dest[ids])
    carrying[eps, agents] = ids
    log.status[ids] = IN_FLIGHT
    log.assigned[ids] = t
    log.drone[ids] = agents


class _PacketLog:
    """Growable per-packet arrays of ``simulate``."""

    names = ("episode", "cell", "dest", "arrived", "assigned", "delivered", "drone", "status")

    def __init__(self):
        self.size = 0
        for name in self.names:
            setattr(self, name, np.zeros(64, np.int64))

    def add(self, episode, cell, dest, t: int) -> None:
        k = len(episode)
        if self.size + k > len(self.episode):
            capacity = max(2 * len(self.episode), self.size + k)
            for name in self.names:
                grown = np.zeros(capacity, np.int64)
                grown[: self.size] = getattr(self, name)[: self.size]
                setattr(self, name, grown)
        new = slice(self.size, self.size + k)
        self.episode[new], self.cell[new], self.dest[new] = episode, cell, dest
        self.arrived[new] = t
        self.assigned[new] = self.delivered[new] = self.drone[new] = -1
        self.status[new] = WAITING
        self.size += k

    def result(self, steps: int, batch_size: int, env: DeliveryEnv) -> DispatchResult:
        cut = {name: getattr(self, name)[: self.size].copy() for name in self.names}
        ep, status = cut["episode"], cut["status"]

        def per_episode(mask, weights=None):
            return np.bincount(
                ep[mask], weights=None if weights is None else weights[mask], minlength=batch_size
            )

        done = status == DELIVERED
        delivered = per_episode(done).astype(np.int64)
        time_sum = per_episode(done, (cut["delivered"] - cut["arrived"]).astype(np.float64))
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_time = np.where(delivered > 0, time_sum / np.maximum(delivered, 1), np.nan)
        return DispatchResult(
            steps=steps,
            arrived=per_episode(np.ones(self.size, bool)).astype(np.int64),
            delivered=delivered,
            deliveries_per_100=100.0 * delivered / max(steps, 1),
            mean_delivery_time=mean_time,
            waiting=per_episode(status == WAITING).astype(np.int64),
            in_flight=per_episode(status == IN_FLIGHT).astype(np.int64),
            lost=(env.fuel == 0).sum(axis=1),
            packet_episode=ep,
            packet_cell=cut["cell"],
            packet_dest=cut["dest"],
            packet_arrived=cut["arrived"],
            packet_assigned=cut["assigned"],
            packet_delivered=cut["delivered"],
            packet_drone=cut["drone"],
            packet_status=status,
            final_state=env.get_state(),
        )
