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
