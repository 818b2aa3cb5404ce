"""Exact single-drone Q-values as a network (``dronelib.learn.exact_q.TabularQ``), the policy
Q-values of the solver they read (``SingleDroneModel.q_values(..., table)``), and the decoder
of observations back to states (``env.encoders.decode``)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import OBS_KINDS, decode, drone_states, encode
from dronelib.learn.dqn import QNetwork
from dronelib.learn.exact_q import TabularQ
from dronelib.learn.policy import greedy_table
from dronelib.solve.single_drone import SingleDroneModel

CFG = DeliveryConfig("delivery_5x5")
G = CFG.grid
SHAPE = (G.width, G.height, CFG.f_max)
FREE = np.flatnonzero(~G.blocked.reshape(-1))


@st.composite
def states(draw, n=12):
    """(n, 7) eq. 16 states of single drones: any free cell and fuel, picked or not,
    delivered or not."""
    rows = []
    for _ in range(n):
        cell, packet, dest = (int(draw(st.sampled_from(FREE))) for _ in range(3))
        carrying = draw(st.booleans())
        state = drone_states(G.width, cell, draw(st.integers(0, CFG.f_max)), packet, dest, carrying)
        if draw(st.booleans()):
            state[..., 5:7] = -1  # delivered
        rows.append(state)
    return np.stack(rows)


@given(states())
@settings(max_examples=60, deadline=None)
def test_decode_inverts_every_encoding(state):
    for kind in OBS_KINDS:
        np.testing.assert_array_equal(decode(encode(state, kind, *SHAPE), kind, *SHAPE), state)


def tasks(n, seed=0):
    env = DeliveryEnv(CFG, n, seed)
    return env.cell[:, 0], env.task_packet[:, 0], env.task_dest[:, 0]


def every_state(packets, dests):
    """(K, 2, F, C') eq. 16 states of each task at every (phase, fuel >= 1, free cell), and
    their flat (phase, fuel, cell) indices."""
    phase, fuel, cell = np.meshgrid([0, 1], np.arange(1, CFG.f_max + 1), FREE, indexing="ij")
    k = np.arange(len(packets))[:, None, None, None]
    s = drone_states(G.width, cell[None], fuel[None], packets[k], dests[k], phase[None] == 1)
    return s, (phase, fuel, cell)


@pytest.mark.parametrize("obs", ["relative", "onehot", "raw"])
def test_optimal_tabular_q_is_the_solvers_q_star_at_every_state(obs):
    _, packets, dests = tasks(20)
    s, (phase, fuel, cell) = every_state(packets, dests)
    net = TabularQ.optimal(CFG, obs)
    with torch.no_grad():
        q = net(torch.from_numpy(encode(s.reshape(-1, 7), obs, *SHAPE))).numpy()
    q = q.reshape(*s.shape[:-1], 5)
    want = SingleDroneModel.of(CFG).q_values(packets, dests)  # (K, 2, F, C, 4)
    np.testing.assert_allclose(q[..., 1:], want[:, phase, fuel - 1, cell], rtol=0, atol=1e-6)
    assert (q[..., 0] == 0).all()  # do-nothing is never allowed while flying
    assert net.solved_tasks == len(np.unique(packets * G.n_cells + dests))


def test_done_drones_get_zero_and_a_carrying_drone_needs_only_its_delivery_point():
    net = TabularQ.optimal(CFG, "relative")
    dest, packet = int(FREE[3]), int(FREE[7])
    rows = np.concatenate(
        [
            drone_states(G.width, FREE[:4], 0, packet, dest, False),  # out of fuel
            drone_states(G.width, FREE[:4], CFG.f_max, -1, -1, True),  # delivered
            drone_states(G.width, FREE[:4], CFG.f_max, packet, dest, True),  # carrying
        ]
    )
    rows[4:8, 5:7] = -1
    with torch.no_grad():
        q = net(torch.from_numpy(encode(rows, "relative", *SHAPE))).numpy()
    assert (q[:8] == 0).all()
    carry = SingleDroneModel.of(CFG).q_values([packet], [dest])[0, 1, CFG.f_max - 1, FREE[:4]]
    np.testing.assert_allclose(q[8:, 1:], carry, atol=1e-6)


def test_policy_q_follows_the_policy_after_the_first_move():
    """Q^pi(s, pi(s)) is V^pi(s) at t = 0 (the solver's exact policy evaluation), for every
    active state of a network's greedy policy; with the optimal policy, Q^pi is Q*."""
    _, packets, dests = tasks(15, seed=3)
    torch.manual_seed(0)
    network = QNetwork(int(encode(np.zeros((1, 7), int), "relative", *SHAPE).shape[1]), 5, (16,))
    table = greedy_table(network, CFG, packets, dests, "relative")
    model = SingleDroneModel.of(CFG)
    q = model.q_values(packets, dests, table)  # (K, 2, F, C, 4)
    v = model.evaluate(packets, dests, table).values  # (K, 2, F + 1, C)
    moves = table[:, :, 1:, :].astype(np.int64) - 1
    followed = np.take_along_axis(q, moves[..., None], axis=-1)[..., 0]
    np.testing.assert_allclose(followed[..., FREE], v[:, :, 1:, FREE], atol=1e-9)
    optimal = model.optimal(packets, dests, with_policy=True).policy
    np.testing.assert_allclose(
        model.q_values(packets, dests, optimal), model.q_values(packets, dests)
    )
    # As a network: the policy's own Q, state by state.
    net = TabularQ.of_policy(network, CFG, "relative")
    s, (phase, fuel, cell) = every_state(packets, dests)
    with torch.no_grad():
        got = net(torch.from_numpy(encode(s.reshape(-1, 7), "relative", *SHAPE))).numpy()
    got = got.reshape(*s.shape[:-1], 5)[..., 1:]
    np.testing.assert_allclose(got, q[:, phase, fuel - 1, cell], atol=1e-6)


def test_tables_grow_across_calls_and_a_copy_shares_them():
    net = TabularQ.optimal(CFG, "relative")
    starts, packets, dests = tasks(60, seed=5)
    s = drone_states(G.width, starts, CFG.f_max, packets, dests, False)
    obs = torch.from_numpy(encode(s, "relative", *SHAPE))
    with torch.no_grad():
        whole = net(obs).numpy()
        fresh = TabularQ.optimal(CFG, "relative")
        parts = np.concatenate([fresh(obs[i : i + 7]).numpy() for i in range(0, 60, 7)])
    np.testing.assert_array_equal(whole, parts)
    assert copy.deepcopy(net) is net
    assert not list(net.parameters())


def test_bad_input_names_the_field():
    with pytest.raises(ValueError, match="obs"):
        TabularQ.optimal(CFG, "pixels")
    with pytest.raises(ValueError, match="config"):
        TabularQ.optimal("delivery_5x5", "relative")
    with pytest.raises(ValueError, match="policy"):
        TabularQ.of_policy(np.zeros(3), CFG, "relative")
    with pytest.raises(ValueError, match=r"obs must have shape \(B, 80\)"):
        TabularQ.optimal(CFG, "relative")(torch.zeros(2, 7))
