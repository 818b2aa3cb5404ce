"""The profile table: every notebook's sizes in every profile, and the study's curriculum run."""

from __future__ import annotations

import dataclasses

import pytest

from dronelib.learn.curriculum import STUDY_DQN
from dronelib.study import results
from dronelib.study.pipeline import NOTEBOOK_FILE, REPO_ROOT
from dronelib.study.profiles import PROFILES, DQNSizes, sizes, study_config


def test_every_notebook_has_sizes_in_every_profile():
    paths = (REPO_ROOT / "notebooks").glob("*.ipynb")
    notebooks = {path.stem for path in paths if NOTEBOOK_FILE.match(path.name)}
    assert set(PROFILES) == notebooks
    for notebook, table in PROFILES.items():
        assert set(table) == set(results.PROFILES), notebook
        full, smoke = table["full"], table["smoke"]
        assert type(full) is type(smoke), notebook
        for field in dataclasses.fields(full):  # the smoke profile is the study made small
            assert getattr(smoke, field.name) <= getattr(full, field.name), (notebook, field.name)


def test_sizes_reads_the_table_and_names_what_exists():
    assert sizes("02_dqn", "smoke") is PROFILES["02_dqn"]["smoke"]
    with pytest.raises(ValueError, match=r"profile must be one of \['full', 'smoke'\], got 'mid'"):
        sizes("02_dqn", "mid")
    with pytest.raises(ValueError, match="notebook must be one of .*'02_dqn'"):
        sizes("02", "smoke")
    with pytest.raises(ValueError, match="c1_seeds must be an integer >= 1"):
        dataclasses.replace(PROFILES["02_dqn"]["smoke"], c1_seeds=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        PROFILES["02_dqn"]["smoke"].c1_seeds = 3
    assert isinstance(sizes("02_dqn", "full"), DQNSizes)


def test_study_config_profiles_share_the_learner_and_differ_in_size():
    full, smoke = study_config("full"), study_config("smoke")
    table = sizes("05_curriculum", "full")
    assert full.dqn.total_env_steps == table.total_env_steps
    assert full.level_steps == table.level_steps and full.eval_tasks == table.eval_tasks
    assert smoke.dqn.total_env_steps < full.dqn.total_env_steps
    same = ("hidden", "lr", "batch_size", "prioritized", "double_dqn", "n_step", "num_envs")
    assert all(getattr(full.dqn, k) == getattr(STUDY_DQN, k) for k in same)
    assert all(getattr(smoke.dqn, k) == getattr(STUDY_DQN, k) for k in same)
    assert study_config("full").hash() == full.hash() != study_config("full", 1).hash()
    with pytest.raises(ValueError, match="profile must be one of"):
        study_config("medium")
