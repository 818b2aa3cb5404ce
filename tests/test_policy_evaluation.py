"""Exact policy evaluation on tables, and a rendezvous Q-network's greedy policy on the joint
table: against value iteration, every deterministic policy of a small grid world (a dense solve
and the brute-force optimum), Monte Carlo, and the greedy rollouts' own action choice."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from torch import nn

from dronelib.env.tabular import GridWorld, Rendezvous, TabularMDP
from dronelib.learn.dqn import GreedyQ, QNetwork
from dronelib.learn.policy import rendezvous_greedy_policy, rendezvous_greedy_values
from dronelib.learn.tasks import RendezvousTask
from dronelib.solve.value_iteration import evaluate_policy, value_iteration

SMALL_MAP = "..G\n.#P"  # 5 free cells, 3 of them non-terminal: 125 deterministic policies


def dense_values(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """V^pi by a dense solve over every state, from ``mdp.dense()`` (independent code)."""
    P, R = mdp.dense()
    states = np.arange(mdp.n_states)
    P_pi, r_pi = P[states, policy], R[states, policy]
    A = np.eye(mdp.n_states) - mdp.gamma * P_pi
    A[mdp.terminal] = 0.0
    A[mdp.terminal, mdp.terminal] = 1.0  # V = 0 on terminal states (needed for gamma = 1)
    return np.linalg.solve(A, np.where(mdp.terminal, 0.0, r_pi))


def monte_carlo(mdp: TabularMDP, policy, episodes: int, steps: int, rng) -> np.ndarray:
    """(S, episodes) sampled discounted returns of ``policy`` from every state."""
    s = np.repeat(np.arange(mdp.n_states), episodes)
    total, discount = np.zeros(len(s)), 1.0
    for _ in range(steps):
        a = policy[s]
        cum = mdp.prob[s, a].cumsum(axis=1)
        k = (rng.random(len(s))[:, None] > cum).sum(axis=1).clip(max=cum.shape[1] - 1)
        live = ~mdp.terminal[s]
        total += np.where(live, discount * mdp.reward[s, a, k], 0.0)
        s = np.where(live, mdp.next_state[s, a, k], s)
        discount *= mdp.gamma
    return total.reshape(mdp.n_states, episodes)


# ---------------------------------------------------------------------------- the solver
def test_the_optimal_policy_of_the_rendezvous_is_worth_v_star():
    mdp = Rendezvous(2).table()
    v_star, _, policy = value_iteration(mdp, tol=1e-13)  # V* within ~1e-11
    np.testing.assert_allclose(evaluate_policy(mdp, policy), v_star, rtol=0, atol=1e-9)


def test_every_policy_of_a_small_grid_world_against_a_dense_solve_and_brute_force():
    mdp = GridWorld(map=SMALL_MAP, gamma=0.9).table()
    live = np.flatnonzero(~mdp.terminal)
    best = np.full(mdp.n_states, -np.inf)
    for actions in itertools.product(range(mdp.n_actions), repeat=len(live)):
        policy = np.zeros(mdp.n_states, np.int64)
        policy[live] = actions
        v = evaluate_policy(mdp, policy)
        np.testing.assert_allclose(v, dense_values(mdp, policy), rtol=0, atol=1e-12)
        best = np.maximum(best, v)
    # The best deterministic policy state by state is the optimum value iteration finds.
    np.testing.assert_allclose(best, value_iteration(mdp, tol=1e-14)[0], rtol=0, atol=1e-12)


def test_values_match_monte_carlo():
    mdp = GridWorld(map=SMALL_MAP, gamma=0.9).table()
    rng = np.random.default_rng(0)
    policy = rng.integers(0, mdp.n_actions, mdp.n_states)
    returns = monte_carlo(mdp, policy, episodes=4000, steps=250, rng=rng)  # 0.9**250 ~ 4e-12
    se = returns.std(axis=1) / np.sqrt(returns.shape[1])
    assert np.all(np.abs(returns.mean(axis=1) - evaluate_policy(mdp, policy)) <= 4 * se + 1e-9)


def test_gamma_one_with_the_aima_optimum_and_a_policy_that_never_ends():
    world = GridWorld()  # AIMA 4x3, gamma = 1
    mdp = world.table()
    v_star, _, policy = value_iteration(mdp, tol=1e-13)
    v = evaluate_policy(mdp, policy)
    np.testing.assert_allclose(v, v_star, rtol=0, atol=1e-9)
    assert v[world.start_state] == pytest.approx(0.7053, abs=1e-4)  # AIMA's Fig. 17.3
    np.testing.assert_allclose(v, dense_values(mdp, policy), rtol=0, atol=1e-12)
    stay = np.zeros(mdp.n_states, np.int64)  # "do nothing" forever: no finite value
    with pytest.raises(ValueError, match="never reaches a terminal state from 9 of 9"):
        evaluate_policy(mdp, stay)


def test_bad_policies_are_refused():
    mdp = GridWorld(gamma=0.9).table()
    with pytest.raises(ValueError, match="shape"):
        evaluate_policy(mdp, np.zeros(3, np.int64))
    with pytest.raises(ValueError, match="integers"):
        evaluate_policy(mdp, np.zeros(mdp.n_states))
    with pytest.raises(ValueError, match="actions in"):
        evaluate_policy(mdp, np.full(mdp.n_states, 5))


# ------------------------------------------------------------- a network on the rendezvous
class TableQ(nn.Module):
    """A "Q-network" that reads the joint state off the rendezvous observation and returns its
    row of a Q table."""

    def __init__(self, problem: Rendezvous, q_table: np.ndarray):
        super().__init__()
        self.problem = problem
        self.q = nn.Parameter(torch.as_tensor(q_table, dtype=torch.float32))

    def forward(self, obs):
        cells = obs.reshape(len(obs), self.problem.n_agents, self.problem.n_cells).argmax(-1)
        return self.q[torch.as_tensor(self.problem.encode(cells.numpy()))]


def test_the_greedy_policy_of_q_star_is_worth_v_star():
    problem = Rendezvous(2)
    mdp = problem.table()
    v_star, q_star, _ = value_iteration(mdp, tol=1e-13)
    values = rendezvous_greedy_values(TableQ(problem, q_star), problem, mdp)
    # float32 Q* may break near-ties another way; every greedy policy of Q* is optimal.
    np.testing.assert_allclose(values, v_star, rtol=0, atol=1e-9)


def test_the_greedy_policy_is_the_rollouts_greedy_action_and_below_v_star():
    problem = Rendezvous(2)
    torch.manual_seed(0)
    net = QNetwork(2 * problem.n_cells, problem.n_joint_actions, (16,))
    policy = rendezvous_greedy_policy(net, problem)
    assert policy.shape == (problem.n_states,) and len(np.unique(policy)) > 1
    task = RendezvousTask(problem, batch_size=problem.n_states, seed=0)
    task.env.cells = problem.decode(np.arange(problem.n_states))  # one episode per joint state
    np.testing.assert_array_equal(GreedyQ(net).act(task), policy)
    values = rendezvous_greedy_values(net, problem)
    np.testing.assert_allclose(values, evaluate_policy(problem.table(), policy), rtol=0, atol=0)
    assert np.all(values <= value_iteration(problem.table())[0] + 1e-9)
    assert values[~problem.table().terminal].min() < -1  # a random network is far from V*
