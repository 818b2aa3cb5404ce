"""The study's PPO runs: exact scores in the log, saved networks reused, never replaced blindly."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
import torch

from dronelib.common.io import CorruptFileError
from dronelib.env.delivery import DeliveryConfig
from dronelib.study.drone_policy import exact_scorer, final_scores, load_or_train_ppo
from dronelib.study.profiles import ppo_config

CFG5 = DeliveryConfig(map="delivery_5x5")


def test_ppo_runs_are_saved_reused_and_retrained_only_for_another_config(tmp_path, caplog):
    config = dataclasses.replace(ppo_config("smoke", 0), total_env_steps=4_096, eval_every=2_048)
    scorer = exact_scorer(CFG5, 20, seed=1)
    path = tmp_path / "ppo.pt"
    first = load_or_train_ppo(config, path, CFG5, scorer)
    assert not first.loaded and path.exists()
    assert [row["env_steps"] for row in first.log] == [0, 2048, 4096]
    assert all("ratio_to_optimum" in row and "regret_mean" in row for row in first.log)
    again = load_or_train_ppo(config, path, CFG5, scorer)
    assert again.loaded and again.wall_s == first.wall_s
    np.testing.assert_equal(again.log, first.log)  # NaN-aware: step 0 has no losses yet
    for a, b in zip(first.actor.parameters(), again.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    assert final_scores(again)["env_steps"] == 4096
    other = dataclasses.replace(config, seed=1)
    with caplog.at_level(logging.WARNING):
        retrained = load_or_train_ppo(other, path, CFG5, scorer)
    assert not retrained.loaded and str(path) in caplog.text


def test_a_corrupt_saved_run_stops_with_its_path(tmp_path):
    path = tmp_path / "ppo.pt"
    path.write_bytes(b"not a torch file")
    with pytest.raises(CorruptFileError, match="ppo.pt"):
        load_or_train_ppo(ppo_config("smoke", 0), path, CFG5)
    assert path.read_bytes() == b"not a torch file"
