"""Stable-Baselines3 on the default Gymnasium env, as a user runs it: its env checker, DQN, and
sb3-contrib's MaskablePPO reading ``action_masks()``. Optional dev dependencies: skipped when
absent."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from dronelib.env.adapters import DeliveryGymEnv

sb3 = pytest.importorskip("stable_baselines3")
sb3_contrib = pytest.importorskip("sb3_contrib")


@pytest.mark.parametrize("obs", ["raw", "onehot", "relative"])
def test_sb3_check_env_passes_on_the_defaults(obs):
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(DeliveryGymEnv(obs=obs), warn=True)


def test_sb3_dqn_trains_on_the_default_env():
    env = DeliveryGymEnv(obs="onehot", map="delivery_5x5")
    model = sb3.DQN("MlpPolicy", env, learning_starts=200, buffer_size=2_000, seed=0, device="cpu")
    model.learn(total_timesteps=2_000)
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert 0 <= int(action) < 5
    env.step(int(action))  # any action of the space can be stepped, masked or not


def test_maskable_ppo_reads_action_masks_and_only_takes_allowed_actions():
    from sb3_contrib.common.maskable.utils import get_action_masks

    env = DeliveryGymEnv(obs="onehot", map="delivery_5x5")
    model = sb3_contrib.MaskablePPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0)
    model.learn(total_timesteps=1_024)
    obs, info = env.reset(seed=2)
    done = False
    while not done:
        masks = get_action_masks(env)
        assert np.array_equal(masks, info["action_mask"].astype(bool))
        action, _ = model.predict(obs, action_masks=masks, deterministic=True)
        assert masks[int(action)]
        obs, _, terminated, truncated, info = env.step(int(action))
        assert not info["invalid_action"]
        done = terminated or truncated


# --------------------------------------------------------------- the anchor beside our DQN
def test_sb3_check_env_passes_on_the_rendezvous():
    from stable_baselines3.common.env_checker import check_env

    from dronelib.env.adapters import RendezvousGymEnv

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(RendezvousGymEnv(), warn=True)


def test_sb3_kwargs_keep_the_replay_ratio_and_the_env_steps_between_target_updates():
    from dronelib.learn.dqn import DQNConfig
    from dronelib.study.rendezvous import HAND_SET_02, HAND_SET_03, dqn_changes
    from dronelib.study.sb3_anchor import sb3_dqn_kwargs

    fast = sb3_dqn_kwargs(DQNConfig(num_envs=4, **dqn_changes(HAND_SET_02)))
    # 2 gradient steps per env step, 4 env steps per vector step; target every 500 gradient
    # steps = 250 env steps
    assert fast["train_freq"] == (1, "step") and fast["gradient_steps"] == 8
    assert fast["target_update_interval"] == 250
    slow = sb3_dqn_kwargs(DQNConfig(num_envs=4, **dqn_changes(HAND_SET_03)))
    assert slow["train_freq"] == (1, "step") and slow["gradient_steps"] == 1
    assert slow["target_update_interval"] == 800 and slow["batch_size"] == 64
    assert slow["exploration_final_eps"] == 0.02 and slow["policy_kwargs"] == {"net_arch": [64, 64]}
    with pytest.raises(ValueError, match="multiple of num_envs"):
        sb3_dqn_kwargs(DQNConfig(num_envs=4, train_every=6))


def test_sb3_anchor_is_scored_by_the_studys_exact_evaluator():
    from dronelib.study.rendezvous import RendezvousConfig, rendezvous_reference
    from dronelib.study.sb3_anchor import train_sb3_rendezvous

    config = RendezvousConfig().with_(
        dqn=dict(num_envs=4, total_env_steps=400, learning_starts=100, hidden=(16,))
    )
    out = train_sb3_rendezvous(config, seed=0)
    reference = rendezvous_reference(2)
    assert out["optimum"] == reference.optimum
    # Exact over an unbounded horizon: never meeting costs 2 * 0.04 / (1 - 0.99) = 8.
    assert -8.0 - 1e-9 <= out["final_exact_return"] <= reference.optimum + 1e-9
    again = train_sb3_rendezvous(config, seed=0)
    assert again["final_exact_return"] == out["final_exact_return"]  # seeded
