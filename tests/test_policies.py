"""QPolicy (a single-drone network flying every drone), TaskSet / evaluate_on_tasks, and the
exact evaluation of a network's greedy policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import obs_size, onehot_sizes
from dronelib.env.moves import NOOP
from dronelib.env.rollout import rollout
from dronelib.learn.dqn import QNetwork
from dronelib.learn.policy import QPolicy, greedy_policy_values
from dronelib.solve.exact import task_values
from dronelib.solve.table_policy import exact_policy
from dronelib.solve.taskset import TaskSet, evaluate_on_tasks

CFG5 = DeliveryConfig("delivery_5x5")


def cell_table_network(config: DeliveryConfig, table: np.ndarray, noop_bonus=100.0) -> nn.Module:
    """A ReLU network on the one-hot code whose greedy move is ``table[y, x]`` (1..4).

    Hidden unit (x, y) fires (value 1) only when both the x and the y slot are lit; its output
    weights favour the table's move. The do-nothing output is the largest of all (by
    ``noop_bonus``), so an unmasked argmax would always pick it: the mask has to be applied.
    """
    g = config.grid
    w, h = g.width, g.height
    sizes = onehot_sizes(w, h, config.f_max)
    first = nn.Linear(int(sizes.sum()), w * h)
    out = nn.Linear(w * h, 5)
    with torch.no_grad():
        first.weight.zero_()
        first.bias.fill_(-1.0)
        out.weight.zero_()
        out.bias.zero_()
        out.bias[NOOP] = noop_bonus
        for y in range(h):
            for x in range(w):
                unit = y * w + x
                first.weight[unit, x] = 1.0
                first.weight[unit, w + y] = 1.0
                out.weight[int(table[y, x]), unit] = 1.0
    return nn.Sequential(first, nn.ReLU(), out)


class CellTablePolicy:
    """The reference: move ``table[y, x]`` while active, do-nothing otherwise."""

    def __init__(self, table):
        self.table = table

    def act(self, env):
        xy = env.xy(env.cell)
        move = self.table[xy[..., 1], xy[..., 0]]
        return np.where(env.active(), move, NOOP)


def random_table(config, seed):
    g = config.grid
    return np.random.default_rng(seed).integers(1, 5, size=(g.height, g.width))


# -------------------------------------------------------------------------------- QPolicy
def test_qpolicy_reproduces_a_known_policy_on_every_drone():
    config = DeliveryConfig("delivery_10x10", n_agents=3)
    table = random_table(config, 0)
    policy = QPolicy(cell_table_network(config, table), config)
    reference = CellTablePolicy(table)
    env = DeliveryEnv(config, batch_size=64, seed=1)
    env.fuel[:5, 0] = 0  # some drones out of fuel from the start
    for _ in range(40):
        actions = policy.act(env)
        assert actions.shape == (64, 3) and actions.dtype == np.int64
        np.testing.assert_array_equal(actions, reference.act(env))
        mask = env.action_mask()
        assert np.take_along_axis(mask, actions[..., None], axis=2).all()  # mask respected
        env.step(actions)
    assert (~env.active()).any()  # done drones were in the batch


def test_qpolicy_masks_and_start_values():
    config = DeliveryConfig("delivery_5x5", n_agents=2)
    table = random_table(config, 1)
    net = cell_table_network(config, table, noop_bonus=100.0)
    policy = QPolicy(net, config)
    env = DeliveryEnv(config, batch_size=8, seed=2)
    env.fuel[0, 1] = 0  # stuck: only do-nothing is allowed
    q = policy.q_values(env)
    assert q.shape == (8, 2, 5)
    mask = env.action_mask()
    assert np.all(np.isneginf(q[~mask])) and np.all(np.isfinite(q[mask]))
    actions = policy.act(env)
    assert actions[0, 1] == NOOP and np.all(actions[env.active()] >= 1)
    # Q(s0): the active drones' best move is worth 1 (the table's unit), the stuck drone only
    # has do-nothing, worth the bonus.
    start = policy.q_start_values(env)
    assert start.shape == (8, 2)
    assert start[0, 1] == pytest.approx(100.0)
    np.testing.assert_allclose(start[env.active()], 1.0)


class DenseOnly(nn.Module):
    """A QNetwork behind a plain module: QPolicy must take the dense path for it."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, obs):
        return self.inner(obs)


@pytest.mark.parametrize("obs", ["onehot", "relative"])
def test_qpolicy_sparse_first_layer_matches_the_dense_one(obs):
    # A QNetwork on a one-hot code runs its first layer on the hot slots (forward_slots); the
    # Q-values and so every greedy action must be those of the plain forward pass.
    config = DeliveryConfig("delivery_10x10", n_agents=50, shared_cells=True)
    torch.manual_seed(0)
    net = QNetwork(obs_size(obs, 10, 10, config.f_max), 5, (64, 32))
    sparse, dense = QPolicy(net, config, obs), QPolicy(DenseOnly(net), config, obs)
    env = DeliveryEnv(config, batch_size=40, seed=4)
    for _ in range(15):
        q_sparse, q_dense = sparse.q_values(env), dense.q_values(env)
        np.testing.assert_allclose(q_sparse, q_dense, rtol=1e-5, atol=1e-6)
        actions = sparse.act(env)
        np.testing.assert_array_equal(actions, dense.act(env))
        env.step(actions)


def test_qpolicy_rejects_a_joint_network():
    config = DeliveryConfig("delivery_5x5")
    size = int(onehot_sizes(5, 5, config.f_max).sum())
    policy = QPolicy(nn.Linear(size, 25), config)
    with pytest.raises(ValueError, match="5 Q-values"):
        policy.act(DeliveryEnv(config, 4, seed=0))
    with pytest.raises(ValueError, match="obs"):
        QPolicy(nn.Linear(size, 5), config, obs="pixels")


def test_qpolicy_raw_observations():
    # Q = the raw x coordinate times (0, 1, 0, 0, 2): "right" wherever x > 0, else "up".
    config = DeliveryConfig("delivery_5x5")
    net = nn.Linear(7, 5)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.zero_()
        net.bias[1] = 0.5
        net.weight[4, 0] = 1.0
    env = DeliveryEnv(config, 32, seed=3)
    actions = QPolicy(net, config, obs="raw").act(env)[:, 0]
    x = env.xy(env.cell)[:, 0, 0]
    np.testing.assert_array_equal(actions, np.where(x > 0, 4, 1))


# ----------------------------------------------------------------------------- evaluation
def test_evaluate_on_tasks_of_the_exact_policy_reaches_the_optimum():
    out = evaluate_on_tasks(exact_policy, CFG5, n_tasks=2000, seed=4)
    assert out["n_tasks"] == 2000
    lo, hi = out["return_ci95"]
    assert lo <= out["optimum_mean"] <= hi  # the rollouts estimate the exact value
    assert out["ratio_to_optimum"] == pytest.approx(1.0, abs=0.05)
    # The same tasks with the same draws: the exact policy's own rollouts match exactly.
    assert out["return_mean"] == pytest.approx(out["optimal_return_mean"])
    assert out["success_rate"] == pytest.approx(out["optimal_success_rate"])
    env = DeliveryEnv(CFG5, 2000, seed=4)
    np.testing.assert_allclose(
        out["optimum_mean"],
        task_values(CFG5, env.cell, env.task_packet, env.task_dest).mean(),
    )


def test_task_set_replays_the_same_episodes():
    tasks = TaskSet(CFG5, n_tasks=300, seed=5)
    table = random_table(CFG5, 2)
    policy = QPolicy(cell_table_network(CFG5, table), CFG5)
    a, b = tasks.rollout(policy), tasks.rollout(policy)
    np.testing.assert_array_equal(a.returns, b.returns)
    # QPolicy and the reference table policy meet the same draws: identical episodes.
    c = tasks.rollout(CellTablePolicy(table))
    np.testing.assert_array_equal(a.returns, c.returns)
    out = tasks.evaluate(policy)
    assert out["return_mean"] == pytest.approx(a.returns.mean())
    assert out["return_mean"] < out["optimal_return_mean"]
    assert out["ratio_to_optimum"] == pytest.approx(out["return_mean"] / out["optimum_mean"])
    assert "optimal_success_rate" not in tasks.evaluate(policy, optimal=False)


def test_greedy_policy_values_match_monte_carlo_and_stay_below_the_optimum():
    table = random_table(CFG5, 3)
    net = cell_table_network(CFG5, table)
    env = DeliveryEnv(CFG5, batch_size=6, seed=6)
    starts, packets, dests = env.cell[:, 0], env.task_packet[:, 0], env.task_dest[:, 0]
    exact_values = greedy_policy_values(net, CFG5, starts, packets, dests)
    assert exact_values.shape == (6,)
    assert np.all(exact_values <= task_values(CFG5, starts, packets, dests) + 1e-12)
    # Each task 4000 times over, rolled out with the reference policy.
    reps = 4000
    mc = DeliveryEnv(CFG5, batch_size=6 * reps, seed=7)
    xy = env.xy(np.stack([starts, packets, dests]))  # (3, 6, 2)
    mc.reset(
        starts=np.repeat(xy[0], reps, axis=0)[:, None],
        packets=np.repeat(xy[1], reps, axis=0)[:, None],
        destinations=np.repeat(xy[2], reps, axis=0)[:, None],
    )
    returns = rollout(mc, CellTablePolicy(table)).returns.reshape(6, reps)
    se = returns.std(axis=1, ddof=1) / np.sqrt(reps)
    assert np.all(np.abs(returns.mean(axis=1) - exact_values) <= 4 * se + 1e-9)


def test_greedy_table_policy_acts_like_the_network_and_start_values_agree():
    from dronelib.env.encoders import onehot_size
    from dronelib.learn.dqn import QNetwork
    from dronelib.learn.policy import greedy_start_values, greedy_table_policy

    config = DeliveryConfig("delivery_5x5", n_agents=3)
    torch.manual_seed(0)
    net = QNetwork(onehot_size(5, 5, config.f_max), 5, (16,))
    env = DeliveryEnv(config, batch_size=16, seed=4)
    table = greedy_table_policy(net, config, env.task_packet, env.task_dest)
    network = QPolicy(net, config)
    while not env.done().all() and env.t[0] < config.horizon:
        actions = network.act(env)
        np.testing.assert_array_equal(table.act(env), actions)
        env.step(actions)
    env.reset(seed=5)
    single = config.with_(n_agents=1)
    starts, packets, dests = (a.reshape(-1) for a in (env.cell, env.task_packet, env.task_dest))
    all_starts = greedy_start_values(net, single, packets, dests)
    direct = greedy_policy_values(net, single, starts, packets, dests)
    np.testing.assert_allclose(all_starts[np.arange(len(starts)), starts], direct)
