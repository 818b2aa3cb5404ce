"""DQN: masked acting and targets, n-step assembly, tasks, learning, determinism, resume, NaN."""

from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest
import torch

from dronelib.env.delivery import DeliveryConfig
from dronelib.env.tabular import Rendezvous
from dronelib.learn import dqn
from dronelib.learn.dqn import (
    CHECKPOINT,
    DQNConfig,
    NStep,
    greedy_returns,
    select_actions,
    td_target,
    train,
)
from dronelib.learn.tasks import DeliveryTask, RendezvousTask
from dronelib.solve.value_iteration import value_iteration

RENDEZVOUS = Rendezvous(2)
make_rendezvous = functools.partial(RendezvousTask, RENDEZVOUS)
make_delivery = functools.partial(DeliveryTask, DeliveryConfig("delivery_5x5"))

# A short run that exercises every moving part: PER, double DQN, n-step, Polyak, checkpoints.
SMALL = DQNConfig(
    total_env_steps=800,
    num_envs=16,
    hidden=(32,),
    batch_size=32,
    buffer_size=500,
    learning_starts=64,
    train_every=4,
    target_update_every=1,
    tau=0.1,
    double_dqn=True,
    n_step=3,
    prioritized=True,
    eval_every=160,
    eval_episodes=8,
    checkpoint_every=160,
)


def weights(result) -> dict:
    return {k: v.clone() for k, v in result.q_network.state_dict().items()}


def without_wall(log: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in log]


def assert_same_run(a, b) -> None:
    np.testing.assert_equal(without_wall(a.log), without_wall(b.log))  # NaN == NaN here
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


# ------------------------------------------------------------------------------ masking
def test_select_actions_only_valid():
    rng = np.random.default_rng(0)
    q = np.array([[9.0, 1.0, 2.0, 8.0, 0.0], [0.0, 5.0, 7.0, 1.0, 3.0]])
    mask = np.array([[False, True, True, False, True], [True, True, False, True, True]])
    # Greedy ignores the larger Q-values of the invalid actions.
    np.testing.assert_array_equal(select_actions(q, mask, 0.0, rng), [2, 1])
    # Exploration: only valid actions, each about equally often.
    draws = np.stack([select_actions(q, mask, 1.0, rng) for _ in range(4000)])
    for row in range(2):
        counts = np.bincount(draws[:, row], minlength=5) / len(draws)
        valid = mask[row]
        assert np.all(counts[~valid] == 0)
        np.testing.assert_allclose(counts[valid], 1 / valid.sum(), atol=0.03)
    with pytest.raises(ValueError, match="at least one valid action"):
        select_actions(q, np.zeros_like(mask), 0.0, rng)


def test_td_target_masks_invalid_and_cuts_only_on_termination():
    next_q = torch.tensor([[10.0, 1.0, 2.0], [10.0, 1.0, 2.0], [3.0, 4.0, 5.0], [1.0, 1.0, 1.0]])
    mask = torch.tensor(
        [[False, True, True], [False, True, True], [True, True, True], [False, False, False]]
    )
    reward = torch.tensor([0.5, 0.5, 0.5, 0.5])
    discount = torch.full((4,), 0.9)
    terminated = torch.tensor([False, True, False, False])
    y = td_target(reward, discount, terminated, mask, next_q)
    # Row 0: the invalid 10 is ignored; row 1: terminated, no bootstrap; row 3: nothing valid.
    torch.testing.assert_close(y, torch.tensor([0.5 + 0.9 * 2.0, 0.5, 0.5 + 0.9 * 5.0, 0.5]))
    # Double DQN: the online argmax is over valid actions too (action 1, not the invalid 0),
    # and the target network values it.
    online = torch.tensor([[99.0, 3.0, 0.0], [0.0, 0.0, 0.0], [0.0, 9.0, 0.0], [0.0, 0.0, 0.0]])
    y = td_target(reward, discount, terminated, mask, next_q, online)
    torch.testing.assert_close(y, torch.tensor([0.5 + 0.9 * 1.0, 0.5, 0.5 + 0.9 * 4.0, 0.5]))


# ------------------------------------------------------------------------------ n-step
def test_nstep_matches_a_naive_per_episode_loop():
    rng = np.random.default_rng(1)
    n, gamma, envs, steps = 3, 0.9, 4, 40
    acc = NStep(n, gamma, envs, obs_dim=1)
    got, want = [], []
    history = [[] for _ in range(envs)]  # naive: the open (obs, action) starts per env
    rewards = [[] for _ in range(envs)]
    for t in range(steps):
        obs = np.arange(envs, dtype=np.float32)[:, None] * 1000 + t
        action = rng.integers(0, 5, envs)
        reward = rng.normal(size=envs)
        terminated = rng.random(envs) < 0.1
        done = terminated | (rng.random(envs) < 0.1)
        nxt = obs + 0.5
        out = acc.push(obs, action, reward, nxt, np.ones((envs, 5), bool), terminated, done)
        got += list(zip(*(out[k].tolist() for k in out), strict=True))
        for e in range(envs):
            history[e].append((obs[e].tolist(), int(action[e])))
            rewards[e].append(reward[e])
            while history[e] and (len(history[e]) == n or done[e]):
                o, a = history[e].pop(0)
                rs = rewards[e][-(len(history[e]) + 1) :]
                ret = sum(gamma**k * r for k, r in enumerate(rs))
                want.append((o, a, ret, nxt[e].tolist(), bool(terminated[e]), len(rs)))
            if done[e]:
                rewards[e] = []
    # The stored discount gamma**k gives the length k of each transition.
    got = sorted(
        (o, a, r, no, te, round(np.log(d) / np.log(gamma))) for o, a, r, no, te, _, d in got
    )
    want = sorted(want)
    assert len(got) == len(want) > steps
    for g, w in zip(got, want, strict=True):
        assert g[:2] == w[:2] and g[3:] == w[3:]
        assert g[2] == pytest.approx(w[2])


# ------------------------------------------------------------------------------ tasks
def test_delivery_task_joint_mask_and_actions():
    task = DeliveryTask(DeliveryConfig("delivery_5x5", n_agents=2), batch_size=6, seed=0)
    assert task.n_actions == 25 and task.observe().shape == (6, task.obs_dim)
    # Stop drone 1 of episode 0 (out of fuel): it may only do nothing.
    task.env.fuel[0, 1] = 0
    per_drone = task.env.action_mask()
    mask = task.action_mask()
    a0, a1 = np.arange(25) % 5, np.arange(25) // 5  # a = a0 + 5 * a1
    np.testing.assert_array_equal(mask, per_drone[:, 0, a0] & per_drone[:, 1, a1])
    assert mask[0].sum() == 4 and mask[1].sum() == 16
    before = task.env.cell.copy()
    task.step(np.where(np.arange(6) == 0, 1 + 5 * 0, 2 + 5 * 3))  # ep 0: (up, noop)
    assert task.env.cell[0, 1] == before[0, 1]
    with pytest.raises(ValueError, match="not allowed"):
        task.step(np.full(6, 0))
    raw = DeliveryTask(DeliveryConfig("delivery_5x5", n_agents=2), 3, 0, obs="raw")
    assert raw.obs_dim == 14 and raw.observe().shape == (3, 14)


def test_rendezvous_task_observations():
    task = RendezvousTask(RENDEZVOUS, batch_size=5, seed=0)
    obs = task.observe()
    assert obs.shape == (5, 50) and np.all(obs.sum(axis=1) == 2)
    all_obs, states = task.all_nonterminal_observations()
    assert all_obs.shape == (624, 50) and len(set(states.tolist())) == 624
    cells = RENDEZVOUS.decode(states)
    np.testing.assert_array_equal(all_obs[np.arange(624), cells[:, 1] + 25], 1.0)
    # Every observation, listed by joint state, and each one's row in that list.
    table = task.observation_table()
    assert table.shape == (625, 50) and table.dtype == np.float32
    np.testing.assert_array_equal(task.observation_index(table), np.arange(625))
    np.testing.assert_array_equal(task.observation_index(all_obs), states)
    np.testing.assert_array_equal(task.observation_index(obs[None]), task.joint_states()[None])


# ------------------------------------------------------------------------------ learning
def test_learns_rendezvous_to_near_exact_optimum():
    v_star, _, _ = value_iteration(RENDEZVOUS.table())
    config = DQNConfig(
        total_env_steps=20_000,
        num_envs=32,
        hidden=(64,),
        batch_size=64,
        buffer_size=20_000,
        learning_starts=500,
        train_every=2,
        target_update_every=200,
        double_dqn=True,
        eps_decay_fraction=0.3,
        eps_end=0.02,
        eval_every=20_000,
        eval_episodes=0,
    )
    result = train(config, make_rendezvous, progress=False)
    task = RendezvousTask(RENDEZVOUS, batch_size=2000, seed=123)
    optimum = v_star[task.joint_states()].mean()
    greedy = greedy_returns(result.q_network, task, RENDEZVOUS.gamma).mean()
    assert optimum - 0.1 < greedy <= optimum + 0.03  # sampling noise is about 0.006
    obs, states = task.all_nonterminal_observations()
    mse = np.mean((result.q_values(obs).max(axis=1) - v_star[states]) ** 2)
    assert mse < 0.01
    assert result.log[-1]["bellman_updates"] == result.log[-1]["gradient_steps"] * 64


# ------------------------------------------------------------------------------ runs
def test_seeded_runs_are_identical():
    a = train(SMALL, make_delivery, progress=False)
    b = train(SMALL, make_delivery, progress=False)
    assert_same_run(a, b)
    rows = a.log
    assert [r["env_steps"] for r in rows] == [0, 160, 320, 480, 640, 800]
    # 4 gradient steps per iteration of 16 env steps, from the iteration that reaches 64 on.
    assert rows[-1]["gradient_steps"] == 4 * ((800 - 64) // 16 + 1)
    c = train(dataclasses.replace(SMALL, seed=1), make_delivery, progress=False)
    assert without_wall(c.log) != without_wall(a.log)


SUBNORMAL = torch.finfo(torch.float32).tiny  # the smallest normal magnitude


def subnormal_moments(result) -> int:
    moments = [
        s[k] for s in result.optimizer_state["state"].values() for k in ("exp_avg", "exp_avg_sq")
    ]
    return sum(int(((m != 0) & (m.abs() < SUBNORMAL)).sum()) for m in moments)


def test_training_flushes_subnormals_and_that_changes_no_weight(monkeypatch):
    # Thousands of gradient steps of a small network: some of Adam's moments decay into
    # subnormals (dead units' weights get zero gradients), which x86 computes ~25x slower.
    config = DQNConfig(
        total_env_steps=300,
        num_envs=4,
        hidden=(16, 16),
        batch_size=32,
        buffer_size=128,
        learning_starts=60,
        gradient_steps=16,
        eval_every=100,
        eval_episodes=4,
    )
    flushed = train(config, make_rendezvous, progress=False)
    assert subnormal_moments(flushed) == 0
    assert torch.tensor([SUBNORMAL / 4]).mul(1.0).item() != 0  # and off again afterwards
    monkeypatch.setattr(torch, "set_flush_denormal", lambda mode: False)
    kept = train(config, make_rendezvous, progress=False)
    assert subnormal_moments(kept) > 0  # the case arose
    assert_same_run(flushed, kept)


def test_training_leaves_new_tensors_unfilled_and_that_changes_no_weight(monkeypatch):
    seen = []

    def eval_fn(q_network):
        seen.append(torch.utils.deterministic.fill_uninitialized_memory)
        return {}

    config = dataclasses.replace(SMALL, eval_every=400)
    unfilled = train(config, make_delivery, eval_fn=eval_fn, progress=False)
    assert seen and not any(seen)
    assert torch.utils.deterministic.fill_uninitialized_memory  # torch's default again
    monkeypatch.setattr(dqn, "FILL_NEW_TENSORS", True)
    filled = train(config, make_delivery, eval_fn=eval_fn, progress=False)
    assert all(seen[len(seen) // 2 :])
    assert_same_run(unfilled, filled)


def test_resume_equals_uninterrupted_run(tmp_path):
    def eval_fn(q_network):  # extra log columns
        return {"q_sum": float(sum(p.sum() for p in q_network.parameters()))}

    full = train(SMALL, make_delivery, eval_fn=eval_fn, log_dir=tmp_path / "a", progress=False)
    # Killed at 608 env steps; the last checkpoint was at 480, so 128 steps are redone.
    part = train(
        SMALL, make_delivery, eval_fn, tmp_path / "b", progress=False, stop_after_env_steps=600
    )
    assert part.log[-1]["env_steps"] == 480 and (tmp_path / "b" / CHECKPOINT).exists()
    resumed = train(SMALL, make_delivery, eval_fn, tmp_path / "b", progress=False)
    assert_same_run(full, resumed)
    assert "q_sum" in resumed.log[-1]
    # The files hold the same table (strict JSON: the step-0 loss is null).
    on_disk = json.loads((tmp_path / "b" / "log.json").read_text())
    assert [r["env_steps"] for r in on_disk] == [r["env_steps"] for r in full.log]
    assert on_disk[0]["loss"] is None
    assert (tmp_path / "b" / "log.csv").read_text().startswith("env_steps,gradient_steps,")
    # A finished run resumes to itself; another config refuses the checkpoint.
    assert_same_run(full, train(SMALL, make_delivery, eval_fn, tmp_path / "a", progress=False))
    other = dataclasses.replace(SMALL, lr=1e-2)
    with pytest.raises(ValueError, match="different DQNConfig"):
        train(other, make_delivery, log_dir=tmp_path / "a", progress=False)
    train(other, make_delivery, log_dir=tmp_path / "a", resume=False, progress=False)


def test_nonfinite_loss_names_the_step():
    config = dataclasses.replace(SMALL, lr=1e30, prioritized=False)
    with pytest.raises(FloatingPointError, match=r"gradient step \d+ \(env step \d+\)"):
        train(config, make_delivery, progress=False)


def test_relabeling_runs_resume_bit_identically_and_need_one_step_targets(tmp_path):
    make = functools.partial(
        DeliveryTask, DeliveryConfig("delivery_5x5"), obs="relative", relabel=0.5
    )
    config = dataclasses.replace(SMALL, n_step=1)
    full = train(config, make, log_dir=tmp_path / "a", progress=False)
    part = train(config, make, log_dir=tmp_path / "b", progress=False, stop_after_env_steps=600)
    assert part.log[-1]["env_steps"] < full.log[-1]["env_steps"]
    assert_same_run(full, train(config, make, log_dir=tmp_path / "b", progress=False))
    # Relabeling changes what is learned (it is not a no-op on the same data).
    plain = functools.partial(DeliveryTask, DeliveryConfig("delivery_5x5"), obs="relative")
    other = train(config, plain, progress=False)
    assert not np.allclose(weights(full)["net.0.weight"], weights(other)["net.0.weight"])
    with pytest.raises(ValueError, match="needs n_step=1"):
        train(dataclasses.replace(config, n_step=3), make, progress=False)


def test_delivery_task_relabel_validation():
    cfg = DeliveryConfig("delivery_5x5")
    for bad in (-0.1, 1.5, "half", True):
        with pytest.raises(ValueError, match="relabel must be"):
            DeliveryTask(cfg, 4, 0, relabel=bad)
    with pytest.raises(ValueError, match="one drone"):
        DeliveryTask(cfg.with_(n_agents=2), 4, 0, relabel=0.5)
