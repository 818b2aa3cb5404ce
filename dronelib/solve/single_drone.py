"""The single-drone delivery MDP as a public, inspectable model: its optimal values, and the
exact value of any given policy table.

States
    One drone with a given task (packet cell, delivery cell) is in ``(phase, fuel, cell)``:
    phase 0 before the pick-up, 1 while carrying; fuel 0 to ``F_max``. Delivered (and fuel 0,
    stuck for good) is absorbing with value 0. The time step t matters too: the horizon T is
    finite, so the optimal policy may depend on t.

Transitions
    From an active state (fuel >= 1), move ``a`` in 1..4 goes to outcome k (the intended
    direction or one of the two perpendicular drifts) with probability ``probs[k]``, reaching the
    flat ``(fuel, cell)`` index ``next_state[k, f - 1, c, a - 1] = fuel' * C + cell'``;
    ``expected_base[f - 1, c, a - 1]`` is the expected move and refuel reward of that move. These
    arrays do not depend on the task. What does: arriving on the packet in phase 0 picks it up
    (``r_pick``, phase 1), arriving on the delivery point in phase 1 delivers (``r_deliver``,
    absorbing).

Policy tables
    A policy for K tasks is an int array ``table[k, phase, fuel, cell]`` of actions (time-
    independent), or ``table[k, t, phase, fuel, cell]`` (time-dependent), with moves 1..4 where
    fuel >= 1 (do-nothing elsewhere); ``dronelib.solve.table_policy.TablePolicy`` flies one.

Values
    ``values[k, phase, f, cell]``: expected discounted return ``sum_{t<T} gamma^t r_t`` of the
    T steps from that state at t = 0, the same definition as ``dronelib.env.rollout``'s returns.
    Backward induction is vectorized over tasks, cells, fuel and actions; the only loop is over
    the T steps. The carrying phase depends on the task only through the delivery point (and,
    for a given policy, through that phase's table), so it is solved once per distinct one.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse

from dronelib.env.delivery import DeliveryConfig
from dronelib.env.maps import GridMap
from dronelib.env.moves import OUTCOMES, outcome_probs


@dataclass
class SingleAgentSolution:
    """Exact finite-horizon values (and optionally the optimal policy) of K single-drone tasks.

    ``values[k, phase, f, cell]`` (see the module docstring); ``policy[k, t, phase, f, cell]``:
    an optimal action at step t (int8, do-nothing where the drone is out of fuel), or None.
    """

    config: DeliveryConfig
    packets: np.ndarray  # (K,) flat cells
    destinations: np.ndarray  # (K,) flat cells
    values: np.ndarray
    policy: np.ndarray | None

    def start_value(self, starts: np.ndarray) -> np.ndarray:
        """(K,) value of each task from its flat start cell with full fuel."""
        starts = self.config.grid.check_flat("starts", starts)
        return self.start_values()[np.arange(len(self.packets)), starts]

    def start_values(self) -> np.ndarray:
        """(K, C) value of each task from every start cell with full fuel, in the start phase
        of the config (carrying when ``start_carrying``)."""
        return self.values[:, int(self.config.start_carrying), self.config.f_max]


def task_cells(packets, destinations, grid: GridMap) -> tuple[np.ndarray, np.ndarray]:
    """Tasks as 1-D int64 flat cells, checked: free cells, a packet apart from its delivery."""
    packets = grid.check_flat("packets", np.atleast_1d(np.asarray(packets)))
    dests = grid.check_flat("destinations", np.atleast_1d(np.asarray(destinations)))
    if packets.shape != dests.shape or packets.ndim != 1:
        raise ValueError("packets and destinations must be 1-D arrays of the same length")
    same = np.flatnonzero(packets == dests)
    if same.size:
        k = int(same[0])
        raise ValueError(
            f"packets[{k}] = destinations[{k}] = {packets[k]}: a packet and its delivery point "
            "must be different cells"
        )
    return packets, dests


@dataclass(frozen=True)
class SingleDroneModel:
    """The task-independent arrays of one config's single-drone MDP (module docstring)."""

    config: DeliveryConfig
    next_state: np.ndarray
    """(3, F, C, 4) flat ``fuel' * C + cell'`` after outcome k of move a from (f, c)."""
    expected_base: np.ndarray
    """(F, C, 4) expected move and refuel reward of move a from (f, c)."""
    probs: np.ndarray
    """(3,) probability of each outcome: intended, then the two perpendicular drifts."""
    stranded: float = 0.0
    """Value of being out of fuel off a station (absorbing): 0 in the paper's MDP; a cost in the
    fuel-aware model (``dronelib.solve.fuel_aware``)."""
    after_delivery: np.ndarray | None = field(default=None, compare=False)
    """((F+1) C,) value of the flat (fuel, cell) a drone delivers on, one step later: None (0)
    in the paper's MDP, where a delivery ends the drone's episode; the fuel-aware model's cost
    of getting ready again."""

    @classmethod
    def of(cls, config: DeliveryConfig) -> SingleDroneModel:
        grid = config.grid
        n_cells, f_max = grid.n_cells, config.f_max
        moves = OUTCOMES[1:].T  # (3, 4): realized move of outcome k for intended move a
        next_cell = grid.next_cell[:, moves].transpose(1, 0, 2)  # (3, C, 4)
        moved = next_cell != np.arange(n_cells)[None, :, None]
        burn = moved[:, None] if config.fuel_limit else 0  # no fuel limit: moves are free
        fuel = np.arange(1, f_max + 1)[None, :, None, None] - burn  # (3, F, C, 4)
        station = grid.fuel.reshape(-1)[next_cell][:, None]
        refuel = station & (fuel < f_max)
        fuel = np.where(station, f_max, fuel)
        probs = outcome_probs(config.p_act)[1]
        base = config.r_move + config.r_refuel * refuel
        return cls(
            config=config,
            next_state=fuel * n_cells + next_cell[:, None],
            expected_base=np.tensordot(probs, base, axes=1),
            probs=probs,
        )

    @functools.cached_property
    def _transition(self) -> tuple[sparse.csr_matrix, np.ndarray]:
        """``next_state`` and ``probs`` as one sparse (4 F C, (F+1) C) matrix, rows in move-major
        order (a, f, c), each row's three outcomes kept apart and in order (duplicates are not
        summed), with ``expected_base`` in the same order: ``backup``'s operands."""
        f_max, n_cells = self.next_state.shape[1:3]
        rows = 4 * f_max * n_cells
        columns = self.next_state.transpose(3, 1, 2, 0).reshape(-1)  # (a, f, c, outcome)
        matrix = sparse.csr_matrix(
            (np.tile(self.probs, rows), columns, np.arange(0, 3 * rows + 1, 3)),
            shape=(rows, (f_max + 1) * n_cells),
        )
        return matrix, self.expected_base.transpose(2, 0, 1).reshape(-1, 1)

    def backup(self, arrive: np.ndarray) -> np.ndarray:
        """(F, C, 4, K) expected value of each move, given arrival values ``arrive``
        (((F+1) C, K): what landing on each flat (fuel, cell) is worth): ``probs[0] *
        arrive[next_state[0]] + probs[1] * ... + probs[2] * ... + expected_base``, summed in
        that order by one sparse product. The result is a view of a (4, F, C, K) array, so
        that the max over the moves reduces over its outer axis."""
        matrix, base = self._transition
        f_max, n_cells = self.next_state.shape[1:3]
        out = matrix @ arrive
        out += base  # in place: a second (4 F C, K) array would cost more than the sum
        return out.reshape(4, f_max, n_cells, arrive.shape[1]).transpose(1, 2, 0, 3)

    def _induction(self, packets, dests, carry_dests, carry_of_task, choose):
        """Backward induction; ``choose(t, q0, q1)`` turns the (F, C, 4, .) move values of
        each phase into state values (F, C, .) at step t. The carrying phase runs over the
        columns ``carry_dests`` (U,), task k using column ``carry_of_task[k]``."""
        cfg = self.config
        n_cells, f_max, gamma = cfg.grid.n_cells, cfg.f_max, cfg.gamma
        n_tasks, n_carry = len(packets), len(carry_dests)
        # The flat (fuel, cell) rows of each column's delivery point (packet), at every fuel
        # level, with their columns: the only arrivals that are not the discounted value.
        levels = np.arange(f_max + 1)[:, None] * n_cells
        dest_rows, pick_rows = (
            (levels + cells[None]).reshape(-1) for cells in (carry_dests, packets)
        )
        dest_cols, pick_cols = (np.tile(np.arange(u), f_max + 1) for u in (n_carry, n_tasks))
        pick_carry = carry_of_task[pick_cols]
        # Values over flat (fuel, cell) x task; fuel 0 (stuck) keeps ``stranded`` throughout.
        v0 = np.zeros(((f_max + 1) * n_cells, n_tasks))
        v1 = np.zeros(((f_max + 1) * n_cells, n_carry))
        v0[:n_cells] = v1[:n_cells] = self.stranded
        delivered = cfg.r_deliver
        if self.after_delivery is not None:
            delivered = (cfg.r_deliver + gamma * self.after_delivery)[dest_rows]
        for t in range(cfg.horizon - 1, -1, -1):
            # What arriving somewhere is worth: a delivery ends the drone's task (then only the
            # state it delivers in counts), a pick-up switches it to the carrying phase.
            arrive1 = gamma * v1
            arrive0 = gamma * v0
            arrive0[pick_rows, pick_cols] = cfg.r_pick + arrive1[pick_rows, pick_carry]
            arrive1[dest_rows, dest_cols] = delivered
            value0, value1 = choose(t, self.backup(arrive0), self.backup(arrive1))
            v1[n_cells:] = value1.reshape(-1, n_carry)
            v0[n_cells:] = value0.reshape(-1, n_tasks)
        values = np.stack([v0, v1[:, carry_of_task]]).reshape(2, f_max + 1, n_cells, n_tasks)
        return values.transpose(3, 0, 1, 2)

    def optimal(
        self, packets, destinations, with_policy: bool = False, on_start=None
    ) -> SingleAgentSolution:
        """Optimal values (and with ``with_policy`` an optimal time-dependent policy table) for
        tasks given as flat cells ``packets[k]``, ``destinations[k]``. ``on_start(q0, q1)``,
        if given, sees the (F, C, 4, K) move values of both phases at t = 0, in task order."""
        cfg = self.config
        packets, dests = task_cells(packets, destinations, cfg.grid)
        unique_dests, dest_of_task = np.unique(dests, return_inverse=True)
        policy = None
        if with_policy:
            shape = (cfg.horizon, 2, cfg.f_max + 1, cfg.grid.n_cells, len(packets))
            policy = np.zeros(shape, np.int8)

        def best(t, q0, q1):
            if policy is not None:
                policy[t, 0, 1:] = q0.argmax(axis=2) + 1
                policy[t, 1, 1:] = q1.argmax(axis=2)[..., dest_of_task] + 1
            if t == 0 and on_start is not None:
                on_start(q0, q1[..., dest_of_task])
            return q0.max(axis=2), q1.max(axis=2)

        values = self._induction(packets, dests, unique_dests, dest_of_task, best)
        if policy is not None:
            policy = np.ascontiguousarray(policy.transpose(4, 0, 1, 2, 3))
        return SingleAgentSolution(cfg, packets, dests, values, policy)

    def q_values(self, packets, destinations, table=None) -> np.ndarray:
        """(K, 2, F, C, 4) Q-values at t = 0 of the four moves from every active
        (phase, fuel >= 1, cell) of each task: ``q[k, phase, f - 1, c, a - 1]``, of the optimal
        policy, or with ``table`` (``evaluate``'s format) of that policy: the move's expected
        return when the policy is followed afterwards. The optimum depends on t through the
        horizon; at t = 0 it is the value of a whole episode ahead."""
        first: dict = {}

        def at_start(q0, q1):
            first["q"] = (q0, q1)

        if table is None:
            self.optimal(packets, destinations, on_start=at_start)
        else:
            self.evaluate(packets, destinations, table, on_start=at_start)
        q0, q1 = first["q"]  # (F, C, 4, K) and (F, C, 4, K) in task order
        return np.ascontiguousarray(np.stack([q0, q1]).transpose(4, 0, 1, 2, 3))

    def uniform_random(self, packets, destinations) -> SingleAgentSolution:
        """The exact values of the uniformly random policy (each of the four moves with
        probability 1/4 while flying: ``dronelib.env.rollout.RandomPolicy``), the floor of a
        normalized score."""
        cfg = self.config
        packets, dests = task_cells(packets, destinations, cfg.grid)
        unique_dests, dest_of_task = np.unique(dests, return_inverse=True)

        def mean(t, q0, q1):
            return q0.mean(axis=2), q1.mean(axis=2)

        values = self._induction(packets, dests, unique_dests, dest_of_task, mean)
        return SingleAgentSolution(cfg, packets, dests, values, None)

    def evaluate(
        self, packets, destinations, table, on_start=None, noop_moves_randomly: bool = False
    ) -> SingleAgentSolution:
        """The exact values of the policy ``table`` (module docstring: (K, 2, F+1, C) or
        (K, T, 2, F+1, C) actions) on tasks given as flat cells; ``on_start`` as in
        ``optimal``. ``noop_moves_randomly``: a do-nothing (0) where the drone has fuel is
        allowed and means one of the four moves uniformly at random, as
        ``DeliveryGymEnv(invalid_action="random")`` replaces that forbidden action."""
        cfg = self.config
        packets, dests = task_cells(packets, destinations, cfg.grid)
        table = np.asarray(table)
        f1, n_cells, k = cfg.f_max + 1, cfg.grid.n_cells, len(packets)
        timed = table.ndim == 5
        expected = (k, cfg.horizon, 2, f1, n_cells) if timed else (k, 2, f1, n_cells)
        if table.shape != expected:
            raise ValueError(f"table must have shape {expected}, got {table.shape}")
        moves = table[..., 1:, :].astype(np.int64) - 1  # (K, [T,] 2, F, C) move index 0..3
        lowest = -1 if noop_moves_randomly else 0
        if moves.min(initial=0) < lowest or moves.max(initial=0) > 3:
            raise ValueError("table must hold moves 1..4 wherever the drone has fuel")
        moves = np.moveaxis(moves, 0, -1)[..., None, :]  # ([T,] 2, F, C, 1, K)
        # The carrying phase: one column per distinct (delivery point, carrying table).
        carrying = moves[:, 1] if timed else moves[1]
        rows = np.moveaxis(carrying, -1, 0).reshape(k, -1).astype(np.uint8)
        keyed = np.ascontiguousarray(np.concatenate([dests[:, None].view(np.uint8), rows], 1))
        # Each row as one opaque byte string: a cheap sort even for time-dependent tables.
        keys = keyed.view(np.dtype((np.void, keyed.shape[1])))[:, 0]
        _, first, carry_of_task = np.unique(keys, return_index=True, return_inverse=True)
        carry = carrying[..., first]
        before = moves[:, 0] if timed else moves[0]

        # Flat index of each (fuel, cell, column) in one move's plane of backup's array.
        offsets0, offsets1 = (
            np.arange(cfg.f_max * n_cells * u).reshape(cfg.f_max, n_cells, u)
            for u in (k, len(first))
        )

        def plan(m, offsets):
            # q is backup's (F, C, 4, U) view of a contiguous (4, F, C, U) array: one flat
            # gather from that array copies the same values as a take_along_axis over the
            # view's strided move axis, several times faster. Returns the gather's indices
            # and the states whose do-nothing (-1) means a uniform move (None: there are none).
            moves = m[:, :, 0]
            noop = moves < 0 if noop_moves_randomly else None
            if noop is not None and not noop.any():
                noop = None
            return np.maximum(moves, 0) * offsets.size + offsets, noop

        # A time-independent table gathers the same states at every step: planned once.
        plans = None if timed else (plan(before, offsets0), plan(carry, offsets1))

        def follow(t, q0, q1):
            if t == 0 and on_start is not None:
                on_start(q0, q1[..., carry_of_task.ravel()])
            plan0, plan1 = plans or (plan(before[t], offsets0), plan(carry[t], offsets1))
            return take(q0, *plan0), take(q1, *plan1)

        def take(q, index, noop):
            taken = q.transpose(2, 0, 1, 3).reshape(-1).take(index)  # no copy of backup's view
            if noop is not None:
                taken = np.where(noop, q.mean(axis=2), taken)
            return taken

        values = self._induction(packets, dests, dests[first], carry_of_task.ravel(), follow)
        return SingleAgentSolution(cfg, packets, dests, values, None)


def solve_single_agent(
    config: DeliveryConfig, packets, destinations, with_policy: bool = False
) -> SingleAgentSolution:
    """``SingleDroneModel.of(config).optimal(packets, destinations, with_policy)``."""
    return SingleDroneModel.of(config).optimal(packets, destinations, with_policy)
