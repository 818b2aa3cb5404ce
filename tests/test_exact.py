"""Exact solvers against brute force: value iteration, the rendezvous table, single-drone backward
induction, the exact policy by Monte Carlo, assignment, and the state-space counts.

Every reference here builds its own transitions from (x, y) moves; none reuses dronelib's tables.
"""

from __future__ import annotations

from itertools import permutations, product

import numpy as np
import pytest

from dronelib.assign.scenario import Scenario, assigned_env, random_scenarios
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.rollout import RandomPolicy, rollout
from dronelib.env.spaces import (
    joint_state_actions,
    joint_states,
    space_table,
    states_per_agent,
    tabular_parameters,
)
from dronelib.env.tabular import GridWorld, Rendezvous, RendezvousEnv
from dronelib.solve.exact import exact_value_matrix, joint_optimum, optimal_assignment, task_values
from dronelib.solve.single_drone import SingleDroneModel, solve_single_agent
from dronelib.solve.table_policy import exact_policy
from dronelib.solve.value_iteration import value_iteration

STEP = {0: (0, 0), 1: (0, -1), 2: (0, 1), 3: (-1, 0), 4: (1, 0)}  # noop, up, down, left, right
DRIFT = {1: (3, 4), 2: (3, 4), 3: (1, 2), 4: (1, 2)}


def read(text: str):
    rows = [r.strip() for r in text.strip().splitlines() if r.strip()]
    return rows, len(rows[0]), len(rows)


def outcomes(x, y, a, p_act, rows):
    """[(probability, (x', y'))] of intended action a from (x, y) on the map ``rows``."""
    w, h = len(rows[0]), len(rows)

    def go(d):
        nx, ny = x + STEP[d][0], y + STEP[d][1]
        return (nx, ny) if 0 <= nx < w and 0 <= ny < h and rows[ny][nx] != "#" else (x, y)

    if a == 0:
        return [(1.0, (x, y))]
    q = (1.0 - p_act) / 2.0
    return [(p_act, go(a)), (q, go(DRIFT[a][0])), (q, go(DRIFT[a][1]))]


def free_cells(rows):
    """Free (x, y) cells in row-major order."""
    return [(x, y) for y, r in enumerate(rows) for x, s in enumerate(r) if s != "#"]


# ------------------------------------------------------------------------------ grid world
def gridworld_dense(text: str, p_act: float, step: float):
    """Own dense P[s, a, s'] and R[s, a] of the grid world (terminals absorbing, reward 0)."""
    rows, _, _ = read(text)
    cells = free_cells(rows)
    index = {c: i for i, c in enumerate(cells)}
    n = len(cells)
    P, R = np.zeros((n, 5, n)), np.zeros((n, 5))
    terminal = np.array([rows[y][x] in "GP" for x, y in cells])
    bonus = {"G": 1.0, "P": -1.0}
    for s, (x, y) in enumerate(cells):
        for a in range(5):
            if terminal[s]:
                P[s, a, s] = 1.0
                continue
            for p, (nx, ny) in outcomes(x, y, a, p_act, rows):
                P[s, a, index[(nx, ny)]] += p
                R[s, a] += p * (step + bonus.get(rows[ny][nx], 0.0))
    return P, R, terminal


def all_policy_values(P, R, terminal, gamma):
    """V of every deterministic stationary policy (actions on terminal states fixed to 0)."""
    n = P.shape[0]
    live = np.flatnonzero(~terminal)
    pols = np.zeros((5 ** len(live), n), np.int64)
    pols[:, live] = np.array(list(product(range(5), repeat=len(live))))
    s = np.arange(n)
    P_pi = P[s[None, :], pols]  # (K, n, n)
    R_pi = R[s[None, :], pols]  # (K, n)
    return np.linalg.solve(np.eye(n)[None] - gamma * P_pi, R_pi[..., None])[..., 0], pols


TINY_WORLDS = ["..G\n.#P\n...", "..G\n..P", "G..\n.#.\n..P", ".G.\n...\nP.."]


@pytest.mark.parametrize("text", TINY_WORLDS)
@pytest.mark.parametrize("gamma", [0.9, 0.5])
def test_value_iteration_equals_best_of_all_policies(text, gamma):
    p_act, step = 0.8, -0.04
    world = GridWorld(map=text, p_act=p_act, gamma=gamma, step_reward=step)
    mdp = world.table()
    P_lib, R_lib = mdp.dense()
    P, R, terminal = gridworld_dense(text, p_act, step)
    assert np.allclose(P_lib.sum(axis=2), 1.0)
    assert np.allclose(P_lib, P) and np.allclose(R_lib, R)
    assert np.array_equal(mdp.terminal, terminal)
    values, pols = all_policy_values(P, R, terminal, gamma)
    best = values.max(axis=0)
    # one policy attains the best value in every state at once (an optimal policy exists)
    assert np.isclose(values - best, 0.0, atol=1e-9).all(axis=1).any()
    V, Q, policy = value_iteration(mdp, tol=1e-12)
    assert np.allclose(V, best, atol=1e-8)
    assert np.allclose(V[terminal], 0.0)
    # the greedy policy VI returns is itself optimal
    k = np.flatnonzero((pols[:, ~terminal] == policy[~terminal]).all(axis=1))[0]
    assert np.allclose(values[k], best, atol=1e-8)
    assert np.allclose(Q.max(axis=1)[~terminal], V[~terminal])


def test_aima_4x3_known_values():
    world = GridWorld(map="aima_4x3", p_act=0.8, gamma=1.0, step_reward=-0.04)
    V, _, policy = value_iteration(world.table())
    on_grid = world.values_on_grid(V)  # [y, x]
    known = {
        (0, 2): 0.705,
        (1, 2): 0.655,
        (2, 2): 0.611,
        (3, 2): 0.388,
        (0, 1): 0.762,
        (2, 1): 0.660,
        (0, 0): 0.812,
        (1, 0): 0.868,
        (2, 0): 0.918,
    }
    for (x, y), v in known.items():
        assert round(float(on_grid[y, x]), 3) == v, (x, y, on_grid[y, x])
    assert np.isnan(on_grid[1, 1])
    assert world.cell_of(world.start_state) == (0, 2)  # bottom left, as in AIMA
    # AIMA Fig. 17.2a: the optimal policy for R(s) = -0.04
    U, D, L, Rt = 1, 2, 3, 4
    expected = {
        (0, 2): U,
        (1, 2): L,
        (2, 2): L,
        (3, 2): L,
        (0, 1): U,
        (2, 1): U,
        (0, 0): Rt,
        (1, 0): Rt,
        (2, 0): Rt,
    }
    del D
    for s in range(world.n_states):
        cell = world.cell_of(s)
        if cell in expected:
            assert policy[s] == expected[cell], cell


# ------------------------------------------------------------------------------ rendezvous
def rendezvous_dense(text: str, n: int, p_act: float, gamma: float):
    """Own joint dense P and R for n agents, built from single-agent moves (Kronecker)."""
    rows, _, _ = read(text)
    cells = free_cells(rows)
    index = {c: i for i, c in enumerate(cells)}
    c = len(cells)
    meet = next(i for i, (x, y) in enumerate(cells) if rows[y][x] == "R")
    P1 = np.zeros((c, 5, c))
    for s, (x, y) in enumerate(cells):
        for a in range(5):
            for p, nxt in outcomes(x, y, a, p_act, rows):
                P1[s, a, index[nxt]] += p
    assert n == 2
    # joint state c0 + C c1, joint action a0 + 5 a1
    P = np.einsum("iak,jbl->jibalk", P1, P1).reshape(c * c, 25, c * c)
    s = np.arange(c * c)
    c0, c1 = s % c, s // c
    terminal = (c0 == meet) & (c1 == meet)
    R = P @ (-0.04 * n + 1.0 * terminal)
    P[terminal], R[terminal] = 0.0, 0.0
    P[terminal, :, terminal] = 1.0
    return P, R, terminal


def policy_iteration(P, R, gamma):
    n = P.shape[0]
    pi = np.zeros(n, np.int64)
    for _ in range(1000):
        V = np.linalg.solve(np.eye(n) - gamma * P[np.arange(n), pi], R[np.arange(n), pi])
        Q = R + gamma * P @ V
        new = Q.argmax(axis=1)
        keep = np.isclose(Q[np.arange(n), pi], Q.max(axis=1), rtol=0, atol=1e-12)
        new[keep] = pi[keep]
        if np.array_equal(new, pi):
            return V
        pi = new
    raise AssertionError("policy iteration did not converge")


@pytest.mark.parametrize(
    ("text", "gamma"),
    [(".....\n.....\n..R..\n.....\n.....", 0.95), ("...\n.R#\n...", 0.9), ("R..\n.#.", 0.99)],
)
def test_rendezvous_two_agents_against_own_joint_model(text, gamma):
    problem = Rendezvous(n_agents=2, map=text, gamma=gamma)
    mdp = problem.table()
    assert np.allclose(mdp.prob.sum(axis=2), 1.0)
    assert (mdp.prob >= 0).all()
    cells = problem.decode(np.arange(problem.n_states))
    assert np.array_equal(mdp.terminal, (cells == problem.meeting_cell).all(axis=1))
    assert mdp.terminal.sum() == 1
    P, R, terminal = rendezvous_dense(text, 2, 0.8, gamma)
    P_lib, R_lib = mdp.dense()
    assert np.allclose(P_lib, P) and np.allclose(R_lib, R)
    assert np.array_equal(mdp.terminal, terminal)
    V, _, _ = value_iteration(mdp, tol=1e-12)
    assert np.allclose(V, policy_iteration(P, R, gamma), atol=1e-7)


def test_rendezvous_table_default_map():
    problem = Rendezvous(n_agents=2)
    mdp = problem.table()
    assert mdp.next_state.shape == (625, 25, 9)
    assert np.allclose(mdp.prob.sum(axis=2), 1.0)
    cells = problem.decode(np.arange(625))
    assert np.array_equal(problem.encode(cells), np.arange(625))
    assert np.array_equal(mdp.terminal, (cells == problem.meeting_cell).all(axis=1))
    live = ~mdp.terminal
    entering = mdp.terminal[mdp.next_state] & live[:, None, None]
    assert np.allclose(mdp.reward[entering], 1.0 - 0.08)
    assert np.allclose(mdp.reward[~entering & live[:, None, None]], -0.08)
    three = Rendezvous(n_agents=3, map="R..\n.#.")
    mdp3 = three.table()
    assert mdp3.next_state.shape == (125, 125, 27)
    assert np.allclose(mdp3.prob.sum(axis=2), 1.0)
    cells3 = three.decode(np.arange(125))
    assert np.array_equal(mdp3.terminal, (cells3 == three.meeting_cell).all(axis=1))


def test_rendezvous_env_follows_the_table():
    problem = Rendezvous(n_agents=2, p_act=0.7)
    mdp = problem.table()
    env = RendezvousEnv(problem, batch_size=64, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        s = env.joint_state()
        actions = rng.integers(0, 5, size=(64, 2))
        a = actions[:, 0] + 5 * actions[:, 1]
        reward, terminated, _, _ = env.step(actions)
        s2 = env.joint_state()
        hit = (mdp.next_state[s, a] == s2[:, None]) & (mdp.prob[s, a] > 0)
        assert hit.any(axis=1).all()
        k = hit.argmax(axis=1)
        assert np.allclose(reward, mdp.reward[s, a, k])
        assert np.array_equal(terminated, mdp.terminal[s2])
        env.reset(mask=terminated)


# ------------------------------------------------------------------------------ single drone
TINY = "...\n.#F\n..."


def landing(rows, c, f, nxt, f_max):
    """Fuel and move-and-refuel reward after a move from (c, f) lands on ``nxt`` (eq. 19):
    -0.04 per move, +0.05 when a station raises the fuel left after the move."""
    f2 = f - (nxt != c)
    r = -0.04
    if rows[nxt[1]][nxt[0]] == "F":
        if f2 < f_max:
            r += 0.05
        f2 = f_max
    return f2, r


def brute_single_drone(text, f_max, horizon, gamma, p_act, packet, dest):
    """Backward induction with explicit loops over (cell, fuel, picked); returns V_0 and Q_t.

    Rewards (eq. 19): -0.04 per move, +0.05 when a station raises the fuel left after the move,
    +0.1 on picking up, +1 on delivering (then terminal). Fuel 0 is terminal (stuck).
    """
    rows, w, _ = read(text)
    cells = free_cells(rows)
    V = {(c, f, ph): 0.0 for c in cells for f in range(f_max + 1) for ph in (0, 1)}
    Qs = []
    for _ in range(horizon):
        new, Q = {}, {}
        for (c, f, ph), _v in V.items():
            if f == 0:
                new[(c, f, ph)] = 0.0
                continue
            q = []
            for a in (1, 2, 3, 4):
                total = 0.0
                for p, nxt in outcomes(c[0], c[1], a, p_act, rows):
                    f2, r = landing(rows, c, f, nxt, f_max)
                    if ph == 0 and nxt == packet:
                        r += 0.1
                        cont = V[(nxt, f2, 1)]
                    elif ph == 1 and nxt == dest:
                        r += 1.0
                        cont = 0.0
                    else:
                        cont = V[(nxt, f2, ph)]
                    total += p * (r + gamma * cont)
                q.append(total)
            new[(c, f, ph)] = max(q)
            Q[(c, f, ph)] = q
        V = new
        Qs.append(Q)
    return V, Qs[::-1], w


@pytest.mark.parametrize(
    ("gamma", "p_act", "n_tasks"),
    [(0.9, 0.8, None), (1.0, 0.8, 12), (0.5, 0.8, 12), (0.99, 1.0, 12), (0.95, 0.3, 12)],
)
def test_solve_single_agent_against_backward_induction(gamma, p_act, n_tasks):
    f_max, horizon = 3, 6
    cfg = DeliveryConfig(map=TINY, f_max=f_max, horizon=horizon, gamma=gamma, p_act=p_act)
    rows, w, _ = read(TINY)
    cells = free_cells(rows)
    tasks = [(p, d) for p in cells for d in cells if p != d]
    if n_tasks is not None:
        rng = np.random.default_rng(int(gamma * 100))
        tasks = [tasks[i] for i in rng.choice(len(tasks), n_tasks, replace=False)]
        tasks.append(((2, 1), (0, 0)))  # packet on the fuel station
        tasks.append(((0, 2), (2, 1)))  # destination on the fuel station
    packets = [p[1] * w + p[0] for p, _ in tasks]
    dests = [d[1] * w + d[0] for _, d in tasks]
    sol = solve_single_agent(cfg, packets, dests, with_policy=True)
    assert sol.values.shape == (len(tasks), 2, f_max + 1, 9)
    assert sol.policy.shape == (len(tasks), horizon, 2, f_max + 1, 9)
    for k, (packet, dest) in enumerate(tasks):
        V, Qs, _ = brute_single_drone(TINY, f_max, horizon, gamma, p_act, packet, dest)
        for (c, f, ph), v in V.items():
            got = sol.values[k, ph, f, c[1] * w + c[0]]
            assert np.isclose(got, v, rtol=0, atol=1e-10), (packet, dest, c, f, ph, got, v)
        for t, Q in enumerate(Qs):
            for (c, f, ph), q in Q.items():
                a = sol.policy[k, t, ph, f, c[1] * w + c[0]]
                assert 1 <= a <= 4
                assert q[a - 1] >= max(q) - 1e-10, (t, c, f, ph)
        for c in cells:
            assert (sol.policy[k, :, :, 0, c[1] * w + c[0]] == 0).all()
    starts = np.array([cells[0][1] * w + cells[0][0]] * len(tasks))
    assert np.allclose(sol.start_value(starts), sol.values[np.arange(len(tasks)), 0, f_max, starts])


def test_solve_single_agent_rejects_bad_task_shapes():
    cfg = DeliveryConfig(map=TINY, f_max=3, horizon=6)
    with pytest.raises(ValueError, match="same length"):
        solve_single_agent(cfg, [0, 1], [2])


def test_single_drone_value_by_hand():
    """Deterministic moves (p_act = 1): value = the shortest-path return, and a rollout of the
    exact policy earns exactly it."""
    cfg = DeliveryConfig(map="delivery_5x5", p_act=1.0, gamma=0.9, f_max=5)
    env = DeliveryEnv(cfg)
    env.reset(starts=[[0, 0]], packets=[[0, 2]], destinations=[[0, 4]])
    # down, down (pick up), down, down (deliver)
    by_hand = -0.04 + 0.9 * (0.1 - 0.04) + 0.9**2 * -0.04 + 0.9**3 * (1.0 - 0.04)
    assert np.isclose(joint_optimum(env)[0], by_hand)
    policy = exact_policy(env)
    result = rollout(env, policy)
    assert np.isclose(result.returns[0], by_hand)
    assert result.steps.tolist() == [4] and result.success.all()


# ------------------------------------------------------------------------------ exact policy
def test_exact_policy_monte_carlo_random_tasks():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=2)
    env = DeliveryEnv(cfg, batch_size=2000, seed=2024)
    optimum = joint_optimum(env)
    result = rollout(env, exact_policy(env))
    diff = result.returns - optimum
    se = diff.std(ddof=1) / np.sqrt(diff.size)
    assert abs(diff.mean()) < 4 * se, (diff.mean(), se)
    # random play on the same scenarios is worse on average
    env.reset(seed=2024)
    assert np.allclose(joint_optimum(env), optimum)
    random = rollout(env, RandomPolicy(seed=1))
    assert random.returns.mean() < result.returns.mean()
    assert result.success.mean() > random.success.mean()


def test_exact_policy_monte_carlo_fixed_task():
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=1)
    env = DeliveryEnv(cfg, batch_size=4000, seed=7)
    env.reset(starts=[[0, 4]], packets=[[4, 0]], destinations=[[0, 1]])
    value = joint_optimum(env)[0]
    assert np.allclose(joint_optimum(env), value)
    result = rollout(env, exact_policy(env))
    se = result.returns.std(ddof=1) / np.sqrt(result.returns.size)
    assert abs(result.returns.mean() - value) < 4 * se, (result.returns.mean(), value, se)
    env.reset(starts=[[0, 4]], packets=[[4, 0]], destinations=[[0, 1]])
    random = rollout(env, RandomPolicy(seed=3))
    assert random.returns.mean() < value


@pytest.mark.parametrize("horizon", [4, 7, 12])
def test_exact_policy_is_time_dependent_and_exact_when_deterministic(horizon):
    """With p_act = 1 every optimal policy earns exactly its value, episode by episode; short
    horizons make the optimal action depend on the step (e.g. no pick-up detour near the end)."""
    cfg = DeliveryConfig(map="delivery_5x5", n_agents=2, p_act=1.0, f_max=4, horizon=horizon)
    env = DeliveryEnv(cfg, batch_size=400, seed=horizon)
    optimum = joint_optimum(env)
    result = rollout(env, exact_policy(env))
    assert np.allclose(result.returns, optimum, rtol=0, atol=1e-12)


def test_exact_policy_rejects_tasks_it_has_no_table_for():
    env = DeliveryEnv(DeliveryConfig(map="delivery_5x5", n_agents=2), batch_size=2, seed=0)
    policy = exact_policy(env)
    env.reset()
    with pytest.raises(ValueError, match="no table"):
        policy.act(env)


class AlwaysUp:
    def act(self, env):
        return np.where(env.active(), 1, 0)


def test_rollout_with_episodes_at_different_steps():
    """``rollout`` must run every episode to its own end even when their clocks differ, and
    report each episode as it was when it ended.

    Episode 1 is three steps ahead, so it is truncated (t = 5) while episode 0 still runs. Its
    drone is still active then, one cell below its destination with the packet on board: rollout
    must neither feed it a forbidden do-nothing nor count a delivery made after its end.
    """
    cfg = DeliveryConfig(map="delivery_10x10", horizon=5, p_act=1.0, gamma=0.9)
    task = {"starts": [[0, 9]], "packets": [[0, 8]], "destinations": [[0, 3]]}
    env = DeliveryEnv(cfg, batch_size=2, seed=0)
    env.reset(**task)
    for _ in range(3):
        env.step(np.full((2, 1), 1))  # up: pick at (0, 8), then (0, 7), (0, 6)
    env.reset(mask=[True, False], **task)
    assert env.t.tolist() == [0, 3]
    result = rollout(env, AlwaysUp())
    assert result.steps.tolist() == [5, 5]
    assert result.picked.tolist() == [[True], [True]]
    assert result.delivered.tolist() == [[False], [False]]  # both end at (0, 4)
    g = 0.9 ** np.arange(5)
    ep0 = 0.1 + (-0.04 * g).sum()
    ep1 = -0.04 * (g[3] + g[4])  # its discount starts at gamma^3
    assert np.allclose(result.returns, [ep0, ep1])


# ------------------------------------------------------------------------------ assignment
@pytest.mark.parametrize(
    ("map_name", "n", "seed"),
    [
        ("delivery_5x5", 3, 0),
        ("delivery_5x5", 4, 1),
        ("delivery_10x10", 3, 2),
        ("delivery_10x10", 4, 3),
    ],
)
def test_assignment_against_all_permutations(map_name, n, seed):
    cfg = DeliveryConfig(map=map_name, n_agents=n)
    env = DeliveryEnv(cfg, batch_size=3, seed=seed)
    starts, packets, dests = env.cell.copy(), env.task_packet.copy(), env.task_dest.copy()
    M = exact_value_matrix(cfg, starts, packets, dests)
    assert M.shape == (3, n, n)
    for b in range(3):
        for j in range(n):
            sol = solve_single_agent(cfg, [packets[b, j]], [dests[b, j]])
            assert np.allclose(M[b, :, j], sol.values[0, 0, cfg.f_max, starts[b]])
    assert np.allclose(np.einsum("bii->bi", M), task_values(cfg, starts, packets, dests))
    assert np.allclose(np.einsum("bii->b", M), joint_optimum(env))
    perms, totals = optimal_assignment(M)
    for b in range(3):
        brute = max(sum(M[b, i, p[i]] for i in range(n)) for p in permutations(range(n)))
        assert np.isclose(totals[b], brute)
        assert sorted(perms[b].tolist()) == list(range(n))
        assert np.isclose(M[b, np.arange(n), perms[b]].sum(), brute)
    scenarios = [Scenario(*(env.xy(a[b]) for a in (starts, packets, dests))) for b in range(3)]
    env = assigned_env(cfg, scenarios, perms)
    assert np.array_equal(env.task_packet, np.take_along_axis(packets, perms, axis=1))
    assert np.array_equal(env.task_dest, np.take_along_axis(dests, perms, axis=1))
    assert np.allclose(joint_optimum(env), totals)
    single_perm, single_total = optimal_assignment(M[0])
    assert np.array_equal(single_perm, perms[0]) and np.isclose(single_total, totals[0])


@pytest.mark.parametrize("perm", [[[0, 0, 1]], [[0, 1, 3]], [[0, 1]], [[0, 1, 2, 3]], [[-1, 0, 1]]])
def test_assigned_env_rejects_non_permutations(perm):
    scenario = random_scenarios(DeliveryConfig(map="delivery_5x5", n_agents=3), 1, seed=0)[0]
    with pytest.raises(ValueError, match="permutation"):
        assigned_env(DeliveryConfig(map="delivery_5x5"), scenario, perm)


# ------------------------------------------------------------------------------ spaces
def test_state_space_counts():
    per = states_per_agent(10, 10, 10)
    assert per == 100 * 11 * 101 * 101 == 11_221_100
    assert 1e7 <= per < 1e8
    joint = joint_state_actions(10, 10, 10, 10)
    assert joint == (per * 5) ** 10
    assert len(str(joint)) - 1 == 77  # about 3e77
    assert joint_states(10, 10, 10, 10) == per**10
    assert joint_states(5, 5, 5, 1) == 25 * 6 * 26 * 26
    assert tabular_parameters(per, 5) == per * 5
    table = space_table(10, 10, 10)
    assert [r["n_agents"] for r in table] == [1, 2, 3, 5, 10]
    assert table[-1]["state_actions"] == joint and table[-1]["joint_actions"] == 5**10


@pytest.mark.parametrize(
    "switches",
    [
        dict(fuel_limit=False),
        dict(start_carrying=True),
        dict(fuel_limit=False, start_carrying=True),
    ],
)
def test_curriculum_levels_exact_policy_matches_its_value(switches):
    # With p_act = 1 every episode is deterministic, so each return must equal its exact value.
    config = DeliveryConfig("delivery_5x5", n_agents=2, p_act=1.0, **switches)
    env = DeliveryEnv(config, batch_size=64, seed=3)
    optimum = joint_optimum(env)
    result = rollout(env, exact_policy(env))
    np.testing.assert_allclose(result.returns, optimum, atol=1e-9)
    if not config.fuel_limit:
        assert (env.fuel == config.f_max).all()
    if config.start_carrying:
        assert result.picked.all()


@pytest.mark.parametrize("map_name", ["delivery_5x5", "delivery_10x10"])
def test_the_sparse_backup_is_the_three_outcome_sum_bit_for_bit(map_name):
    """``SingleDroneModel.backup`` sums each move's three outcomes in order, also where two of
    them land on the same state (a drift into a wall): the gathers it replaces, exactly."""
    config = DeliveryConfig(map=map_name).with_(n_agents=1)
    model = SingleDroneModel.of(config)
    states = (config.f_max + 1) * config.grid.n_cells
    arrive = np.random.default_rng(0).normal(size=(states, 7))
    gathered = model.probs[0] * arrive[model.next_state[0]]
    for k in (1, 2):
        gathered += model.probs[k] * arrive[model.next_state[k]]
    gathered = gathered + model.expected_base[..., None]
    ns = model.next_state
    assert ((ns[0] == ns[1]) | (ns[1] == ns[2])).any()  # duplicates are covered
    np.testing.assert_array_equal(model.backup(arrive), gathered)
