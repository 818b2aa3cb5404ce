"""All-goals relabeling: a relabeled transition is exactly what the env does on the new task."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.learn.relabel import relabel

CONFIGS = {
    "full": DeliveryConfig("delivery_10x10"),
    "no_fuel_limit": DeliveryConfig("delivery_10x10", fuel_limit=False),
    "carrying": DeliveryConfig("delivery_5x5", fuel_limit=False, start_carrying=True),
    "small": DeliveryConfig("delivery_5x5"),
}


def flown(config, batch, seed, steps):
    """Real single-drone transitions (state, action, draws, next state, reward), random flights."""
    env = DeliveryEnv(config, batch_size=batch, seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        active = env.active()[:, 0]
        s = env.state()[:, 0]
        actions = np.where(env.active(), rng.integers(1, 5, env.cell.shape), 0)
        draws = rng.random(env.cell.shape)
        reward, *_ = env.step(actions, draws)
        rows = np.flatnonzero(active)
        out.append((s[rows], actions[rows], draws[rows], env.state()[rows, 0], reward[rows]))
        env.reset(mask=env.done(), observe=False)
    return [np.concatenate(parts) for parts in zip(*out, strict=True)]


def replay_on_env(config, state, actions, draws):
    """Step a fresh env set to each (K, 7) state with the given actions and draws."""
    k = len(state)
    env = DeliveryEnv(config, batch_size=k, seed=0)
    w = config.grid.width
    env.cell[:, 0] = state[:, 1] * w + state[:, 0]
    env.fuel[:, 0] = state[:, 2]
    carrying = state[:, 3] < 0
    env.picked[:, 0] = carrying
    env.delivered[:, 0] = False
    env.task_dest[:, 0] = state[:, 6] * w + state[:, 5]
    # A carried packet's cell no longer matters; any cell other than the delivery point does.
    env.task_packet[:, 0] = np.where(carrying, -1, state[:, 4] * w + state[:, 3])
    env.t[:] = 0
    reward, terminated, _, _ = env.step(actions, draws)
    return env.state()[:, 0], reward, terminated, env.action_mask()[:, 0]


@settings(max_examples=25, deadline=None)
@given(st.sampled_from(sorted(CONFIGS)), st.integers(0, 10**6), st.floats(0.0, 1.0))
def test_relabeled_transitions_are_what_the_env_does(name, seed, fraction):
    config = CONFIGS[name]
    s, a, draws, s2, r = flown(config, batch=16, seed=seed, steps=12)
    rng = np.random.default_rng(seed + 1)
    rows = rng.random(len(s)) < fraction
    out = relabel(s, s2, r, config, rng, rows)
    assert np.array_equal(out["state"][~rows], s[~rows])
    assert np.array_equal(out["next_state"][~rows], s2[~rows])
    expect_s2, expect_r, expect_term, expect_mask = replay_on_env(config, out["state"], a, draws)
    assert np.array_equal(out["next_state"], expect_s2)
    assert np.allclose(out["reward"], expect_r)
    assert np.array_equal(out["terminated"], expect_term)
    live = ~expect_term
    assert np.array_equal(out["next_mask"][live], expect_mask[live])
    # New tasks are valid: free cells, the packet and delivery point apart and not underfoot.
    st_ = out["state"]
    free = {tuple(c) for c in config.grid.free_cells}
    assert all(tuple(c) in free for c in st_[:, 5:7])
    here = st_[:, 0:2]
    waiting = st_[:, 3] >= 0
    assert not (st_[~waiting, 5:7] == here[~waiting]).all(axis=1).any()
    assert not (st_[waiting, 3:5] == here[waiting]).all(axis=1).any()
    assert not (st_[waiting, 3:5] == st_[waiting, 5:7]).all(axis=1).any()
    assert np.array_equal(st_[:, 3] < 0, s[:, 3] < 0)  # the phase is kept


def test_relabel_changes_tasks_and_rejects_bad_input():
    config = CONFIGS["full"]
    s, _, _, s2, r = flown(config, batch=64, seed=3, steps=5)
    out = relabel(s, s2, r, config, np.random.default_rng(0))
    assert (out["state"][:, 5:7] != s[:, 5:7]).any(axis=1).mean() > 0.9
    with pytest.raises(ValueError, match=r"\(K, 7\)"):
        relabel(s[:, :6], s2, r, config, np.random.default_rng(0))
    done = s.copy()
    done[0, 5:7] = -1
    with pytest.raises(ValueError, match="active drone"):
        relabel(done, s2, r, config, np.random.default_rng(0))
