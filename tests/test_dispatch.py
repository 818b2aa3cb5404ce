"""Continuous operation (issue #13): shared cells, ``DeliveryEnv.assign_tasks`` and the
dispatch simulator of ``dronelib.assign.dispatch``."""

from __future__ import annotations

import hashlib
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dronelib.assign.dispatch import (
    DELIVERED,
    IN_FLIGHT,
    WAITING,
    ExactPolicy,
    ExactTables,
    greedy_nearest,
    hungarian_myopic,
    simulate,
)
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.moves import NOOP
from dronelib.env.rollout import RandomPolicy
from dronelib.solve.exact import exact_value_matrix
from dronelib.solve.table_policy import TablePolicy

N_FREE_5X5 = 24  # delivery_5x5: one blocked cell


def idle_env(config: DeliveryConfig, batch: int, seed: int) -> DeliveryEnv:
    """An env whose drones have all delivered (idle where they start), as ``simulate`` starts."""
    env = DeliveryEnv(config, batch, seed=seed)
    env.picked[:] = True
    env.delivered[:] = True
    return env


# ------------------------------------------------------------------------------ shared cells
def test_too_few_cells_names_shared_cells():
    with pytest.raises(ValueError, match="n_agents=40 needs 120 distinct free cells") as err:
        DeliveryConfig(map="delivery_5x5", n_agents=40)
    assert f"the map has {N_FREE_5X5}; pass shared_cells=True" in str(err.value)


def test_shared_cells_is_checked():
    with pytest.raises(ValueError, match="shared_cells must be True or False"):
        DeliveryConfig(map="delivery_5x5", shared_cells="yes")
    with pytest.raises(ValueError, match="shared_cells=True still needs 3 free cells"):
        DeliveryConfig(map="..\n##", shared_cells=True)
    DeliveryConfig(map="...\n###", n_agents=5, shared_cells=True)  # 3 free cells are enough


def test_shared_cells_reset_many_drones():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=40, shared_cells=True)
    env = DeliveryEnv(cfg, batch_size=32, seed=3)
    for _ in range(3):
        start, packet, dest = env.cell, env.task_packet, env.task_dest
        for cells in (start, packet, dest):
            assert cfg.grid.check_flat("cells", cells).shape == (32, 40)
        assert (start != packet).all() and (start != dest).all() and (packet != dest).all()
        # 40 starts on 24 free cells must share; packets and destinations too
        assert all(len(np.unique(row)) < 40 for row in start)
        assert (env.fuel == cfg.f_max).all() and not env.picked.any() and not env.delivered.any()
        env.reset(mask=np.arange(32) % 2 == 0)
    # explicit cells keep the per-drone check a shared fleet needs: a packet off its delivery point
    xy = np.zeros((40, 2), np.int64)
    with pytest.raises(ValueError, match="a packet needs its own delivery point"):
        env.reset(starts=xy, packets=xy + [1, 0], destinations=xy + [1, 0])
    env.reset(starts=xy, packets=xy + [1, 0], destinations=xy + [2, 0])  # shared across drones
    assert (env.cell == 0).all()


def test_shared_cells_draws_are_uniform():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=6, shared_cells=True)
    env = DeliveryEnv(cfg, batch_size=4000, seed=11)
    free = cfg.grid.free_cells[:, 1] * cfg.grid.width + cfg.grid.free_cells[:, 0]
    draws = 4000 * 6
    for cells in (env.cell, env.task_packet, env.task_dest):
        counts = np.bincount(cells.ravel(), minlength=cfg.grid.n_cells)[free]
        assert np.abs(counts / (draws / N_FREE_5X5) - 1).max() < 0.1  # about 6 sd
    # given its start, a drone's packet is uniform over the other cells
    at = env.task_packet[env.cell == free[0]]
    counts = np.bincount(at, minlength=cfg.grid.n_cells)[free]
    assert counts[0] == 0 and counts[1:].min() > 0.5 * len(at) / (N_FREE_5X5 - 1)


def state_digest(args: dict) -> str:
    env = DeliveryEnv(DeliveryConfig(**args), 64, seed=1)
    first = env.state()
    env.reset(mask=np.arange(64) % 3 == 0)
    return hashlib.sha256(first.tobytes() + env.state().tobytes()).hexdigest()[:16]


@pytest.mark.parametrize(
    "args, digest",
    [  # recorded before shared_cells existed
        (dict(n_agents=3), "5bae304ad3644740"),
        (dict(map="delivery_5x5", n_agents=8), "fc42208216472d2d"),
        (dict(n_agents=1), "b3a74fee155842a7"),
    ],
)
def test_default_draws_unchanged(args, digest):
    assert state_digest(args) == digest
    assert state_digest(dict(args, shared_cells=False)) == digest


# ------------------------------------------------------------------------------ assign_tasks
def test_assign_tasks_sets_a_new_task():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=2, p_act=1.0, shared_cells=True)
    env = DeliveryEnv(cfg, 2, seed=0)
    start = np.array([[0, 0], [4, 4]])
    env.reset(starts=start, packets=[[0, 1], [4, 3]], destinations=[[0, 2], [4, 2]])
    env.picked[:] = True
    env.delivered[:] = True
    env.fuel[1, 0] = 4
    env.t[:] = 7
    before = env.get_state()
    assert env.idle().all()
    # drone 0 of episode 1 at (0, 0): packet to the right, delivery two further on
    env.assign_tasks([1], [0], [1], [3])
    after = env.get_state()
    for name in ("cell", "fuel", "t"):
        assert np.array_equal(after[name], before[name]), name
    assert env.task_packet[1, 0] == 1 and env.task_dest[1, 0] == 3
    assert not env.picked[1, 0] and not env.delivered[1, 0]
    assert env.idle().sum() == 3 and env.active()[1, 0]
    assert env.state()[1, 0].tolist() == [0, 0, 4, 1, 0, 3, 0]
    # it flies right three times (p_act = 1): pick-up on (1, 0), delivery on (3, 0)
    actions = np.zeros((2, 2), np.int64)
    actions[1, 0] = 4
    rewards = [env.step(actions)[0][1] for _ in range(3)]
    assert np.allclose(rewards, [-0.04 + 0.1, -0.04, -0.04 + 1.0])
    assert env.delivered[1, 0] and env.cell[1, 0] == 3 and env.fuel[1, 0] == 1
    assert env.idle()[1, 0] and env.t[1] == 10


def bad_calls():
    ok = dict(episodes=[0], agents=[1], packets=[7], destinations=[8])  # flat 6 is blocked
    return [
        (dict(ok, episodes=[[0]]), "episodes must be a 1-D integer array"),
        (dict(ok, agents=[1.0]), "agents must be a 1-D integer array"),
        (dict(ok, destinations=[7, 8]), "differ in length"),
        (dict(ok, episodes=[2]), r"episodes must be in \[0, 2\)"),
        (dict(ok, agents=[-1]), r"agents must be in \[0, 3\)"),
        (dict(ok, packets=[6]), r"packets\[0\] = 6 is not a free cell"),
        (dict(ok, destinations=[25]), r"destinations\[0\] = 25 is not a free cell"),
        (dict(ok, destinations=[7]), r"packets\[0\] = destinations\[0\] = 7"),
        (
            dict(episodes=[0, 1, 0], agents=[1, 1, 1], packets=[7, 7, 9], destinations=[8] * 3),
            "drone 1 of episode 0 is named more than once",
        ),
        (dict(ok, agents=[0]), "drone 0 of episode 0 has not delivered its packet yet"),
        (dict(ok, agents=[2]), "drone 2 of episode 0 is out of fuel"),
        (dict(ok, packets=[0]), r"packets\[0\] = 0 is the cell drone 1 of episode 0 stands on"),
    ]


@pytest.mark.parametrize("kwargs, message", bad_calls())
def test_assign_tasks_refuses_bad_input(kwargs, message):
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=3, shared_cells=True)
    env = DeliveryEnv(cfg, 2, seed=0)
    zero = np.zeros((3, 2), np.int64)
    env.reset(starts=zero, packets=zero + [0, 1], destinations=zero + [0, 2])
    env.picked[:, 1:] = env.delivered[:, 1:] = True
    env.fuel[:, 2] = 0
    before = env.get_state()
    with pytest.raises(ValueError, match=message):
        env.assign_tasks(**kwargs)
    after = env.get_state()
    assert all(np.array_equal(after[k], before[k]) for k in before if k != "rng")


def test_assign_tasks_empty_call_is_a_no_op():
    env = idle_env(DeliveryConfig(map="delivery_5x5", n_agents=2), 2, seed=0)
    before = env.get_state()
    env.assign_tasks([], [], [], [])
    assert all(np.array_equal(env.get_state()[k], before[k]) for k in before if k != "rng")


@st.composite
def operations(draw):
    spec = draw(st.sampled_from(["delivery_5x5", "delivery_10x10", "...\n.F.\n.#."]))
    cfg = DeliveryConfig(
        map=spec,
        n_agents=draw(st.integers(1, 4)),
        f_max=draw(st.integers(1, 6)),
        p_act=draw(st.sampled_from([0.0, 0.8, 1.0])),
        horizon=draw(st.integers(1, 10)),
        fuel_limit=draw(st.booleans()),
        shared_cells=True,
    )
    return cfg, draw(st.integers(1, 3)), draw(st.integers(1, 40)), draw(st.integers(0, 2**32 - 1))


@settings(max_examples=60, deadline=None)
@given(operations(), st.sampled_from([0.2, 0.6, 1.0]))
def test_random_steps_and_assignments_keep_the_rules(op, p_assign):
    """Random assignments to random idle drones between random steps: the fuel rules hold,
    and every packet handed out is in flight or delivered, delivered once, by its drone."""
    cfg, batch, n_steps, seed = op
    rng = np.random.default_rng(seed)
    env = DeliveryEnv(cfg, batch, seed=seed)
    free = cfg.grid.free_cells[:, 1] * cfg.grid.width + cfg.grid.free_cells[:, 0]
    station = cfg.grid.fuel.reshape(-1)
    holder = np.full((batch, cfg.n_agents), -1)  # the packet each drone flies (-1: first task)
    status = []  # per handed-out packet: IN_FLIGHT or DELIVERED
    for _ in range(n_steps):
        idle = np.argwhere(env.idle() & (rng.random(env.idle().shape) < p_assign))
        if len(idle):
            packet = rng.choice(free, size=len(idle))
            dest = rng.choice(free, size=len(idle))
            ok = (packet != dest) & (packet != env.cell[idle[:, 0], idle[:, 1]])
            e, a = idle[ok, 0], idle[ok, 1]
            env.assign_tasks(e, a, packet[ok], dest[ok])
            holder[e, a] = np.arange(len(status), len(status) + ok.sum())
            status += [IN_FLIGHT] * int(ok.sum())
            assert not env.delivered[e, a].any() and not env.picked[e, a].any()
        cell, fuel, delivered = env.cell.copy(), env.fuel.copy(), env.delivered.copy()
        actions = np.where(env.active(), rng.integers(1, 5, size=cell.shape), NOOP)
        env.step(actions)
        moved = env.cell != cell
        burn = moved if cfg.fuel_limit else 0
        expect = np.where(station[env.cell], cfg.f_max, fuel - burn)
        assert np.array_equal(env.fuel, expect) and (env.fuel >= 0).all()
        assert not (moved & ((fuel == 0) | delivered)).any()  # idle or stuck drones stay
        done = env.delivered & ~delivered
        assert (env.cell[done] == env.task_dest[done]).all()
        for b, i in np.argwhere(done):
            if holder[b, i] >= 0:
                assert status[holder[b, i]] == IN_FLIGHT  # never delivered twice
                status[holder[b, i]] = DELIVERED
                holder[b, i] = -1
        assert (env.delivered >= delivered).all()  # only assign_tasks clears it
    # none lost: each in-flight packet is still its drone's task, not yet delivered
    flying = [k for k, s in enumerate(status) if s == IN_FLIGHT]
    assert sorted(holder[holder >= 0].tolist()) == flying
    assert not env.delivered[holder >= 0].any()


# ------------------------------------------------------------------------------ dispatchers
def test_exact_tables_match_the_exact_references():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=3)
    env = DeliveryEnv(cfg, 4, seed=5)
    tables = ExactTables(cfg)
    rows = tables.rows(env.task_packet, env.task_dest)
    full = tables.values[rows[:, None, :], 0, cfg.f_max, env.cell[:, :, None]]  # (B, i, j)
    expect = exact_value_matrix(cfg, env.cell, env.task_packet, env.task_dest)
    assert np.allclose(full, expect)
    n = tables.n_solved
    assert np.array_equal(tables.rows(env.task_packet, env.task_dest), rows)
    assert tables.n_solved == n  # cached
    table = TablePolicy.optimal(cfg, env.task_packet, env.task_dest)
    assert np.array_equal(ExactPolicy(tables).act(env), table.act(env))  # t = 0


def test_greedy_nearest_pairs_closest_first():
    cfg = DeliveryConfig(map="delivery_5x5")
    tables = ExactTables(cfg)
    # drones at (0, 0) and (4, 0); packets at (3, 0), (0, 1), (0, 0)
    drones, packets = greedy_nearest([0, 4], [5, 5], [3, 5, 0], [9, 9, 9], tables)
    assert drones.tolist() == [0, 1] and packets.tolist() == [1, 0]
    # a packet on the drone's own cell is never handed to it
    drones, packets = greedy_nearest([0], [5], [0], [9], tables)
    assert drones.size == packets.size == 0


def test_hungarian_exact_maximizes_the_exact_value():
    cfg = DeliveryConfig(map="delivery_5x5")
    tables = ExactTables(cfg)
    idle, fuel = np.array([0, 24, 12]), np.array([5, 2, 1])
    packets, dests = np.array([1, 23, 20, 12]), np.array([2, 22, 4, 0])
    drones, chosen = hungarian_myopic(idle, fuel, packets, dests, tables)
    values = tables.values[tables.rows(packets, dests)[None], 0, fuel[:, None], idle[:, None]]
    values[2, 3] = -np.inf  # drone 2 stands on packet 3
    assert np.unique(drones).size == drones.size and np.unique(chosen).size == chosen.size
    assert (values[drones, chosen] > 0).all()
    best = 0.0  # brute force over every partial matching
    for perm in itertools.permutations(range(4), 3):
        for use in itertools.product([False, True], repeat=3):
            v = [values[i, perm[i]] for i in range(3) if use[i]]
            best = max(best, sum(v))
    assert np.isclose(values[drones, chosen].sum(), best)


# ------------------------------------------------------------------------------ simulator
class CheckingPolicy:
    """Flies ``inner`` (random moves by default); checks between consecutive calls (one step
    apart, with any assignments in between) that fuel follows the rules and that idle or stuck
    drones stayed where they were."""

    def __init__(self, seed, inner=None):
        self.inner = RandomPolicy(seed) if inner is None else inner
        self.last = None
        self.calls = 0

    def act(self, env):
        if self.last is not None:
            cell, fuel, delivered = self.last
            cfg = env.config
            expect = np.where(
                cfg.grid.fuel.reshape(-1)[env.cell], cfg.f_max, fuel - (env.cell != cell)
            )
            assert np.array_equal(env.fuel, expect) and (env.fuel >= 0).all()
            assert (env.cell == cell)[delivered | (fuel == 0)].all()
        self.last = (env.cell.copy(), env.fuel.copy(), env.delivered.copy())
        self.calls += 1
        return self.inner.act(env)


def random_dispatch(seed, replan=False):
    rng = np.random.default_rng(seed)

    def dispatch(idle_cells, idle_fuel, packet_cells, dest_cells, tables):
        k = min(len(idle_cells), len(packet_cells), int(rng.integers(0, 3)))
        drones = rng.permutation(len(idle_cells))[:k]
        packets = rng.permutation(len(packet_cells))[:k]
        ok = idle_cells[drones] != packet_cells[packets]
        return drones[ok], packets[ok]

    dispatch.replan = replan
    return dispatch


TABLES = ExactTables(DeliveryConfig(map="delivery_5x5", f_max=4, shared_cells=True))


@settings(max_examples=30, deadline=None)
@given(
    st.integers(1, 4),
    st.integers(1, 3),
    st.sampled_from([0.0, 0.1, 0.5, 2.0]),
    st.integers(1, 3),
    st.integers(0, 2**32 - 1),
    st.booleans(),
    st.booleans(),
)
def test_simulator_accounts_for_every_packet(n_agents, batch, rate, every, seed, exact, replan):
    """With or without re-plans (a re-plan takes back packets not picked up yet)."""
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=n_agents, f_max=4)
    inner = ExactPolicy(TABLES) if exact else None  # exact: many deliveries, random: few
    policy = CheckingPolicy(seed, inner)
    dispatch = random_dispatch(seed, replan)
    r = simulate(cfg, batch, 30, rate, dispatch, policy, every=every, seed=seed)
    assert (r.replanned == 0).all() or replan
    assert np.array_equal(r.arrived, r.waiting + r.in_flight + r.delivered)
    assert r.arrived.sum() == len(r.packet_status)
    status = r.packet_status
    assigned = r.packet_drone >= 0
    assert np.array_equal(assigned, status != WAITING)
    assert np.array_equal(r.packet_assigned >= 0, assigned)
    assert np.array_equal(r.packet_delivered >= 0, status == DELIVERED)
    assert (r.packet_assigned[assigned] % every == 0).all()
    assert (r.packet_arrived[assigned] <= r.packet_assigned[assigned]).all()
    done = status == DELIVERED
    assert (r.packet_delivered[done] > r.packet_assigned[done]).all()
    assert policy.calls == 30
    # no packet served twice, none dropped: a drone holds one packet at a time, delivering it
    # before it takes the next
    for b, i in {
        (int(b), int(i))
        for b, i in zip(r.packet_episode[assigned], r.packet_drone[assigned], strict=True)
    }:
        mine = np.flatnonzero(assigned & (r.packet_episode == b) & (r.packet_drone == i))
        mine = mine[np.argsort(r.packet_assigned[mine], kind="stable")]
        assert (status[mine[:-1]] == DELIVERED).all()
        assert (r.packet_delivered[mine[:-1]] <= r.packet_assigned[mine[1:]]).all()
    # in flight: exactly one per drone at most, and it is that drone's current task
    state = r.final_state
    flying = np.flatnonzero(status == IN_FLIGHT)
    holders = r.packet_episode[flying] * n_agents + r.packet_drone[flying]
    assert np.unique(holders).size == holders.size
    e, a = r.packet_episode[flying], r.packet_drone[flying]
    assert np.array_equal(state["task_packet"][e, a], r.packet_cell[flying])
    assert np.array_equal(state["task_dest"][e, a], r.packet_dest[flying])
    assert not state["delivered"][e, a].any()
    assert np.array_equal(r.lost, (state["fuel"] == 0).sum(axis=1))
    waits = np.full(batch, np.nan)
    for b in range(batch):
        mine = done & (r.packet_episode == b)
        if mine.any():
            waits[b] = np.mean(r.packet_delivered[mine] - r.packet_arrived[mine])
    assert np.allclose(r.mean_delivery_time, waits, equal_nan=True)
    assert np.allclose(r.deliveries_per_100, 100 * r.delivered / 30)


def test_simulator_refuses_bad_dispatch_output():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=2)

    def twice(idle_cells, idle_fuel, packet_cells, dest_cells, tables):
        return np.array([0, 0]), np.array([0, 0])

    with pytest.raises(ValueError, match="each index at most once"):
        simulate(cfg, 2, 20, 2.0, twice, seed=0)
    with pytest.raises(ValueError, match="dispatch must be one of"):
        simulate(cfg, 2, 20, 2.0, "nearest", seed=0)
    with pytest.raises(ValueError, match="rate must be"):
        simulate(cfg, 2, 20, -1.0, seed=0)


def test_exact_dispatch_delivers_and_is_no_worse_than_greedy():
    """delivery_5x5, 4 drones, 0.05 packets per step, 100 steps, 3 seeds x 16 episodes: the
    exact dispatcher (Hungarian on exact values from the current fuel) delivers at least as
    many packets in total as greedy nearest, and loses fewer drones to fuel."""
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=4)
    tables = ExactTables(cfg.with_(shared_cells=True))
    greedy = [simulate(cfg, 16, 100, 0.05, greedy_nearest, seed=s, tables=tables) for s in range(3)]
    exact = [
        simulate(cfg, 16, 100, 0.05, hungarian_myopic, seed=s, tables=tables) for s in range(3)
    ]
    for g, h in zip(greedy, exact, strict=True):
        assert np.array_equal(g.arrived, h.arrived)  # the same packets arrive
        assert h.delivered.sum() > 0 and (h.mean_delivery_time[h.delivered > 0] >= 1).all()
    assert sum(h.delivered.sum() for h in exact) >= sum(g.delivered.sum() for g in greedy)
    assert sum(h.lost.sum() for h in exact) <= sum(g.lost.sum() for g in greedy)


def test_recorded_states_and_the_queue_agree_with_the_log():
    cfg = DeliveryConfig("delivery_5x5", n_agents=3)
    plain = simulate(cfg, 2, 30, 0.3, dispatch="greedy_nearest", seed=4)
    result = simulate(cfg, 2, 30, 0.3, dispatch="greedy_nearest", seed=4, record=True)
    assert len(result.states) == 31 and plain.states is None
    np.testing.assert_array_equal(result.delivered, plain.delivered)  # recording changes nothing
    for episode in (0, 1):
        end = result.queue_at(30, episode)
        mine = result.packet_episode == episode
        assert end["waiting"].size == result.waiting[episode]
        assert end["delivered"].size == result.delivered[episode]
        assert end["in_flight"].size == result.in_flight[episode]
        assert end["lost"] == result.lost[episode]
        assert sum(result.queue_at(0, episode)[k].size for k in ("waiting", "in_flight")) == int(
            (mine & (result.packet_arrived == 0)).sum()
        )


def test_dispatch_explorer_plays_a_run():
    from dronelib.viz import widgets

    box = widgets.dispatch_explorer(DeliveryConfig("delivery_5x5", n_agents=3), 0.3, 20, seed=1)
    c = box.controls
    assert c["image"].value and "waiting" in c["status"].value
    c["step"].value = c["step"].max
    last = box.run["result"].queue_at(20)
    assert f"waiting <b>{last['waiting'].size}</b>" in c["status"].value
    assert c["dispatcher"].value == "greedy_nearest"
    c["dispatcher"].value = "hungarian_myopic"
    assert c["step"].value == 0 and c["image"].value
    with pytest.raises(ValueError, match="dispatchers"):
        widgets.dispatch_explorer(dispatchers={})
