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
    picks up only on arrival). A dispatcher may also have ``refuel(cells, fuel, tables) ->
    (go, station)``: called once per event for every drone still idle, in all episodes at once,
    it sends the drones with ``go`` on a refuel trip to ``station``.

    Myopic baselines, which never refuel: ``greedy_nearest`` pairs by Manhattan distance;
    ``hungarian_myopic`` maximizes the total exact value of the new tasks in the paper's task
    MDP (nothing counts after a delivery); ``GADispatcher`` searches the same with the paper's
    GA; ``ValueDispatcher`` runs the same Hungarian on a critic's estimate of the flying
    policy's values (``learn.critic``). Fuel-aware:
    ``FuelAwareDispatcher`` (``"hungarian_fuel_aware"``) runs Hungarian on the fuel-aware values
    of ``dronelib.solve.fuel_aware`` (serve the task, then get to a station; a stranded drone
    costs ``stranded``) and sends idle drones to refuel where that pays; with ``replan``
    (``"hungarian_fuel_aware_replan"``) each event first pools the drones that have not picked
    up their packet yet with the idle ones, and their packets with the waiting ones.

Refuel trips
    A trip is held in the env as a task whose packet is its station, already picked up: the
    env flies it as a delivery to the station (a policy sees a drone carrying a packet to that
    cell), ``simulate`` ends it as soon as the drone stands on any station (full), does not
    count it as a delivery, and counts it in ``DispatchResult.refuels``. ``ExactPolicy`` flies
    trips by the fuel-aware model's exact trip policy.

Exact values and the stationary exact policy
    A new task starts from the drone's current cell and fuel (not full fuel), so its exact value
    is ``model.optimal(packets, dests).values[k, 0, fuel, cell]``: the optimal expected
    discounted return over a whole horizon T from there, in the paper's task MDP or the
    fuel-aware one. ``ExactTables`` solves each distinct (packet, delivery point) task on
    demand and caches its t = 0 values and policy. ``ExactPolicy`` flies the t = 0 policy (T
    steps to go) at every step, a stationary behaviour: in continuous operation the env's t
    runs past the horizon, and each task is fresh when it is handed out.
    (``dronelib.solve.table_policy.TablePolicy`` does not fit here: it solves the tasks it is
    built with and refuses others, and indexes its time-dependent table by the env's t, which
    here would soon select the last step's, myopic, policy.)

    The paper's task optimum puts no value on the fuel a drone has left once it has delivered,
    so with a tight ``F_max`` drones often deliver on their last unit, or set out on a task
    with too little, and are lost; the myopic dispatchers lose most of a fleet within a few
    hundred steps (notebook 07). Under drift no dispatcher can avoid every loss: on the study's
    maps nearly every task carries some risk of stranding whatever the policy
    (``solve.fuel_aware.least_risk``); ``stranded`` sets how much of it the fuel-aware
    dispatcher accepts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from dronelib.assign.baselines import greedy_nearest_pairs
from dronelib.assign.ga import GAConfig, evolve_on_values
from dronelib.common.checks import check_bool, check_float, check_indices, check_int
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.moves import NOOP
from dronelib.learn.critic import start_states, state_values
from dronelib.solve.exact import best_pairs
from dronelib.solve.fuel_aware import STRANDED, FuelAwareModel, map_tasks
from dronelib.solve.single_drone import SingleDroneModel

WAITING, IN_FLIGHT, DELIVERED = 0, 1, 2
"""Status codes of a packet in ``DispatchResult.packet_status``."""
REFUEL = -2
"""What ``simulate`` records a drone on a refuel trip as carrying (packet ids are >= 0)."""

SOLVE_CHUNK = 512
"""Tasks solved per ``SingleDroneModel.optimal`` call (bounds its (F, C, 4, K) move values)."""
REFUEL_SAMPLE = 256
"""Most tasks of the map that ``ExactTables.refuel_table`` averages over (a fixed sample)."""


class ExactTables:
    """Exact optimal values and policy at t = 0 of single-drone tasks, solved on demand and
    cached per distinct (packet, delivery point) task of one config: of the paper's task MDP,
    or with ``fuel_aware`` of the fuel-aware one (``dronelib.solve.fuel_aware``), which also
    gives the refuel trips."""

    def __init__(self, config: DeliveryConfig, fuel_aware: FuelAwareModel | None = None):
        self.config = config
        self.fuel_aware = fuel_aware
        """The fuel-aware model the tasks are solved in; None: the paper's task MDP."""
        self.model = SingleDroneModel.of(config) if fuel_aware is None else fuel_aware.task_model
        n_cells, f1 = config.grid.n_cells, config.f_max + 1
        self._row = np.full(n_cells * n_cells, -1, np.int64)
        self.values = np.zeros((0, 2, f1, n_cells))
        """(K, phase, fuel, cell) optimal values at t = 0 of the K tasks solved so far."""
        self.policy = np.zeros((0, 2, f1, n_cells), np.int8)
        """(K, phase, fuel, cell) optimal actions at t = 0 of the K tasks solved so far."""
        self._refuel: np.ndarray | None = None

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
            first = {}

            def at_start(q0, q1, first=first):
                first["moves"] = [q.argmax(axis=2) + 1 for q in (q0, q1)]  # (F, C, K) each

            sol = self.model.optimal(p, d, on_start=at_start)
            policy = np.zeros((chunk.size,) + self.policy.shape[1:], np.int8)
            policy[:, :, 1:] = np.stack(first["moves"]).transpose(3, 0, 1, 2)
            self._row[chunk] = self.n_solved + np.arange(chunk.size)
            self.values = np.concatenate([self.values, sol.values])
            self.policy = np.concatenate([self.policy, policy])
        return self._row[keys]

    def task_values(self, cells, fuel, packets, destinations) -> np.ndarray:
        """(k, m) exact value of drone i (flat ``cells[i]``, ``fuel[i]`` left) setting out on
        task j (``packets[j]`` to ``destinations[j]``), solving the tasks not seen yet."""
        cells, fuel = np.asarray(cells, np.int64), np.asarray(fuel, np.int64)
        rows = self.rows(packets, destinations)
        return self.values[rows[None, :], 0, fuel[:, None], cells[:, None]]

    def refuel_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Where a refuel trip is worth it, for the fuel-aware model: ``(pays (F+1, C) bool,
        station (F+1, C) flat cell of the trip's station)``.

        The next task is taken as drawn uniformly among the map's tasks (as the arrivals are;
        at most ``REFUEL_SAMPLE`` of them, a fixed sample): from (f, c) a drone is then worth
        ``A[f, c]``, the mean over those tasks of the better of the task's fuel-aware value and
        ``ready[f, c]``. A trip to station s, made while the drone waits for that task anyway
        (idle time costs nothing), is worth the trip's own exact value (its moves, refuels and
        risk) plus ``A[F_max, s]``; it pays where the best such trip beats ``A[f, c]``: where a
        task from here would have to refuel on the way, or carry too much risk.
        """
        fa = self.need_fuel_aware("refuel_table")
        if self._refuel is None:
            packets, dests = map_tasks(self.config)
            if packets.size > REFUEL_SAMPLE:
                pick = np.random.default_rng(0).choice(packets.size, REFUEL_SAMPLE, replace=False)
                packets, dests = packets[np.sort(pick)], dests[np.sort(pick)]
            rows = self.rows(packets, dests)
            values = self.values[rows, 0]  # (K, F+1, C)
            worth = np.maximum(values, fa.ready[None]).mean(axis=0)
            pays = np.zeros(fa.ready.shape, bool)
            station = np.zeros(fa.ready.shape, np.int64)
            if fa.stations.size:
                trip = fa.trips + worth[-1, fa.stations][:, None, None]  # (S, F+1, C)
                pays = trip.max(axis=0) > worth + 1e-9
                station = fa.stations[trip.argmax(axis=0)]
                pays[:, fa.stations] = False  # on a station: full already
                pays[0] = False  # out of fuel: lost
            self._refuel = (pays, station)
        return self._refuel

    def need_fuel_aware(self, what: str) -> FuelAwareModel:
        """The fuel-aware model, or a ValueError saying that ``what`` needs one."""
        if self.fuel_aware is None:
            raise ValueError(
                f"{what} needs fuel-aware tables: ExactTables(config, FuelAwareModel.of(config))"
            )
        return self.fuel_aware


class ExactPolicy:
    """The exact optimal single-drone policy at t = 0 for whatever tasks the env holds
    (stationary: the same table at every step; module docstring), and the exact trip policy
    on refuel trips (a task whose packet is its station)."""

    def __init__(self, tables: ExactTables):
        self.tables = tables

    def act(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) actions: the t = 0 optimal move of active drones, do-nothing otherwise."""
        active = env.active()
        out = np.full(active.shape, NOOP, np.int64)
        trip = active & (env.task_packet == env.task_dest)
        task = active & ~trip
        if task.any():
            rows = self.tables.rows(env.task_packet[task], env.task_dest[task])
            phase = env.picked[task].astype(np.int64)
            out[task] = self.tables.policy[rows, phase, env.fuel[task], env.cell[task]]
        if trip.any():
            fa = self.tables.need_fuel_aware("a refuel trip")
            station = np.searchsorted(fa.stations, env.task_dest[trip])
            out[trip] = fa.trip_policy[station, env.fuel[trip], env.cell[trip]]
        return out


def greedy_nearest(idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
    """Greedy nearest (``assign.baselines.greedy_nearest_pairs``) by Manhattan distance: the
    closest (idle drone, waiting packet) first (ties: lower drone, then older packet), never a
    packet on the drone's own cell, until drones or packets run out. Fuel and blocked cells
    are ignored: a cheap heuristic."""
    grid = tables.config.grid
    return greedy_nearest_pairs(grid, idle_cells, packet_cells, "manhattan", own_cell=False)


def hungarian_myopic(idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
    """Myopic Hungarian on single-task values: the pairing maximizing the total exact value of
    the new tasks in the paper's task MDP (each from the drone's cell and current fuel, worth
    nothing after its delivery), by the Hungarian method (``solve.exact.best_pairs``); a drone
    may also stay idle (value 0), so no task worth <= 0 (e.g. out of reach on the fuel left) is
    handed out. It never sends a drone to refuel."""
    values = tables.task_values(idle_cells, idle_fuel, packet_cells, dest_cells)
    return best_pairs(values, _not_own_cell(idle_cells, packet_cells), idle=True)


@dataclass
class FuelAwareDispatcher:
    """Hungarian on fuel-aware values, and refuel trips where they pay.

    Each (idle drone, waiting packet) pair is worth its gain: the task's fuel-aware value
    (``solve.fuel_aware``: serve it, then get to a station; a stranded drone costs
    ``stranded``) less the drone's own ``ready`` value (what getting ready again from where
    it stands is worth). The Hungarian method maximizes the total gain, and a drone stays idle
    rather than take a task of gain <= 0, so no task that risks the drone more than getting
    ready does is handed out. Then ``refuel`` sends each drone left idle to a station where
    ``ExactTables.refuel_table`` says the trip pays. Needs fuel-aware ``ExactTables``."""

    stranded: float = STRANDED
    """Value of a drone stranded off a station (``solve.fuel_aware.STRANDED``)."""
    replan: bool = False
    """Re-plan flying drones at each event: a drone that has not picked up its packet yet is
    pooled with the idle ones, and its packet with the waiting ones, before the Hungarian
    method runs (``simulate``). Its task from where it is now is worth what it was worth when
    kept, so a re-plan only moves a packet to a drone that gains more from it, or drops a task
    whose risk the drift has made not worth it (the drone then hovers, idle, or refuels)."""

    def model(self, config: DeliveryConfig) -> FuelAwareModel:
        """The fuel-aware model of ``config`` this dispatcher values tasks in."""
        return FuelAwareModel.of(config, self.stranded)

    def __call__(self, idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
        gain = self.gain(idle_cells, idle_fuel, packet_cells, dest_cells, tables)
        return best_pairs(gain, _not_own_cell(idle_cells, packet_cells), idle=True)

    def gain(self, cells, fuel, packet_cells, dest_cells, tables: ExactTables) -> np.ndarray:
        """(k, m) what drone i (flat ``cells[i]``, ``fuel[i]``) gains from task j: the task's
        fuel-aware value less the drone's ``ready`` value. A pair is handed out only at a gain
        > 0, and never with the packet on the drone's own cell."""
        fa = self._check(tables)
        values = tables.task_values(cells, fuel, packet_cells, dest_cells)
        return values - fa.ready[np.asarray(fuel), np.asarray(cells)][:, None]

    def refuel(self, cells, fuel, tables: ExactTables) -> tuple[np.ndarray, np.ndarray]:
        """For idle drones (flat ``cells``, ``fuel``, any shape): whether each goes to refuel,
        and the station it flies to."""
        self._check(tables)
        pays, station = tables.refuel_table()
        return pays[fuel, cells], station[fuel, cells]

    def takes_from_stations(self, tables: ExactTables, packets, destinations) -> np.ndarray:
        """(K,) bool: whether this dispatcher hands each task (flat cells) to a drone waiting
        full on a station, that is whether its ``gain`` from some station other than the
        packet's cell is > 0. The rest it refuses from there: their risk of stranding costs
        more than the delivery earns. A fleet that waits full on the stations, and keeps up,
        so delivers about ``rate`` times the share taken."""
        stations = tables.need_fuel_aware("takes_from_stations").stations
        packets = np.atleast_1d(np.asarray(packets, np.int64))
        full = np.full(stations.size, tables.config.f_max)
        gain = self.gain(stations, full, packets, destinations, tables)  # (S, K)
        return ((gain > 0) & _not_own_cell(stations, packets)).any(axis=0)

    def _check(self, tables: ExactTables) -> FuelAwareModel:
        fa = tables.need_fuel_aware("FuelAwareDispatcher")
        if fa.stranded != self.stranded:
            raise ValueError(
                f"the tables' fuel-aware model has stranded = {fa.stranded}, this dispatcher "
                f"{self.stranded}: build them with ExactTables(config, dispatcher.model(config))"
            )
        return fa


def _not_own_cell(idle_cells, packet_cells) -> np.ndarray:
    """(k, m) bool: the pairs whose packet is not on the drone's own cell."""
    return np.asarray(idle_cells)[:, None] != np.asarray(packet_cells)[None, :]


@dataclass
class ValueDispatcher:
    """Dispatcher by Hungarian on a critic's value (``learn.critic``) of each (idle drone with
    its fuel, waiting packet) pair: what the flying policy is estimated to earn on that task.
    The same rule as ``hungarian_myopic`` with the estimate in place of the exact value: a
    drone may stay idle, so no pair the critic values at <= 0 is handed out, and never the
    packet on the drone's own cell. The drones are flown by the policy the critic values."""

    critic: torch.nn.Module
    obs: str = "relative"

    def __call__(self, idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
        cfg = tables.config.with_(n_agents=1)
        idle_cells = np.asarray(idle_cells, np.int64)
        packet_cells = np.asarray(packet_cells, np.int64)
        k, m = idle_cells.size, packet_cells.size
        states = start_states(
            cfg,
            np.repeat(idle_cells, m),
            np.tile(packet_cells, k),
            np.tile(np.asarray(dest_cells, np.int64), k),
            fuel=np.repeat(np.asarray(idle_fuel, np.int64), m),
        )
        values = state_values(self.critic, cfg, self.obs, states).reshape(k, m)
        return best_pairs(values, _not_own_cell(idle_cells, packet_cells), idle=True)


@dataclass
class GADispatcher:
    """Dispatcher by the paper's GA with a noise-free fitness (``assign.ga.evolve_on_values``)
    on the exact values ``hungarian_myopic`` uses. The GA searches among the candidate packets
    (``candidate_packets``: each idle drone's k best, which holds every optimal assignment), in
    a (drones x candidates) matrix padded square with "stay idle" / "keep waiting" entries worth
    0; a pair the GA makes is handed out only when its task is worth > 0 and the packet is not
    on the drone's cell, so a permutation's fitness is the sum of its pairs' values clipped at
    0."""

    config: GAConfig = field(default_factory=GAConfig)

    def __call__(self, idle_cells, idle_fuel, packet_cells, dest_cells, tables: ExactTables):
        values = tables.task_values(idle_cells, idle_fuel, packet_cells, dest_cells)
        allowed = _not_own_cell(idle_cells, packet_cells) & (values > 0)
        if not allowed.any():  # nothing worth handing out: no search needed
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        values = np.where(allowed, values, 0.0)
        candidates = candidate_packets(values, allowed)
        values, allowed = values[:, candidates], allowed[:, candidates]
        k, m = values.shape
        square = np.zeros((max(k, m), max(k, m)))
        square[:k, :m] = values
        packet = evolve_on_values(square, self.config).perm[:k]
        drone = np.arange(k)[packet < m]
        packet = packet[packet < m]
        keep = allowed[drone, packet]
        return drone[keep].astype(np.int64), candidates[packet[keep]].astype(np.int64)


def candidate_packets(values: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Sorted indices of the packets among each drone's k best allowed ones ((k, m) matrices,
    k drones): an assignment of maximum total value (each drone to at most one packet, or
    none) needs no other. If drone i held a packet outside its k best, one of those k is free
    (the other k - 1 drones hold at most k - 1 packets) and worth at least as much to i. So a
    search over these (at most k^2) packets keeps the optimum, however many packets wait."""
    k, m = values.shape
    if m <= k:
        return np.arange(m)
    scored = np.where(allowed, values, -np.inf)
    best = np.argpartition(-scored, k - 1, axis=1)[:, :k]
    keep = np.isfinite(np.take_along_axis(scored, best, axis=1))
    return np.unique(best[keep])


DISPATCHERS = {
    "greedy_nearest": greedy_nearest,
    "hungarian_myopic": hungarian_myopic,
    "hungarian_fuel_aware": FuelAwareDispatcher(),
    "hungarian_fuel_aware_replan": FuelAwareDispatcher(replan=True),
}
"""The dispatchers ``simulate`` knows by name."""


def resolve_dispatcher(dispatch):
    """``dispatch`` itself, or the dispatcher ``DISPATCHERS`` names so; ValueError otherwise."""
    if isinstance(dispatch, str):
        if dispatch not in DISPATCHERS:
            raise ValueError(f"dispatch must be one of {sorted(DISPATCHERS)}, got {dispatch!r}")
        dispatch = DISPATCHERS[dispatch]
    if not callable(dispatch):
        raise ValueError(f"dispatch must be a callable or a name, got {dispatch!r}")
    return dispatch


def tables_key(dispatch):
    """Which values a dispatcher reads: None for the paper's task MDP, its stranded cost for a
    fuel-aware one (a dispatcher with a ``model(config)``); equal keys can share one
    ``ExactTables``."""
    return (
        getattr(dispatch, "stranded", None) if callable(getattr(dispatch, "model", None)) else None
    )


def tables_for(config: DeliveryConfig, dispatch) -> ExactTables:
    """Empty ``ExactTables`` of ``config`` (``shared_cells`` on) for ``dispatch``: fuel-aware for
    a dispatcher with a ``model(config)`` (``FuelAwareDispatcher``), the paper's task MDP
    otherwise."""
    config = config.with_(shared_cells=True)
    model = getattr(dispatch, "model", None)
    return ExactTables(config, model(config) if callable(model) else None)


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
    refuels: np.ndarray | None = None
    """(B,) refuel trips completed (a dispatcher with ``refuel`` sends them)."""
    replanned: np.ndarray | None = None
    """(B,) tasks a re-plan took from a drone before its pick-up, to hand to another drone or
    back to the queue (a dispatcher with ``replan``)."""
    on_trip: np.ndarray | None = None
    """(B,) drones on a refuel trip at the end (including those that ran dry on one)."""
    idle_share: np.ndarray | None = None
    """(B,) share of the run's drone-steps in which a drone with fuel had no task and no trip
    (counted after each step's dispatch): capacity the dispatcher left unused."""
    lost_share: np.ndarray | None = None
    """(B,) share of drone-steps of drones already lost to fuel."""
    states: list | None = None
    """With ``simulate(record=True)``: ``DeliveryEnv.get_state()`` after each step's dispatch
    (``states[t]``, before its move) and at the end (``states[steps]``); else None."""

    @property
    def busy_share(self) -> np.ndarray | None:
        """(B,) share of drone-steps on a task or a refuel trip: the rest."""
        if self.idle_share is None or self.lost_share is None:
            return None
        return 1.0 - self.idle_share - self.lost_share

    def deliveries_per_window(self, width: int = 100) -> np.ndarray:
        """(B, W) packets delivered per 100 steps in each window of ``width`` steps (the last
        one may be shorter), so that a fleet that lasts can be told from one that runs dry."""
        width = check_int("width", width, 1)
        edges = np.arange(0, self.steps, width)
        n_windows, n_episodes = max(edges.size, 1), self.arrived.size
        done = self.packet_status == DELIVERED
        window = (self.packet_delivered[done] - 1) // width
        counts = np.zeros((n_episodes, n_windows))
        np.add.at(counts, (self.packet_episode[done], window), 1.0)
        lengths = np.minimum(width, self.steps - edges) if self.steps else np.ones(1)
        return 100.0 * counts / lengths

    def deliveries_per_100_after(self, start: int) -> np.ndarray:
        """(B,) packets delivered per 100 steps from step ``start`` to the end (e.g. the second
        half of the run: the pace a fleet keeps once the start is behind it)."""
        start = check_int("start", start, 0)
        if start >= self.steps:
            raise ValueError(f"start must be below the run's {self.steps} steps, got {start}")
        late = (self.packet_status == DELIVERED) & (self.packet_delivered > start)
        counts = np.bincount(self.packet_episode[late], minlength=self.arrived.size)
        return 100.0 * counts / (self.steps - start)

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
    dispatch=hungarian_myopic,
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
    arrivals, so two dispatchers on one seed see the same packets. ``tables``: the
    ``ExactTables`` to reuse (and fill) across calls, fuel-aware for a fuel-aware dispatcher;
    None: ``tables_for(config, dispatch)``. ``record`` keeps every step's state
    (``DispatchResult.states``, for ``viz.widgets.dispatch_explorer``).
    """
    config = config.with_(shared_cells=True)
    batch_size = check_int("batch_size", batch_size, 1)
    steps = check_int("steps", steps, 0)
    rate = check_float("rate", rate, 0.0, float("inf"))
    every = check_int("every", every, 1)
    check_bool("record", record)
    dispatch = resolve_dispatcher(dispatch)
    if tables is None:
        tables = tables_for(config, dispatch)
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
    station = grid.fuel.reshape(-1)
    n_free = free.size
    log = _PacketLog()
    # What each drone is on: a packet id, REFUEL (a trip to a station) or -1 (idle or lost).
    carrying = np.full((batch_size, config.n_agents), -1, np.int64)
    refuels = np.zeros(batch_size, np.int64)
    replanned = np.zeros(batch_size, np.int64)
    states = [] if record else None
    idle_steps = np.zeros(batch_size, np.int64)
    lost_steps = np.zeros(batch_size, np.int64)

    for t in range(steps):
        counts = arrivals.poisson(rate, size=batch_size)
        total = int(counts.sum())
        if total:
            cell = arrivals.integers(0, n_free, size=total)
            dest = arrivals.integers(0, n_free - 1, size=total)
            dest += dest >= cell
            log.add(np.repeat(np.arange(batch_size), counts), free[cell], free[dest], t)
        if t % every == 0:
            replanned += _dispatch_event(env, log, carrying, dispatch, tables, t)
        if record:
            states.append(env.get_state())
        idle_steps += env.idle().sum(axis=1)
        lost_steps += (env.fuel == 0).sum(axis=1)
        actions = np.where(env.active(), np.asarray(policy.act(env)), NOOP)
        before = env.delivered.copy()
        env.step(actions.astype(np.int64))
        # A refuel trip ends on any station (the drone is full there), then the drone is idle.
        trip = carrying == REFUEL
        ended = trip & station[env.cell]
        env.delivered |= ended
        carrying[ended] = -1
        refuels += ended.sum(axis=1)
        done = env.delivered & ~before & ~trip
        if done.any():
            ids = carrying[done]
            log.status[ids] = DELIVERED
            log.delivered[ids] = t + 1
            carrying[done] = -1
    result = log.result(steps, batch_size, env)
    result.refuels = refuels
    result.replanned = replanned
    result.on_trip = (carrying == REFUEL).sum(axis=1)
    drone_steps = max(steps * config.n_agents, 1)
    result.idle_share = idle_steps / drone_steps
    result.lost_share = lost_steps / drone_steps
    if record:
        states.append(env.get_state())
        result.states = states
    return result


def _dispatch_event(env, log, carrying, dispatch, tables, t: int) -> np.ndarray:
    """Let ``dispatch`` pair waiting packets with idle drones in every episode that has both,
    then, for a dispatcher with ``refuel``, send the drones it picks among those still idle
    to refuel (batched over the episodes). For a dispatcher with ``replan``, the drones that
    have not picked up their packet yet are pooled with the idle ones first. Returns (B,) the
    tasks the re-plan took from their drone."""
    released = _release_unpicked(env, log, carrying) if getattr(dispatch, "replan", False) else None
    _assign_packets(env, log, carrying, dispatch, tables, t)
    replanned = np.zeros(env.batch_size, np.int64)
    if released is not None:
        eps, drones, ids, assigned = released
        moved = log.drone[ids] != drones
        np.add.at(replanned, eps[moved], 1)
        # A packet back on its own drone was kept: it keeps the step it was first handed out.
        log.assigned[ids[~moved]] = assigned[~moved]
    refuel = getattr(dispatch, "refuel", None)
    if refuel is None:
        return replanned
    eps, agents = np.nonzero(env.idle())
    if eps.size == 0:
        return replanned
    go, where = refuel(env.cell[eps, agents], env.fuel[eps, agents], tables)
    go = np.asarray(go, bool)
    where = np.asarray(where, np.int64)
    if go.shape != eps.shape or where.shape != eps.shape:
        raise ValueError(
            f"dispatch.refuel must return two arrays of shape {eps.shape}, got "
            f"{go.shape} and {where.shape}"
        )
    eps, agents, where = eps[go], agents[go], where[go]
    if eps.size == 0:
        return replanned
    if not env.grid.fuel.reshape(-1)[where].all() or (where == env.cell[eps, agents]).any():
        raise ValueError("dispatch.refuel must send drones to a station other than their cell")
    # A refuel trip is a task whose packet is its station, already picked up: the env flies it
    # as a delivery to the station, and ``simulate`` ends it on arrival at any station.
    env.task_packet[eps, agents] = where
    env.task_dest[eps, agents] = where
    env.picked[eps, agents] = True
    env.delivered[eps, agents] = False
    carrying[eps, agents] = REFUEL
    return replanned


def _release_unpicked(env, log, carrying):
    """Make the drones flying to a packet they have not picked up idle where they are, and
    put their packets back among the waiting ones (a re-plan). Returns their episodes, drones
    (index in the episode), packet ids and the steps those packets were handed out at."""
    flying = (carrying >= 0) & ~env.picked & env.active()
    eps, agents = np.nonzero(flying)
    ids = carrying[eps, agents]
    assigned = log.assigned[ids].copy()
    log.status[ids] = WAITING
    log.assigned[ids] = log.drone[ids] = -1
    env.picked[eps, agents] = env.delivered[eps, agents] = True
    carrying[eps, agents] = -1
    return eps, agents, ids, assigned


def _assign_packets(env, log, carrying, dispatch, tables, t: int) -> None:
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
