"""The upper-bound bench and the PPO learner: small runs that must learn, deterministically."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.learn.bench import BenchConfig, exact_targets, fit_exact, visited_states
from dronelib.learn.dqn import QNetwork
from dronelib.learn.policy import greedy_policy_values
from dronelib.learn.ppo import (
    MASKED_LOGIT,
    PPOConfig,
    fold_normalisation,
    masked_logits,
    train_ppo,
)
from dronelib.solve.exact import task_values
from dronelib.solve.single_drone import SingleDroneModel
from dronelib.solve.table_policy import exact_policy

CFG5 = DeliveryConfig(map="delivery_5x5")


def test_exact_q_values_are_the_optimal_values_at_t0():
    model = SingleDroneModel.of(CFG5)
    q = model.q_values([1, 7], [12, 20])
    best = model.optimal([1, 7], [12, 20])
    np.testing.assert_allclose(q.max(axis=-1), best.values[:, :, 1:], atol=1e-12)


def test_visited_states_are_active_states_of_the_optimal_policy():
    env = DeliveryEnv(CFG5, 6, seed=2)
    pairs = visited_states(env, exact_policy(env), repeats=2)
    size = (CFG5.f_max + 1) * CFG5.grid.n_cells
    phase, rest = np.divmod(pairs[:, 1], size)
    fuel, cell = np.divmod(rest, CFG5.grid.n_cells)
    assert set(phase.tolist()) <= {0, 1} and (fuel >= 1).all()
    assert not CFG5.grid.blocked.reshape(-1)[cell].any()
    starts = env.cell[:, 0]
    first = pairs[: len(starts)]  # the first recorded step is every task's start
    assert (first[:, 1] % CFG5.grid.n_cells == starts[first[:, 0]]).all()


@pytest.mark.parametrize("loss", ["classification", "regression", "advantage"])
def test_bench_fits_the_exact_targets(loss):
    config = BenchConfig(
        loss=loss,
        hidden=(64,),
        train_tasks=100,
        eval_tasks=100,
        gradient_steps=600,
        batch_size=256,
        eval_every=600,
        lr=3e-3,
    )
    result = fit_exact(config, CFG5)
    first, last = result.log[0], result.log[-1]
    assert last["regret_mean"] < 0.6 * first["regret_mean"]
    assert last["gradient_steps"] == 600


def test_shared_targets_give_the_same_fit_and_must_be_this_fits():
    config = BenchConfig(hidden=(16,), train_tasks=20, eval_tasks=20, gradient_steps=40)
    config = dataclasses.replace(config, batch_size=32, eval_every=20)
    targets = exact_targets(config, CFG5)
    assert not targets.q.flags.writeable and not targets.optimum.flags.writeable
    for other in (dataclasses.replace(config, loss="regression", states="optimal"), config):
        alone, shared = fit_exact(other, CFG5), fit_exact(other, CFG5, targets=targets)
        drop = lambda log: [{k: v for k, v in r.items() if k != "wall_s"} for r in log]  # noqa: E731
        assert drop(shared.log) == drop(alone.log)
    for wrong in (dataclasses.replace(config, seed=1), dataclasses.replace(config, eval_tasks=21)):
        with pytest.raises(ValueError, match="targets must be exact_targets"):
            fit_exact(wrong, CFG5, targets=targets)
    with pytest.raises(ValueError, match="targets must be exact_targets"):
        fit_exact(config, DeliveryConfig(), targets=targets)


def test_masked_logits_never_choose_a_forbidden_action():
    net = torch.nn.Linear(3, 5)
    mask = torch.tensor([[False, True, True, True, True], [True, False, False, False, False]])
    logits = masked_logits(net, torch.randn(2, 3), mask)
    assert (logits[~mask] == MASKED_LOGIT).all()
    assert torch.softmax(logits, 1)[~mask].max() == 0


ENV = DeliveryEnv(CFG5, 200, seed=5)
TASKS = ENV.cell[:, 0], ENV.task_packet[:, 0], ENV.task_dest[:, 0]


def exact_value(actor):
    return {"value": float(greedy_policy_values(actor, CFG5, *TASKS, "relative").mean())}


def small_ppo(seed=0, **changes):
    config = PPOConfig(
        seed=seed,
        total_env_steps=40_960,
        num_envs=64,
        num_steps=32,
        hidden=(64, 64),
        minibatch_size=512,
        epochs=2,
        lr=3e-3,
        lr_end=1e-3,
        eval_every=40_960,
        threads=1,
        bf16=False,
    )
    config = dataclasses.replace(config, **changes)
    return train_ppo(config, CFG5, eval_fn=exact_value, progress=False)


def test_ppo_learns_and_is_deterministic():
    a, b = small_ppo(), small_ppo()
    for x, y in zip(a.actor.state_dict().values(), b.actor.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    first, last = a.log[0], a.log[-1]
    assert first["env_steps"] == 0 and last["env_steps"] == 40_960 and last["updates"] > 0
    assert last["value"] > first["value"] + 0.2
    assert last["value"] <= task_values(CFG5, *TASKS).mean() + 1e-9


def test_sparse_input_ppo_is_the_same_learner():
    """Hot slots and an embedding sum in place of the dense code: the same networks at the
    start (the same init, the same outputs up to rounding), and a run that learns as well."""
    sparse, dense = small_ppo(sparse_input=True), small_ppo()
    first, last = sparse.log[0], sparse.log[-1]
    assert first["value"] == pytest.approx(dense.log[0]["value"], abs=1e-6)
    assert last["value"] > first["value"] + 0.2
    assert abs(last["value"] - dense.log[-1]["value"]) < 0.1


def test_a_smaller_critic_is_trained_kept_and_read_back_with_its_widths(tmp_path):
    from dronelib.learn.policy import load_critic, save_q_network

    run = small_ppo(critic_hidden=(16,))
    assert [m.out_features for m in run.critic.net if isinstance(m, torch.nn.Linear)] == [16, 1]
    assert run.log[-1]["value"] > run.log[0]["value"] + 0.2
    path = tmp_path / "ppo.pt"
    save_q_network(path, run.actor, CFG5, run.config, "relative", critic=run.critic, learner="ppo")
    loaded = load_critic(path)
    for a, b in zip(run.critic.parameters(), loaded.parameters(), strict=True):
        assert torch.equal(a, b)


def test_critic_hidden_enters_the_saved_fields_only_when_set():
    same = PPOConfig(critic_hidden=None)
    assert "critic_hidden" not in same.saved_fields() and same.critic_widths == same.hidden
    config = PPOConfig(critic_hidden=[64, 64])
    assert config.critic_hidden == (64, 64) and config.critic_widths == (64, 64)
    assert config.saved_fields()["critic_hidden"] == (64, 64)


def test_a_clipped_critic_learns_and_enters_the_saved_fields_only_when_set():
    run = small_ppo(value_clip=0.2)
    assert run.log[-1]["value"] > run.log[0]["value"] + 0.2
    assert run.config.saved_fields()["value_clip"] == 0.2
    assert "value_clip" not in PPOConfig().saved_fields()


def test_a_folded_normalisation_reads_the_raw_code_as_the_net_reads_the_normalised_one():
    torch.manual_seed(0)
    net = QNetwork(12, 5, (16, 16))
    mean, std = torch.rand(12), torch.rand(12) + 0.1
    x = (torch.rand(64, 12) < 0.3).float()
    folded = fold_normalisation(net, mean, std)
    torch.testing.assert_close(folded(x), net((x - mean) / std), rtol=1e-5, atol=1e-5)
    assert not torch.equal(folded.net[0].weight, net.net[0].weight)  # a copy, net untouched


def test_normalised_ppo_learns_and_hands_out_the_actor_it_scored():
    run = small_ppo(obs_norm=True)
    again = small_ppo(obs_norm=True)
    pairs = zip(run.actor.state_dict().values(), again.actor.state_dict().values(), strict=True)
    for x, y in pairs:
        assert torch.equal(x, y)
    assert run.log[-1]["value"] > run.log[0]["value"] + 0.2
    # The last row scored the actor handed out, which reads the raw code.
    assert exact_value(run.actor)["value"] == pytest.approx(run.log[-1]["value"], abs=1e-9)
    assert not torch.equal(run.actor.net[0].weight, small_ppo().actor.net[0].weight)
    assert run.config.saved_fields()["obs_norm"] is True
    assert "obs_norm" not in PPOConfig().saved_fields()


def test_a_curriculum_run_trains_each_level_in_turn_and_learns():
    run = small_ppo(curriculum=(0.25, 0.25), eval_every=5 * 2048)
    again = small_ppo(curriculum=(0.25, 0.25), eval_every=5 * 2048)
    pairs = zip(run.actor.state_dict().values(), again.actor.state_dict().values(), strict=True)
    for x, y in pairs:
        assert torch.equal(x, y)
    assert [row["level"] for row in run.log] == [0, 0, 1, 2, 2]
    assert run.log[-1]["value"] > run.log[0]["value"] + 0.2
    assert run.config.saved_fields()["curriculum"] == (0.25, 0.25)
    assert "curriculum" not in PPOConfig().saved_fields()
    plain = small_ppo()
    assert not torch.equal(run.actor.net[0].weight, plain.actor.net[0].weight)


def test_ppo_config_names_bad_fields():
    for bad in ((0.5, 0.5), (0.2, 0.2, 0.2), (), (-0.1,), 0.3, ("a",)):
        with pytest.raises(ValueError, match="curriculum"):
            PPOConfig(curriculum=bad)
    with pytest.raises(ValueError, match="obs_norm"):
        PPOConfig(obs_norm=True, sparse_input=True)
    with pytest.raises(ValueError, match="obs_norm"):
        PPOConfig(obs_norm="yes")
    with pytest.raises(ValueError, match="value_clip"):
        PPOConfig(value_clip=0.0)
    with pytest.raises(ValueError, match="critic_hidden"):
        PPOConfig(critic_hidden=(64, 0))
    with pytest.raises(ValueError, match="critic_hidden"):
        PPOConfig(critic_hidden="64")
    with pytest.raises(ValueError, match="sparse_input"):
        PPOConfig(sparse_input=True, obs="raw")
    with pytest.raises(ValueError, match="sparse_input"):
        PPOConfig(sparse_input=1)
    with pytest.raises(ValueError, match="minibatch_size"):
        PPOConfig(num_envs=4, num_steps=4, minibatch_size=32)
    with pytest.raises(ValueError, match="minibatch_size"):
        PPOConfig(minibatch_size=1)
    with pytest.raises(ValueError, match="obs"):
        PPOConfig(obs="pixels")


class Constant(torch.nn.Module):
    """Q = c for every move (and do-nothing): its error against Q* is c - Q*."""

    def __init__(self, c):
        super().__init__()
        self.c = c
        self.anchor = torch.nn.Parameter(torch.zeros(1))

    def forward(self, obs):
        return torch.full((obs.shape[0], 5), self.c) + 0 * self.anchor


def test_q_error_probe_measures_against_the_exact_q():
    from dronelib.learn.diagnostics import QErrorProbe

    probe = QErrorProbe(CFG5, 20, seed=3, obs="onehot")
    zero, one = probe(Constant(0.0)), probe(Constant(1.0))
    assert zero == probe(Constant(0.0))  # the same tasks and slips every time
    assert one["q_bias"] == pytest.approx(zero["q_bias"] + 1.0)
    assert one["q_error_sd"] == pytest.approx(zero["q_error_sd"])
    assert zero["q_rmse"] >= abs(zero["q_bias"]) - 1e-12
    assert 0.0 <= zero["greedy_optimal"] <= 1.0 and zero["visited_states"] >= 20
