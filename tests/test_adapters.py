"""The Gymnasium and PettingZoo adapters: the ecosystems' own checkers, and agreement with the
core env (same seed and actions, same numbers)."""

from __future__ import annotations

import importlib
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import RecordEpisodeStatistics
from pettingzoo.test import parallel_api_test, parallel_seed_test

from dronelib.env import adapters
from dronelib.env.adapters import (
    DeliveryGymEnv,
    DeliveryParallelEnv,
    DeliveryVectorEnv,
    GridWorldGymEnv,
)
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import encode, obs_size, onehot_observation
from dronelib.env.tabular import GridWorld
from dronelib.learn.policy import QPolicy, load_q_network
from dronelib.study.pipeline import REPO_ROOT

NOOP, UP, DOWN, LEFT, RIGHT = range(5)
MOVING = np.array([0, 1, 1, 1, 1], np.int8)
DONE = np.array([1, 0, 0, 0, 0], np.int8)

# Deterministic 5x5 tasks (p_act = 1). The 5x5 map: row 1 has a block at (1, 1), (3, 2) is F.
DELIVER_IN_TWO = {"starts": [(0, 0)], "packets": [(1, 0)], "destinations": [(2, 0)]}
FAR_TASK = {"starts": [(0, 0)], "packets": [(4, 4)], "destinations": [(0, 4)]}


def random_valid(rng: np.random.Generator, mask: np.ndarray) -> np.ndarray:
    """A random allowed action per row of (..., 5) masks (a move if any is allowed)."""
    return np.where(mask[..., 1] == 1, rng.integers(1, 5, size=mask.shape[:-1]), NOOP)


# ------------------------------------------------------------------------- ecosystem checkers
@pytest.mark.parametrize(
    "env_id, kwargs",
    [
        ("dronelib/Delivery-v0", {"obs": "raw"}),
        ("dronelib/Delivery-v0", {"obs": "onehot"}),
        ("dronelib/Delivery-v0", {"obs": "relative"}),
        ("dronelib/Delivery5x5-v0", {"obs": "raw"}),
        ("dronelib/GridWorld-v0", {}),
        ("dronelib/GridWorld-v0", {"map": "gridworld_5x5"}),
    ],
)
def test_gymnasium_check_env_passes_without_warnings(env_id, kwargs):
    # check_env samples actions without the mask: the defaults must take them.
    # Made through the registry so that the unwrapped env has a spec: check_env then also
    # checks the render modes, seeded determinism of observations and close().
    env = gym.make(env_id, render_mode="ansi", **kwargs).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)


@pytest.mark.parametrize("n_agents", [1, 3])
@pytest.mark.parametrize("map_name", ["delivery_5x5", "delivery_10x10"])
def test_pettingzoo_parallel_api_and_seed_tests(n_agents, map_name):
    def make():
        return DeliveryParallelEnv(n_agents=n_agents, map=map_name)  # the defaults

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(make(), num_cycles=200)
        parallel_seed_test(make)


def test_registration_is_idempotent_and_makes_every_env():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # re-registering an id would warn "Overriding"
        importlib.reload(adapters)
        adapters.register_envs()
    assert isinstance(gym.make("dronelib/Delivery-v0").unwrapped, adapters.DeliveryGymEnv)
    assert gym.make("dronelib/Delivery5x5-v0").unwrapped.config.grid.width == 5
    assert isinstance(gym.make("dronelib/GridWorld-v0").unwrapped, adapters.GridWorldGymEnv)
    vec = gym.make_vec("dronelib/Delivery-v0", num_envs=4)
    assert isinstance(vec.unwrapped, adapters.DeliveryVectorEnv) and vec.num_envs == 4
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP


# --------------------------------------------------------------------------- single drone
def test_gym_env_spaces_and_overrides():
    env = DeliveryGymEnv(map="delivery_5x5", f_max=7)
    assert env.config.f_max == 7 and env.action_space == gym.spaces.Discrete(5)
    box = env.observation_space
    assert box.dtype == np.int64 and box.shape == (7,)
    np.testing.assert_array_equal(box.low, [0, 0, 0, -1, -1, -1, -1])
    np.testing.assert_array_equal(box.high, [4, 4, 7, 4, 4, 4, 4])
    onehot = DeliveryGymEnv(obs="onehot").observation_space
    assert onehot.dtype == np.float32 and onehot.shape == (10 + 10 + 11 + 4 * 11,)
    with pytest.raises(ValueError, match="single-agent"):
        DeliveryGymEnv(n_agents=2)
    with pytest.raises(ValueError, match="obs"):
        DeliveryGymEnv(obs="pixels")


def test_gym_env_matches_core_env_for_the_same_seed():
    cfg = DeliveryConfig()
    env, core = DeliveryGymEnv(cfg), DeliveryEnv(cfg, batch_size=1)
    rng = np.random.default_rng(3)
    obs, info = env.reset(seed=11)
    core.reset(seed=11)
    np.testing.assert_array_equal(obs, core.state()[0, 0])
    for _ in range(cfg.horizon):
        action = int(random_valid(rng, info["action_mask"]))
        obs, reward, terminated, truncated, info = env.step(action)
        r, term, trunc, _ = core.step(np.array([[action]]))
        np.testing.assert_array_equal(obs, core.state()[0, 0])
        assert reward == r[0] and terminated == term[0] and truncated == trunc[0]
        np.testing.assert_array_equal(info["action_mask"], core.action_mask()[0, 0])
        if terminated or truncated:
            break
    assert terminated or truncated


def test_gym_env_deliver_pick_and_terminate_with_explicit_task():
    env = DeliveryGymEnv(map="delivery_5x5", p_act=1.0)
    obs, info = env.reset(options=DELIVER_IN_TWO)
    np.testing.assert_array_equal(obs, [0, 0, 5, 1, 0, 2, 0])
    np.testing.assert_array_equal(info["action_mask"], MOVING)
    obs, reward, terminated, truncated, info = env.step(RIGHT)
    assert info["reward_pick"] == pytest.approx(0.1) and info["reward_move"] == -0.04
    assert reward == pytest.approx(0.06) and not terminated and not truncated
    obs, reward, terminated, truncated, info = env.step(RIGHT)
    np.testing.assert_array_equal(obs, [2, 0, 3, -1, -1, -1, -1])
    assert info["reward_deliver"] == 1.0 and reward == pytest.approx(0.96)
    assert terminated and not truncated
    np.testing.assert_array_equal(info["action_mask"], DONE)


def test_gym_env_out_of_fuel_terminates_and_horizon_truncates():
    env = DeliveryGymEnv(map="delivery_5x5", p_act=1.0, f_max=1)
    env.reset(options=FAR_TASK)
    *_, terminated, truncated, info = env.step(RIGHT)
    assert terminated and not truncated and info["action_mask"].tolist() == DONE.tolist()
    env = DeliveryGymEnv(map="delivery_5x5", p_act=1.0, horizon=2)
    env.reset(options=FAR_TASK)
    # Up at row 0 bumps the wall: no fuel used, -0.04 each, truncated at t = T = 2.
    assert env.step(UP)[2:4] == (False, False)
    obs, reward, terminated, truncated, _ = env.step(UP)
    assert (terminated, truncated, reward) == (False, True, -0.04) and obs[2] == 5


def test_gym_env_onehot_is_the_encoding_of_the_raw_state():
    raw, hot = DeliveryGymEnv(), DeliveryGymEnv(obs="onehot")
    o_raw, _ = raw.reset(seed=5)
    o_hot, _ = hot.reset(seed=5)
    for action in (RIGHT, DOWN, DOWN, LEFT):
        np.testing.assert_array_equal(o_hot, onehot_observation(o_raw, 10, 10, 10))
        o_raw = raw.step(action)[0]
        o_hot = hot.step(action)[0]


@pytest.mark.parametrize("obs", ["onehot", "relative"])
def test_every_adapter_encodes_like_the_study(obs):
    def code(state):
        return encode(np.asarray(state), obs, 10, 10, 10)

    raw, coded = DeliveryGymEnv(), DeliveryGymEnv(obs=obs)
    assert coded.observation_space.shape == (obs_size(obs, 10, 10, 10),)
    o_raw, _ = raw.reset(seed=3)
    o_coded, _ = coded.reset(seed=3)
    np.testing.assert_array_equal(o_coded, code(o_raw))
    assert coded.observation_space.contains(o_coded)
    vec = DeliveryVectorEnv(2, obs=obs)
    obs_v, _ = vec.reset(seed=1)
    np.testing.assert_array_equal(obs_v, code(vec.core.state()[:, 0]))
    par = DeliveryParallelEnv(DeliveryConfig(n_agents=2), obs=obs)
    obs_p, _ = par.reset(seed=2)
    np.testing.assert_array_equal(obs_p["drone_1"], code(par.core.state()[0, 1]))


def test_the_study_drone_policy_flies_in_the_gymnasium_env():
    """The committed drone policy (PPO, relative encoding), flown greedily through the Gymnasium
    env, takes the actions and earns the return it does on the study's own env."""
    net, delivery, meta = load_q_network(REPO_ROOT / "models" / "ppo_seed0.pt")
    assert meta["obs"] == "relative"
    env = DeliveryGymEnv(delivery, obs="relative")
    core = DeliveryEnv(delivery, batch_size=1, seed=11)
    policy = QPolicy(net, delivery, "relative")
    obs, info = env.reset(seed=11)
    done, total = False, 0.0
    while not done:
        with torch.no_grad():
            q = net(torch.as_tensor(obs)[None]).numpy()[0]
        action = int(np.where(info["action_mask"].astype(bool), q, -np.inf).argmax())
        assert action == policy.act(core)[0, 0]
        obs, reward, terminated, truncated, info = env.step(action)
        core_reward = core.step(np.array([[action]]))[0][0]
        assert reward == core_reward
        total += reward
        done = terminated or truncated
    assert np.array_equal(env.core.state(), core.state())


def test_gym_env_rejects_invalid_actions():
    env = DeliveryGymEnv(invalid_action="raise")
    env.reset(seed=0)
    for bad in (5, -1, 1.5, np.array([1, 2])):
        with pytest.raises(ValueError):
            env.step(bad)
    with pytest.raises(ValueError, match="not allowed"):
        env.step(NOOP)  # the drone can fly: do-nothing is masked (4.1.2)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"start": (0, 0)})
    with pytest.raises(ValueError, match="together"):
        env.reset(options={"starts": [(0, 0)]})


def test_gym_env_random_mode_replaces_a_forbidden_action_by_an_allowed_one():
    env = DeliveryGymEnv(map="delivery_5x5", p_act=1.0, invalid_action="random")
    seen = set()
    for seed in range(12):
        env.reset(seed=seed, options=FAR_TASK)
        obs, reward, *_, info = env.step(NOOP)
        assert info["invalid_action"] and reward == -0.04  # a move was made in its place
        seen.add(tuple(obs[:2]))
    assert seen == {(0, 0), (1, 0), (0, 1)}  # up/left bump the walls, down, right
    env.reset(seed=0)
    assert not env.step(RIGHT)[-1]["invalid_action"]
    with pytest.raises(ValueError):
        env.step(7)  # outside Discrete(5) is always an error


def test_gym_env_render_and_returned_data_is_fresh():
    env = DeliveryGymEnv(render_mode="ansi")
    obs, info = env.reset(seed=1)
    text = env.render()
    assert isinstance(text, str) and text.count("\n") >= 10 and "t = 0" in text
    obs2, *_, info2 = env.step(RIGHT)
    assert not np.shares_memory(obs, obs2)
    assert not np.shares_memory(info["action_mask"], info2["action_mask"])
    assert DeliveryGymEnv().render() is None


# ----------------------------------------------------------------------------- grid world
def test_gridworld_deterministic_paths_and_truncation():
    env = GridWorldGymEnv(p_act=1.0)
    s, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["action_mask"], np.ones(5))
    assert env.world.cell_of(s) == (0, 2)  # AIMA: bottom left
    total = 0.0
    for a in (UP, UP, RIGHT, RIGHT, RIGHT):
        s, r, terminated, truncated, _ = env.step(a)
        total += r
    assert terminated and not truncated and env.world.cell_of(s) == (3, 0)
    assert total == pytest.approx(1.0 - 5 * 0.04)
    env.reset(options={"start": (2, 1)})
    s, r, terminated, _, _ = env.step(RIGHT)  # into the -1 penalty cell
    assert terminated and r == pytest.approx(-1.04)
    env = GridWorldGymEnv(p_act=1.0, max_episode_steps=3)
    env.reset()
    results = [env.step(NOOP)[2:4] for _ in range(3)]
    assert results == [(False, False), (False, False), (False, True)]


def test_gridworld_samples_the_table_probabilities():
    env = GridWorldGymEnv(GridWorld(p_act=0.8), max_episode_steps=None)
    mdp = env.mdp
    s0 = env.world.start_state
    counts: dict[int, int] = {}
    env.reset(seed=0)
    n = 4000
    for _ in range(n):
        env.state = s0  # sample the same (state, action) again
        s, *_ = env.step(UP)
        counts[s] = counts.get(s, 0) + 1
    expected: dict[int, float] = {}
    for k in range(3):
        nxt = int(mdp.next_state[s0, UP, k])
        expected[nxt] = expected.get(nxt, 0.0) + float(mdp.prob[s0, UP, k])
    assert set(counts) <= set(expected)
    for state, p in expected.items():
        # 4 standard errors: fails by chance about once in 15 000 runs.
        assert abs(counts.get(state, 0) / n - p) < 4 * np.sqrt(p * (1 - p) / n) + 1e-9


# ----------------------------------------------------------------------------- vector env
def test_vector_env_shapes_and_spaces():
    vec = DeliveryVectorEnv(8)
    obs, info = vec.reset(seed=0)
    assert obs.shape == (8, 7) and obs.dtype == np.int64 and obs in vec.observation_space
    assert vec.single_observation_space.shape == (7,) and vec.action_space.shape == (8,)
    assert info["action_mask"].shape == (8, 5) and info["action_mask"].dtype == np.int8
    obs, reward, terminated, truncated, info = vec.step(np.full(8, RIGHT))
    assert reward.shape == terminated.shape == truncated.shape == (8,)
    assert reward.dtype == np.float64 and terminated.dtype == np.bool_
    assert info["reward_move"].shape == (8,) and obs in vec.observation_space
    hot = DeliveryVectorEnv(3, obs="onehot")
    obs, _ = hot.reset(seed=0)
    assert obs.shape == (3, 75) and obs.dtype == np.float32 and obs in hot.observation_space
    np.testing.assert_array_equal(obs.sum(axis=1), np.full(3, 7.0))


def test_vector_env_autoreset_next_step():
    vec = DeliveryVectorEnv(2, map="delivery_5x5", p_act=1.0, horizon=3)
    task = {k: [v[0], v[0]] for k, v in DELIVER_IN_TWO.items()}
    # Episode 0 delivers in 2 steps (terminated); episode 1 bumps the wall to the horizon.
    obs, _ = vec.reset(seed=0, options=task)
    vec.step(np.array([RIGHT, UP]))
    obs, reward, terminated, truncated, info = vec.step(np.array([RIGHT, UP]))
    assert terminated.tolist() == [True, False] and truncated.tolist() == [False, False]
    np.testing.assert_array_equal(info["action_mask"][0], DONE)
    # Next step: episode 0 restarts (its action is ignored, even a forbidden one), reward 0.
    obs, reward, terminated, truncated, info = vec.step(np.array([RIGHT, UP]))
    assert reward[0] == 0.0 and not terminated[0] and not truncated[0]
    assert truncated.tolist() == [False, True] and vec.core.t.tolist() == [0, 3]
    assert obs[0, 2] == 5 and obs[0, 3] >= 0  # full fuel, packet not yet picked
    np.testing.assert_array_equal(info["action_mask"][0], MOVING)
    obs, reward, terminated, truncated, _ = vec.step(np.array([UP, NOOP]))
    assert reward[1] == 0.0 and vec.core.t.tolist() == [1, 0]
    assert not truncated.any()


def test_vector_env_same_seed_same_trajectory_and_matches_core_env():
    n, steps = 16, 250  # 250 > 2 horizons: several restarts per episode
    cfg = DeliveryConfig(map="delivery_5x5")
    a, b = DeliveryVectorEnv(n, cfg), DeliveryVectorEnv(n, cfg)
    core = DeliveryEnv(cfg, batch_size=n)
    rng = np.random.default_rng(0)
    oa, ia = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    core.reset(seed=7)
    ended = np.zeros(n, bool)
    restarts = 0
    for _ in range(steps):
        actions = random_valid(rng, ia["action_mask"])
        oa, ra, ta, ua, ia = a.step(actions)
        ob, rb, tb, ub, _ = b.step(actions)
        # The documented order on the core env: step all (dummy moves for ended episodes,
        # whose actions are ignored), then restart the episodes that had ended.
        act = np.where(ended, np.where(core.active()[:, 0], UP, NOOP), actions)[:, None]
        rc, tc, uc, _ = core.step(act)
        core.reset(mask=ended)
        rc[ended], tc[ended], uc[ended] = 0.0, False, False
        restarts += ended.sum()
        ended = tc | uc
        for x, y in ((oa, ob), (ra, rb), (ta, tb), (ua, ub)):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(oa, core.state()[:, 0])
        np.testing.assert_array_equal(ra, rc)
        np.testing.assert_array_equal(ta, tc)
        np.testing.assert_array_equal(ua, uc)
    assert restarts > n  # the autoreset path was exercised
    c, _ = DeliveryVectorEnv(n, cfg).reset(seed=8)
    assert not np.array_equal(c, a.reset(seed=7)[0])


def test_vector_env_works_with_gymnasium_episode_statistics():
    # RecordEpisodeStatistics follows the declared NEXT_STEP mode: its returns must be ours.
    vec = RecordEpisodeStatistics(DeliveryVectorEnv(4, map="delivery_5x5"))
    rng = np.random.default_rng(1)
    _, info = vec.reset(seed=3)
    running = np.zeros(4)
    ours, theirs = [], []
    for _ in range(200):
        _, reward, terminated, truncated, info = vec.step(random_valid(rng, info["action_mask"]))
        running += reward
        done = terminated | truncated
        if done.any():
            ours.extend(running[done])
            theirs.extend(info["episode"]["r"][info["_episode"]])
            running[done] = 0.0
    assert len(ours) > 4
    np.testing.assert_allclose(ours, theirs, rtol=1e-6)


def test_vector_env_disabled_autoreset_and_reset_mask():
    vec = DeliveryVectorEnv(
        2, map="delivery_5x5", p_act=1.0, horizon=1, autoreset_mode=AutoresetMode.DISABLED
    )
    assert vec.metadata["autoreset_mode"] == AutoresetMode.DISABLED
    vec.reset(seed=0)
    _, _, _, truncated, _ = vec.step(np.array([UP, UP]))
    assert truncated.all()
    with pytest.raises(RuntimeError, match="reset_mask"):
        vec.step(np.array([UP, UP]))
    before = vec.core.get_state()
    vec.reset(options={"reset_mask": np.array([False, True])})
    after = vec.core.get_state()
    assert after["t"].tolist() == [1, 0] and after["cell"][0] == before["cell"][0]
    with pytest.raises(RuntimeError):  # episode 0 has still ended
        vec.step(np.array([UP, UP]))
    vec.reset(options={"reset_mask": np.array([True, False])})
    assert vec.step(np.array([UP, UP]))[3].all()  # both restarted: steps again
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.array([1, 0])})
    with pytest.raises(ValueError, match="SAME_STEP"):
        DeliveryVectorEnv(2, autoreset_mode="SameStep")


def test_vector_env_rejects_invalid_actions_and_seeds():
    vec = DeliveryVectorEnv(3, invalid_action="raise")
    vec.reset(seed=0)
    for bad in (np.array([1, 2]), np.array([1, 2, 5]), np.array([1.0, 2.0, 3.0])):
        with pytest.raises(ValueError):
            vec.step(bad)
    with pytest.raises(ValueError, match="not allowed"):
        vec.step(np.array([RIGHT, NOOP, RIGHT]))
    with pytest.raises(ValueError, match="one int"):
        vec.reset(seed=[1, 2, 3])
    lax = DeliveryVectorEnv(3)  # the default: a forbidden action becomes a random allowed one
    lax.reset(seed=0)
    *_, info = lax.step(np.array([RIGHT, NOOP, RIGHT]))
    assert info["invalid_action"].tolist() == [False, True, False]


# --------------------------------------------------------------------------- many drones
def test_parallel_env_rewards_and_states_match_core_env():
    cfg = DeliveryConfig(n_agents=3)
    env, core = DeliveryParallelEnv(cfg), DeliveryEnv(cfg, batch_size=1)
    assert env.observation_space("drone_1") is env.observation_space("drone_1")
    assert env.action_space("drone_2") is env.action_space("drone_2")
    obs, infos = env.reset(seed=4)
    core.reset(seed=4)
    rng = np.random.default_rng(0)
    while env.agents:
        np.testing.assert_array_equal(env.state(), core.state()[0].reshape(-1))
        acts = {a: int(random_valid(rng, infos[a]["action_mask"])) for a in env.agents}
        live = list(env.agents)
        full = np.zeros((1, 3), np.int64)
        for a, v in acts.items():
            full[0, int(a.split("_")[1])] = v
        obs, rewards, terms, truncs, infos = env.step(acts)
        r, _, trunc, info = core.step(full)
        assert set(obs) == set(rewards) == set(terms) == set(truncs) == set(infos) == set(live)
        assert sum(rewards.values()) == pytest.approx(r[0])  # finished drones earn nothing
        for a in live:
            i = int(a.split("_")[1])
            np.testing.assert_array_equal(obs[a], core.state()[0, i])
            assert terms[a] == info["agent_done"][0, i]
            assert truncs[a] == (trunc[0] and not info["agent_done"][0, i])
            np.testing.assert_array_equal(infos[a]["action_mask"], core.action_mask()[0, i])
        assert env.agents == [a for a in live if not (terms[a] or truncs[a])]
    assert core.t[0] <= cfg.horizon


def test_parallel_env_one_drone_leaves_the_others_fly_on_to_the_horizon():
    env = DeliveryParallelEnv(n_agents=2, map="delivery_5x5", p_act=1.0, horizon=3)
    task = {
        "starts": [(0, 0), (4, 4)],
        "packets": [(1, 0), (4, 3)],
        "destinations": [(2, 0), (0, 4)],
    }
    env.reset(options=task)
    env.step({"drone_0": RIGHT, "drone_1": DOWN})
    _, rewards, terms, truncs, infos = env.step({"drone_0": RIGHT, "drone_1": DOWN})
    assert terms == {"drone_0": True, "drone_1": False} and not any(truncs.values())
    assert rewards["drone_0"] == pytest.approx(0.96) and env.agents == ["drone_1"]
    np.testing.assert_array_equal(infos["drone_0"]["action_mask"], DONE)
    with pytest.raises(ValueError, match="live"):
        env.step({"drone_0": NOOP, "drone_1": DOWN})  # drone_0 has left
    _, rewards, terms, truncs, _ = env.step({"drone_1": DOWN})
    assert truncs == {"drone_1": True} and terms == {"drone_1": False}
    assert env.agents == [] and env.step({}) == ({}, {}, {}, {}, {})


def test_parallel_env_drone_done_on_the_horizon_step_is_terminated_not_truncated():
    env = DeliveryParallelEnv(n_agents=2, map="delivery_5x5", p_act=1.0, horizon=2)
    task = {
        "starts": [(0, 0), (4, 4)],
        "packets": [(1, 0), (4, 3)],
        "destinations": [(2, 0), (0, 4)],
    }
    env.reset(options=task)
    env.step({"drone_0": RIGHT, "drone_1": DOWN})
    _, _, terms, truncs, _ = env.step({"drone_0": RIGHT, "drone_1": DOWN})
    assert terms == {"drone_0": True, "drone_1": False}
    assert truncs == {"drone_0": False, "drone_1": True} and env.agents == []


def test_parallel_env_invalid_actions_and_seeding():
    env = DeliveryParallelEnv(n_agents=3, map="delivery_5x5", invalid_action="raise")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not allowed"):
        env.step({"drone_0": NOOP, "drone_1": UP, "drone_2": UP})
    with pytest.raises(ValueError, match="missing"):
        env.step({"drone_0": UP, "drone_1": UP})
    with pytest.raises(ValueError):
        env.step({"drone_0": UP, "drone_1": UP, "drone_2": 9})

    def trajectory(seed):
        e = DeliveryParallelEnv(n_agents=3, map="delivery_5x5")
        obs, infos = e.reset(seed=seed)
        out = [e.state()]
        rng = np.random.default_rng(0)
        while e.agents:
            e.step({a: int(random_valid(rng, infos[a]["action_mask"])) for a in e.agents})
            infos = {a: {"action_mask": e.core.action_mask()[0, int(a[-1])]} for a in e.agents}
            out.append(e.state())
        return np.array(out)

    np.testing.assert_array_equal(trajectory(5), trajectory(5))
    assert not np.array_equal(trajectory(5)[0], trajectory(6)[0])


def test_action_masks_agree_with_the_observation():
    # Allowed moves exactly while the drone has not delivered and has fuel (4.1.2).
    env = DeliveryGymEnv(map="delivery_5x5")
    env.action_space.seed(2)
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        done = False
        while not done:
            mask = info["action_mask"]
            can_fly = obs[5] != -1 and obs[2] > 0
            np.testing.assert_array_equal(mask, MOVING if can_fly else DONE)
            action = env.action_space.sample(mask=mask)  # Gymnasium's own masked sampler
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            assert terminated == (obs[5] == -1 or obs[2] == 0)
        np.testing.assert_array_equal(info["action_mask"], DONE if terminated else MOVING)


# ------------------------------------------------------------------------------ rendezvous
def test_rendezvous_gym_env_passes_the_checker_and_observes_like_the_study():
    from dronelib.env.tabular import Rendezvous
    from dronelib.learn.tasks import RendezvousTask

    env = gym.make("dronelib/Rendezvous-v0").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)
    problem = Rendezvous(n_agents=2)
    task = RendezvousTask(problem, batch_size=1, seed=0)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.shape == (50,) and env.action_space.n == 25
    np.testing.assert_array_equal(obs, task.encode_cells(env.core.cells)[0])
    a, b = adapters.RendezvousGymEnv(), adapters.RendezvousGymEnv()
    a.reset(seed=7), b.reset(seed=7)
    for action in np.random.default_rng(0).integers(0, 25, size=60):
        out_a, out_b = a.step(int(action)), b.step(int(action))
        np.testing.assert_array_equal(out_a[0], out_b[0])
        assert out_a[1:] == out_b[1:]
        if out_a[2] or out_a[3]:
            a.reset(), b.reset()


def test_rendezvous_gym_env_terminates_on_the_meeting_cell_and_rejects_bad_input():
    env = adapters.RendezvousGymEnv(n_agents=1, p_act=1.0)
    env.reset(seed=0)
    m = env.problem.meeting_cell
    env.core.cells[:] = m - 1 if m % 5 else m + 1  # beside it, in the same row
    move = 4 if m % 5 else 3  # right onto it, or left
    _, reward, terminated, truncated, _ = env.step(move)
    assert terminated and not truncated and reward == pytest.approx(1.0 - 0.04)
    with pytest.raises(ValueError, match=r"action must be one integer in 0\.\.4"):
        env.step(5)
    with pytest.raises(ValueError, match="takes no options"):
        env.reset(options={"start": 1})
    with pytest.raises(ValueError, match="not both"):
        adapters.RendezvousGymEnv(env.problem, n_agents=2)
