"""The critic of a frozen greedy policy (``learn.critic``) and the files that keep critics:
its oracle (an exact critic tracks perfectly; a fit onto the optimal policy learns its values),
determinism, its bad inputs, PPO files with and without a critic, and ``load_or_fit_critic``'s
reuse and refusal of a file of another kind."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from dronelib.common.io import CorruptFileError
from dronelib.env.delivery import DeliveryConfig, single_drone_tasks
from dronelib.env.encoders import encode, obs_size
from dronelib.learn.critic import (
    CriticConfig,
    fit_critic,
    start_states,
    state_values,
    tracking_report,
)
from dronelib.learn.dqn import DQNConfig, QNetwork
from dronelib.learn.exact_q import TabularQ, TabularV
from dronelib.learn.policy import load_critic, load_q_network, save_q_network
from dronelib.learn.ppo import PPOConfig
from dronelib.study.drone_policy import PPORun, load_or_fit_critic

SMALL = DeliveryConfig("delivery_5x5")
OBS = "onehot"
FIT = CriticConfig(
    hidden=(128, 128),
    train_tasks=300,
    gradient_steps=2_000,
    batch_size=512,
    eval_tasks=100,
    eval_every=1_000,
)
TINY = CriticConfig(hidden=(16,), train_tasks=20, gradient_steps=30, eval_tasks=10)


def network(outputs: int, obs: str = OBS, seed: int = 0, config=SMALL) -> QNetwork:
    torch.manual_seed(seed)
    g = config.grid
    return QNetwork(obs_size(obs, g.width, g.height, config.f_max), outputs, (16,)).eval()


@pytest.fixture(scope="module")
def optimal_fit():
    actor = TabularQ.optimal(SMALL, OBS)
    return actor, fit_critic(actor, SMALL, OBS, FIT)


def test_an_exact_critic_tracks_the_optimal_policy_perfectly():
    actor = TabularQ.optimal(SMALL, OBS)
    report = tracking_report(actor, TabularV(SMALL, OBS), SMALL, OBS, n_tasks=200, seed=5)
    assert report["critic"]["corr"] == pytest.approx(1.0, abs=1e-6)
    assert report["critic"]["rmse"] < 1e-4
    assert report["n_tasks"] == 200 and report["exact_mean"] > 0


def test_a_fit_onto_the_optimal_policy_learns_its_values(optimal_fit):
    actor, result = optimal_fit
    first, last = result.log[0], result.log[-1]
    assert [r["gradient_steps"] for r in result.log] == [0, 1000, 2000]
    assert last["corr"] > 0.95 and last["rmse"] < first["rmse"] / 3
    report = tracking_report(actor, result.critic, SMALL, OBS, n_tasks=100, seed=77)
    assert report["critic"]["corr"] > 0.95


def test_the_fit_is_deterministic():
    actor = network(5)
    result, again = (fit_critic(actor, SMALL, OBS, TINY) for _ in range(2))
    assert result.log == [
        {**r, "wall_s": a["wall_s"]} for r, a in zip(again.log, result.log, strict=True)
    ]
    for a, b in zip(result.critic.parameters(), again.critic.parameters(), strict=True):
        assert torch.equal(a, b)


def test_state_values_match_the_forward_pass_and_refuse_a_policy_network():
    critic = network(1, "relative")
    starts, packets, dests = single_drone_tasks(SMALL, 40, 3)
    states = start_states(SMALL, starts, packets, dests)
    g = SMALL.grid
    x = torch.from_numpy(encode(states, "relative", g.width, g.height, SMALL.f_max))
    with torch.no_grad():
        want = critic(x)[:, 0].double().numpy()
    assert np.allclose(state_values(critic, SMALL, "relative", states, chunk=7), want, atol=1e-5)
    with pytest.raises(ValueError, match="to 1 value"):
        state_values(network(5, "relative"), SMALL, "relative", states)


@pytest.mark.parametrize(
    ("field", "value"),
    [("train_tasks", 0), ("gradient_steps", -1), ("lr", 0.0), ("seed", -1), ("hidden", (0,))],
)
def test_bad_critic_configs_name_their_field(field, value):
    name = "hidden" if field == "hidden" else field
    with pytest.raises((ValueError, TypeError), match=name):
        CriticConfig(**{field: value})


def test_a_ppo_file_keeps_its_critic_and_an_old_one_says_it_has_none(tmp_path, caplog):
    actor, critic = network(5), network(1, seed=2)
    with_critic, without = tmp_path / "ppo.pt", tmp_path / "old_ppo.pt"
    cfg = DQNConfig(hidden=(16,))
    save_q_network(with_critic, actor, SMALL, cfg, OBS, critic=critic, learner="ppo")
    save_q_network(without, actor, SMALL, cfg, OBS, learner="ppo")
    loaded = load_critic(with_critic)
    for a, b in zip(critic.parameters(), loaded.parameters(), strict=True):
        assert torch.equal(a, b)
    with caplog.at_level(logging.WARNING):
        assert load_critic(without) is None
    assert "holds no critic" in caplog.text and str(without) in caplog.text
    # The actor of either file loads as before.
    assert isinstance(load_q_network(without)[0], QNetwork)


def test_load_or_fit_critic_reuses_its_file_and_stops_at_a_file_of_another_kind(tmp_path):
    config = PPOConfig(hidden=(16,), obs=OBS)
    run = PPORun(config, network(5), [], 0.0, True)
    fit = TINY
    path = tmp_path / "critic.pt"
    first = load_or_fit_critic(run, fit, path, SMALL)
    again = load_or_fit_critic(run, fit, path, SMALL)
    assert not first.loaded and again.loaded and again.log == first.log
    for a, b in zip(first.critic.parameters(), again.critic.parameters(), strict=True):
        assert torch.equal(a, b)
    other = tmp_path / "dqn.pt"
    save_q_network(other, network(5), SMALL, DQNConfig(hidden=(16,)), OBS)
    before = other.read_bytes()
    with pytest.raises(CorruptFileError, match="critic"):
        load_or_fit_critic(run, fit, other, SMALL)
    assert other.read_bytes() == before
