"""The batched delivery env against a plain per-drone reference of STUDY.md / paper 4.1.3, eq. 19.

The reference below is written from the text only: Python loops over episodes and drones,
(x, y) coordinates, its own map reading and move logic; it shares nothing with dronelib but the
random draws. A draw ``u < p_act`` keeps the intended move, the next ``(1 - p_act) / 2`` takes
the first perpendicular move (up/down drift left first, then right; left/right drift up first,
then down), the rest the second.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import (
    encode,
    hot_slots,
    obs_size,
    onehot_observation,
    onehot_size,
    raw_observation,
)
from dronelib.env.maps import TEMPLATES

R_DELIVER, R_PICK, R_REFUEL, R_MOVE = 1.0, 0.1, 0.05, -0.04
STEP = {1: (0, -1), 2: (0, 1), 3: (-1, 0), 4: (1, 0)}  # up, down, left, right; row 0 on top
DRIFT = {1: (3, 4), 2: (3, 4), 3: (1, 2), 4: (1, 2)}  # first, second perpendicular move


# ------------------------------------------------------------------------------ reference
class RefMap:
    """Blocked cells and fuel stations read straight from the map text."""

    def __init__(self, text: str):
        rows = [r.strip() for r in text.strip().splitlines() if r.strip()]
        self.height, self.width = len(rows), len(rows[0])
        self.blocked = {(x, y) for y, r in enumerate(rows) for x, s in enumerate(r) if s == "#"}
        self.fuel = {(x, y) for y, r in enumerate(rows) for x, s in enumerate(r) if s == "F"}

    def free(self, x: int, y: int) -> bool:
        return 0 <= x < self.width and 0 <= y < self.height and (x, y) not in self.blocked


class RefDrone:
    def __init__(self, row):
        self.x, self.y, self.f, px, py, dx, dy = (int(v) for v in row)
        self.packet, self.dest = (px, py), (dx, dy)
        self.picked = self.delivered = False

    def active(self) -> bool:
        return not self.delivered and self.f > 0

    def allowed(self) -> list[int]:
        return [1, 2, 3, 4] if self.active() else [0]

    def state(self) -> list[int]:
        p = (-1, -1) if self.picked else self.packet
        d = (-1, -1) if self.delivered else self.dest
        return [self.x, self.y, self.f, *p, *d]


class RefEpisode:
    """One episode of n drones, stepped drone by drone."""

    def __init__(self, grid: RefMap, rows, f_max: int, p_act: float, horizon: int):
        self.grid, self.f_max, self.p_act, self.horizon = grid, f_max, p_act, horizon
        self.drones = [RefDrone(r) for r in rows]
        self.t = 0

    def step(self, actions, draws):
        terms = {"deliver": [], "pick": [], "refuel": [], "move": []}
        for drone, a, u in zip(self.drones, actions, draws, strict=True):
            a = int(a)
            if a not in drone.allowed():
                raise AssertionError("the reference was fed a forbidden action")
            r = dict.fromkeys(terms, 0.0)
            if a != 0:
                r["move"] = R_MOVE
                q = (1.0 - self.p_act) / 2.0
                if u < self.p_act:
                    real = a
                elif u < self.p_act + q:
                    real = DRIFT[a][0]
                else:
                    real = DRIFT[a][1]
                nx, ny = drone.x + STEP[real][0], drone.y + STEP[real][1]
                if self.grid.free(nx, ny):
                    drone.x, drone.y = nx, ny
                    drone.f -= 1
                if (drone.x, drone.y) in self.grid.fuel:
                    if drone.f < self.f_max:
                        r["refuel"] = R_REFUEL
                    drone.f = self.f_max
                if not drone.picked and (drone.x, drone.y) == drone.packet:
                    drone.picked = True
                    r["pick"] = R_PICK
                elif drone.picked and (drone.x, drone.y) == drone.dest:
                    drone.delivered = True
                    r["deliver"] = R_DELIVER
            for k in terms:
                terms[k].append(r[k])
        self.t += 1
        done = [not d.active() for d in self.drones]
        terminated = all(done)
        truncated = self.t >= self.horizon and not terminated
        return terms, terminated, truncated, done

    def state(self):
        return [d.state() for d in self.drones]


def toward(drone: RefDrone, rng) -> int:
    """A move that brings the drone closer to its current target (packet, then destination)."""
    tx, ty = drone.dest if drone.picked else drone.packet
    options = []
    if ty < drone.y:
        options.append(1)
    if ty > drone.y:
        options.append(2)
    if tx < drone.x:
        options.append(3)
    if tx > drone.x:
        options.append(4)
    return int(rng.choice(options)) if options else int(rng.integers(1, 5))


# ------------------------------------------------------------------------------ strategies
@st.composite
def random_map_texts(draw, n_agents: int):
    width, height = draw(st.integers(2, 6)), draw(st.integers(2, 5))
    while width * height < 3 * n_agents:
        width += 1
    p_block = draw(st.sampled_from([0.0, 0.2, 0.4]))
    p_fuel = draw(st.sampled_from([0.0, 0.1, 0.3]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    u = rng.random((height, width))
    grid = np.where(u < p_block, "#", np.where(u > 1 - p_fuel, "F", "."))
    blocked = np.argwhere(grid.reshape(-1) == "#")[:, 0]
    missing = 3 * n_agents - (grid.size - blocked.size)
    if missing > 0:  # free just enough blocked cells
        grid.reshape(-1)[blocked[:missing]] = "."
    return "\n".join("".join(r) for r in grid)


@st.composite
def scenarios(draw):
    n_agents = draw(st.integers(1, 3))
    kind = draw(st.sampled_from(["delivery_5x5", "delivery_10x10", "random", "random"]))
    text = TEMPLATES[kind][0] if kind in TEMPLATES else draw(random_map_texts(n_agents))
    spec = kind if kind in TEMPLATES else text
    if kind == "delivery_10x10":
        n_agents = draw(st.integers(1, 5))
    f_max = draw(st.integers(1, 8))
    p_act = draw(st.one_of(st.sampled_from([0.0, 0.8, 1.0]), st.floats(0.0, 1.0)))
    horizon = draw(st.integers(1, 40))
    batch = draw(st.integers(1, 5))
    seed = draw(st.integers(0, 2**32 - 1))
    cfg = DeliveryConfig(map=spec, n_agents=n_agents, f_max=f_max, p_act=p_act, horizon=horizon)
    return cfg, text, batch, seed


# ------------------------------------------------------------------------------ reference test
@settings(max_examples=300, deadline=None)
@given(scenarios(), st.sampled_from([0.0, 0.5, 0.9]))
def test_env_matches_plain_reference(scenario, greedy):
    cfg, text, batch, seed = scenario
    env = DeliveryEnv(cfg, batch_size=batch, seed=seed)
    rng = np.random.default_rng(seed ^ 0x5EED)
    grid = RefMap(text)
    start = env.state()
    refs = [RefEpisode(grid, start[b], cfg.f_max, cfg.p_act, cfg.horizon) for b in range(batch)]
    n = cfg.n_agents
    for _ in range(cfg.horizon):
        actions = np.zeros((batch, n), np.int64)
        for b, ref in enumerate(refs):
            for i, d in enumerate(ref.drones):
                if not d.active():
                    actions[b, i] = 0
                elif rng.random() < greedy:
                    actions[b, i] = toward(d, rng)
                else:
                    actions[b, i] = rng.integers(1, 5)
        expected_mask = np.zeros((batch, n, 5), bool)
        for b, ref in enumerate(refs):
            for i, d in enumerate(ref.drones):
                expected_mask[b, i, d.allowed()] = True
        assert np.array_equal(env.action_mask(), expected_mask)
        draws = rng.random((batch, n))
        reward, terminated, truncated, info = env.step(actions, draws=draws)
        for b, ref in enumerate(refs):
            terms, term, trunc, done = ref.step(actions[b], draws[b])
            assert env.state()[b].tolist() == ref.state()
            for k, v in terms.items():
                assert np.allclose(info[f"reward_{k}"][b], v), (k, b, ref.t)
            assert np.isclose(reward[b], sum(map(sum, terms.values())))
            assert bool(terminated[b]) == term and bool(truncated[b]) == trunc
            assert info["agent_done"][b].tolist() == done
            assert env.t[b] == ref.t
            for k, v in terms.items():
                if any(v):
                    event(f"reward_{k}")
            if term:
                event("terminated")
    assert truncated.any() or terminated.all()


def test_reference_on_hand_made_episode():
    """A scripted 1-drone episode on 5x5, checked against hand-computed numbers."""
    cfg = DeliveryConfig(map="delivery_5x5", f_max=3, horizon=10)
    env = DeliveryEnv(cfg)
    # start (2, 0), packet (2, 2) (below, via (2, 1)), fuel station (3, 2), destination (4, 2)
    env.reset(starts=[[2, 0]], packets=[[2, 2]], destinations=[[4, 2]])
    keep = np.zeros((1, 1))  # every draw keeps the intended move
    seen = []
    for a in [2, 2, 4, 4]:  # down, down (pick), right (station), right (deliver)
        r, term, trunc, info = env.step(np.array([[a]]), draws=keep)
        seen.append((env.state()[0, 0].tolist(), round(float(r[0]), 10), bool(term[0])))
    assert seen == [
        ([2, 1, 2, 2, 2, 4, 2], -0.04, False),
        ([2, 2, 1, -1, -1, 4, 2], round(0.1 - 0.04, 10), False),
        ([3, 2, 3, -1, -1, 4, 2], round(0.05 - 0.04, 10), False),
        ([4, 2, 2, -1, -1, -1, -1], round(1.0 - 0.04, 10), True),
    ]
    assert not trunc[0]
    assert env.action_mask()[0, 0].tolist() == [True, False, False, False, False]
    # drifts and a bump: start (0, 1), left drifts up to (0, 0), up drifts right to (1, 0)
    env.reset(starts=[[0, 1]], packets=[[4, 4]], destinations=[[4, 0]])
    env.step(np.array([[3]]), draws=np.array([[0.85]]))  # left drifts up first
    assert env.state()[0, 0, :3].tolist() == [0, 0, 2]
    env.step(np.array([[1]]), draws=np.array([[0.95]]))  # up drifts right second
    assert env.state()[0, 0, :3].tolist() == [1, 0, 1]
    r, *_ = env.step(np.array([[2]]), draws=np.array([[0.0]]))  # down into the block at (1, 1)
    assert env.state()[0, 0, :3].tolist() == [1, 0, 1] and np.isclose(r[0], -0.04)


# ------------------------------------------------------------------------------ properties
@settings(max_examples=80, deadline=None)
@given(scenarios())
def test_invariants_over_many_random_steps(scenario):
    cfg, _, batch, seed = scenario
    env = DeliveryEnv(cfg, batch_size=batch, seed=seed)
    rng = np.random.default_rng(seed + 7)
    blocked = cfg.grid.blocked
    for _ in range(3 * cfg.horizon + 5):
        before = env.state()
        was_delivered, was_empty = env.delivered.copy(), env.fuel == 0
        mask = env.action_mask()
        s = before
        done_from_state = (s[..., 5] == -1) | (s[..., 2] == 0)
        assert np.array_equal(mask[..., 0], done_from_state)
        assert np.array_equal(mask[..., 1:], np.repeat(~done_from_state[..., None], 4, axis=2))
        actions = np.where(mask[..., 0], 0, rng.integers(1, 5, size=mask.shape[:2]))
        reward, terminated, truncated, info = env.step(actions)
        s = env.state()
        x, y, f = s[..., 0], s[..., 1], s[..., 2]
        assert ((0 <= f) & (f <= cfg.f_max)).all()
        assert ((0 <= x) & (x < cfg.grid.width) & (0 <= y) & (y < cfg.grid.height)).all()
        assert not blocked[y, x].any()
        frozen = was_delivered | was_empty
        assert np.array_equal(s[frozen], before[frozen])  # stuck drones never move or change
        moved = (s[..., :2] != before[..., :2]).any(axis=-1)
        plain = moved & ~cfg.grid.fuel[y, x]  # fuel drops by one per change of cell
        assert np.array_equal(f[plain], before[..., 2][plain] - 1)
        assert np.array_equal(f[cfg.grid.fuel[y, x]], np.full(cfg.grid.fuel[y, x].sum(), cfg.f_max))
        still = ~moved & ~frozen
        assert np.array_equal(f[still], before[..., 2][still])
        # sentinels exactly when picked / delivered
        assert np.array_equal((s[..., 3] == -1), env.picked) and np.array_equal(
            (s[..., 4] == -1), env.picked
        )
        assert np.array_equal((s[..., 5] == -1), env.delivered)
        assert np.array_equal((s[..., 6] == -1), env.delivered)
        assert not (env.delivered & ~env.picked).any()
        terms = sum(info[f"reward_{k}"] for k in ("deliver", "pick", "refuel", "move"))
        assert np.allclose(reward, terms.sum(axis=1))
        assert np.allclose(info["reward_move"], -0.04 * (actions != 0))
        done = (s[..., 5] == -1) | (s[..., 2] == 0)
        assert np.array_equal(info["agent_done"], done)
        assert np.array_equal(terminated, done.all(axis=1))
        assert not (terminated & truncated).any()
        assert np.array_equal(truncated, (env.t == cfg.horizon) & ~terminated)
        assert (env.t <= cfg.horizon).all()
        ended = terminated | truncated
        if ended.any():
            keep = env.get_state()
            env.reset(mask=ended)
            assert (env.t[ended] == 0).all() and (env.fuel[ended] == cfg.f_max).all()
            assert np.array_equal(env.t[~ended], keep["t"][~ended])
            assert np.array_equal(env.cell[~ended], keep["cell"][~ended])


@settings(max_examples=40, deadline=None)
@given(scenarios(), st.data())
def test_forbidden_actions_raise_naming_the_index(scenario, data):
    cfg, _, batch, seed = scenario
    env = DeliveryEnv(cfg, batch_size=batch, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(data.draw(st.integers(0, cfg.horizon - 1))):
        env.step(np.where(env.active(), rng.integers(1, 5, size=env.cell.shape), 0))
    ok = np.where(env.active(), rng.integers(1, 5, size=env.cell.shape), 0)
    b = data.draw(st.integers(0, batch - 1))
    i = data.draw(st.integers(0, cfg.n_agents - 1))
    bad = ok.copy()
    if env.active()[b, i]:
        bad[b, i] = data.draw(st.sampled_from([0, 5, -1, 7]))
    else:
        bad[b, i] = data.draw(st.sampled_from([1, 2, 3, 4, 5, -1]))
    saved = env.get_state()
    with pytest.raises(ValueError, match=rf"actions\[{b}, {i}\]"):
        env.step(bad)
    after = env.get_state()
    for k in ("cell", "fuel", "picked", "delivered", "t"):
        assert np.array_equal(after[k], saved[k]), k
    env.step(ok)  # the allowed actions still work


def test_bad_action_shapes_and_dtypes():
    env = DeliveryEnv(DeliveryConfig(map="delivery_5x5", n_agents=2), batch_size=3, seed=0)
    for bad in (np.ones((3, 1), np.int64), np.ones((2, 2), np.int64), np.ones((3, 2)) * 1.0):
        with pytest.raises(ValueError, match="actions must be integers of shape"):
            env.step(bad)


# ------------------------------------------------------------------------------ spawns
@settings(max_examples=40, deadline=None)
@given(scenarios())
def test_random_spawns_distinct_free_full_fuel(scenario):
    cfg, _, _, seed = scenario
    env = DeliveryEnv(cfg, batch_size=64, seed=seed)
    s = env.state()
    n = cfg.n_agents
    cells = np.concatenate([s[..., 0:2], s[..., 3:5], s[..., 5:7]], axis=1)  # (B, 3n, 2)
    for b in range(64):
        listed = [tuple(c) for c in cells[b].tolist()]
        assert len(set(listed)) == 3 * n
        for x, y in listed:
            assert not cfg.grid.blocked[y, x]
    assert (s[..., 2] == cfg.f_max).all()
    assert (env.t == 0).all() and not env.picked.any() and not env.delivered.any()


def test_random_spawns_cover_every_free_cell():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=2)
    env = DeliveryEnv(cfg, batch_size=3000, seed=1)
    s = env.state()
    g = cfg.grid
    for cols in ((0, 1), (3, 4), (5, 6)):
        counts = np.zeros((g.height, g.width), np.int64)
        np.add.at(counts, (s[..., cols[1]].ravel(), s[..., cols[0]].ravel()), 1)
        assert (counts[g.blocked] == 0).all()
        free = counts[~g.blocked]
        expected = 6000 / g.n_free  # 250 per cell; binomial sd about 15.5
        assert (np.abs(free - expected) < 6 * np.sqrt(expected)).all()


def test_explicit_starts_are_honoured():
    cfg = DeliveryConfig(map="delivery_10x10", n_agents=2)
    env = DeliveryEnv(cfg, batch_size=3, seed=0)
    starts, packets, dests = [[0, 0], [9, 9]], [[7, 1], [5, 5]], [[3, 3], [0, 9]]
    s = env.reset(starts=starts, packets=packets, destinations=dests)
    for b in range(3):
        assert s[b, :, 0:2].tolist() == starts
        assert s[b, :, 3:5].tolist() == packets
        assert s[b, :, 5:7].tolist() == dests
        assert s[b, :, 2].tolist() == [10, 10]
    per = np.arange(3 * 2 * 2).reshape(3, 2, 2) % 10  # (B, n, 2): distinct per episode below
    per_packets = (per + 1) % 10
    per_dests = (per + 3) % 10
    per[..., 1] = 0
    per_packets[..., 1] = 3
    per_dests[..., 1] = 9
    s = env.reset(starts=per, packets=per_packets, destinations=per_dests)
    assert np.array_equal(s[..., 0:2], per)
    assert np.array_equal(s[..., 3:5], per_packets)
    assert np.array_equal(s[..., 5:7], per_dests)
    # only the masked episodes take the explicit cells
    before = env.state()
    s = env.reset(mask=[False, True, False], starts=starts, packets=packets, destinations=dests)
    assert np.array_equal(s[[0, 2]], before[[0, 2]])
    assert s[1, :, 0:2].tolist() == starts


def test_shared_cells_let_a_start_lie_on_its_packet():
    # In an assignment on shared cells a drone may be handed the packet under it: standing there
    # does not pick it up, arriving there after a step does (here a move into the map's edge).
    env = DeliveryEnv(DeliveryConfig("delivery_10x10", shared_cells=True), seed=0)
    env.reset(starts=[[0, 0]], packets=[[0, 0]], destinations=[[1, 0]])
    assert not env.picked[0, 0]
    env.step(np.array([[1]]), draws=np.zeros((1, 1)))  # up, off the top row: stays
    assert env.picked[0, 0] and env.cell[0, 0] == 0
    with pytest.raises(ValueError, match="its own delivery point"):
        env.reset(starts=[[0, 0]], packets=[[1, 0]], destinations=[[1, 0]])


@pytest.mark.parametrize(
    ("starts", "packets", "dests", "match"),
    [
        ([[2, 2]], [[0, 0]], [[1, 0]], "starts"),  # blocked on 10x10
        ([[0, 0]], [[10, 0]], [[1, 0]], "packets"),  # off the map
        ([[0, 0]], [[1, 0]], [[0, -1]], "destinations"),
        ([[0, 0]], [[0, 0]], [[1, 0]], "three different cells"),
        ([[0, 0]], [[1, 0]], None, "together"),
        ([[0.0, 0.0]], [[1, 0]], [[2, 0]], "integer"),
        ([[0, 0], [1, 1]], [[1, 0]], [[2, 0]], "shape"),
    ],
)
def test_explicit_starts_rejected(starts, packets, dests, match):
    env = DeliveryEnv(DeliveryConfig(map="delivery_10x10"), seed=0)
    with pytest.raises(ValueError, match=match):
        env.reset(starts=starts, packets=packets, destinations=dests)


def test_reset_mask_resets_only_those_episodes():
    cfg = DeliveryConfig(map="delivery_10x10", n_agents=3)
    env = DeliveryEnv(cfg, batch_size=6, seed=3)
    rng = np.random.default_rng(0)
    for _ in range(7):
        env.step(np.where(env.active(), rng.integers(1, 5, size=env.cell.shape), 0))
    before = env.get_state()
    mask = np.array([True, False, False, True, False, True])
    env.reset(mask=mask)
    after = env.get_state()
    for k in ("cell", "fuel", "task_packet", "task_dest", "picked", "delivered", "t"):
        assert np.array_equal(after[k][~mask], before[k][~mask]), k
    assert (after["t"][mask] == 0).all() and (after["fuel"][mask] == 10).all()
    assert not after["picked"][mask].any() and not after["delivered"][mask].any()
    assert not np.array_equal(after["cell"][mask], before["cell"][mask])
    s = env.reset(mask=np.zeros(6, bool))
    assert np.array_equal(s, env.state()) and np.array_equal(env.t, after["t"])
    with pytest.raises(ValueError, match="mask"):
        env.reset(mask=[True, False])


def trajectory(seed, cfg, batch=4, steps=40):
    env = DeliveryEnv(cfg, batch_size=batch, seed=seed)
    rng = np.random.default_rng(seed)
    states, rewards = [env.state()], []
    for _ in range(steps):
        r, term, trunc, _ = env.step(np.where(env.active(), rng.integers(1, 5, env.cell.shape), 0))
        env.reset(mask=term | trunc)
        states.append(env.state())
        rewards.append(r)
    return np.array(states), np.array(rewards)


def test_a_copy_with_the_same_map_equals_the_config_built_from_it():
    config = DeliveryConfig("delivery_5x5", n_agents=3)
    copy = config.with_(n_agents=1)
    assert copy == DeliveryConfig("delivery_5x5") and hash(copy) == hash(
        DeliveryConfig("delivery_5x5")
    )
    assert copy.grid is config.grid  # parsed once
    moved = config.with_(map="delivery_10x10")
    assert moved.grid.width == 10 and moved.f_max == 10 and moved.n_agents == 3


def test_determinism_same_seed_same_trajectory():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=2, horizon=15)
    s1, r1 = trajectory(11, cfg)
    s2, r2 = trajectory(11, cfg)
    assert np.array_equal(s1, s2) and np.array_equal(r1, r2)
    s3, r3 = trajectory(12, cfg)
    assert not np.array_equal(s1, s3)
    assert not np.array_equal(r1, r3)
    # reset(seed=...) reseeds: the same starts as a fresh env with that seed
    env = DeliveryEnv(cfg, batch_size=4, seed=99)
    assert np.array_equal(env.reset(seed=11), s1[0])


def test_get_set_state_round_trip():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=2)
    env = DeliveryEnv(cfg, batch_size=3, seed=5)
    saved = env.get_state()
    a = np.ones((3, 2), np.int64)
    first = [env.step(a)[0] for _ in range(3)]
    s_first = env.state()
    env.set_state(saved)
    second = [env.step(a)[0] for _ in range(3)]
    assert np.array_equal(first, second) and np.array_equal(s_first, env.state())


# ------------------------------------------------------------------------------ encoders
def decode_onehot(code: np.ndarray, width: int, height: int, f_max: int) -> np.ndarray:
    """(..., D) one-hot -> (..., 7) raw state; the extra slot of px..dy decodes to -1."""
    sizes = [width, height, f_max + 1, width + 1, height + 1, width + 1, height + 1]
    out, start = [], 0
    for j, size in enumerate(sizes):
        block = code[..., start : start + size]
        value = block.argmax(axis=-1)
        if j >= 3:
            value = np.where(value == size - 1, -1, value)
        out.append(value)
        start += size
    assert start == code.shape[-1]
    return np.stack(out, axis=-1)


def decode_relative(offsets, state, width, height):
    """(..., 4) packet and delivery cells back from the four offset blocks (-1: sentinel)."""
    out, start = [], 0
    for k, size in enumerate((width, height, width, height)):
        span = 2 * size - 1
        block = offsets[..., start : start + span + 1]
        assert (block.sum(axis=-1) == 1).all()
        slot = block.argmax(axis=-1)
        own = state[..., k % 2]
        out.append(np.where(slot == span, -1, own + slot - (size - 1)))
        start += span + 1
    assert start == offsets.shape[-1]
    return np.stack(out, axis=-1)


@settings(max_examples=40, deadline=None)
@given(scenarios())
def test_encoders_round_trip(scenario):
    cfg, _, batch, seed = scenario
    env = DeliveryEnv(cfg, batch_size=batch, seed=seed)
    rng = np.random.default_rng(seed)
    w, h, fm = cfg.grid.width, cfg.grid.height, cfg.f_max
    for _ in range(cfg.horizon):
        s = env.state()
        code = onehot_observation(s, w, h, fm)
        assert code.shape == (batch, cfg.n_agents, onehot_size(w, h, fm))
        assert code.dtype == np.float32
        assert set(np.unique(code).tolist()) <= {0.0, 1.0}
        assert (code.sum(axis=-1) == 7).all()
        assert np.array_equal(decode_onehot(code, w, h, fm), s)
        assert np.array_equal(encode(s, "onehot", w, h, fm), code)
        raw = raw_observation(s)
        assert raw.dtype == np.float32 and np.array_equal(raw, s.astype(np.float32))
        assert np.array_equal(encode(s, "raw", w, h, fm), raw)
        rel = encode(s, "relative", w, h, fm)
        assert rel.shape[-1] == obs_size("relative", w, h, fm)
        assert np.array_equal(rel[..., : code.shape[-1]], code)
        assert np.array_equal(decode_relative(rel[..., code.shape[-1] :], s, w, h), s[..., 3:])
        for kind, dense in (("onehot", code), ("relative", rel)):  # the sparse form of each
            slots = hot_slots(s, kind, w, h, fm)
            assert slots.shape == (batch, cfg.n_agents, 7 if kind == "onehot" else 11)
            lit = np.zeros_like(dense)
            np.put_along_axis(lit, slots, 1.0, axis=-1)
            assert np.array_equal(lit, dense) and (np.diff(slots, axis=-1) > 0).all()
        env.step(np.where(env.active(), rng.integers(1, 5, env.cell.shape), 0))


def test_onehot_sizes_and_single_state():
    assert onehot_size(10, 10, 10) == 10 + 10 + 11 + 11 + 11 + 11 + 11
    s = np.array([3, 4, 2, -1, -1, 0, 4])
    code = onehot_observation(s, 5, 5, 5)
    assert code.shape == (onehot_size(5, 5, 5),)
    assert np.flatnonzero(code).tolist() == [3, 5 + 4, 10 + 2, 16 + 5, 22 + 5, 28 + 0, 34 + 4]
    with pytest.raises(ValueError, match="obs must be one of 'onehot', 'raw', 'relative'"):
        encode(s, "pixels", 5, 5, 5)
    with pytest.raises(ValueError, match="kind must be one of 'onehot', 'relative'"):
        hot_slots(s, "raw", 5, 5, 5)
    rel = encode(s, "relative", 5, 5, 5)
    # Offsets: packet picked (sentinel slot 9 of x and y), delivery point at dx = -3, dy = 0.
    tail = np.flatnonzero(rel[onehot_size(5, 5, 5) :]).tolist()
    assert tail == [9, 10 + 9, 20 + (0 - 3 + 4), 30 + (4 - 4 + 4)]
