"""C8's tuning protocol (``study.curriculum``): both arms tuned alike, on validation tasks."""

import pytest

from dronelib.learn.curriculum import STUDY_DQN, CurriculumConfig, run_curriculum
from dronelib.study import curriculum as c8
from dronelib.study.tuning import check_record

BASE = CurriculumConfig(dqn=STUDY_DQN, obs="relative")


def test_the_hand_set_settings_are_the_grids_first_trial_and_the_study_dqns():
    assert c8.C8_HAND_SET == {
        "lr": STUDY_DQN.lr,
        "target_update_every": STUDY_DQN.target_update_every,
    }
    config = c8.arm_config(BASE, "curriculum", c8.C8_HAND_SET)
    assert config == BASE and config.hash() == BASE.hash()  # the former runs' files still match
    plain = c8.arm_config(BASE, "plain", {"lr": 1.5e-3, "target_update_every": 250})
    assert not plain.curriculum and (plain.dqn.lr, plain.dqn.target_update_every) == (1.5e-3, 250)


def test_arm_config_names_a_bad_arm_or_knob():
    with pytest.raises(ValueError, match=r"arm must be one of \['curriculum', 'plain'\]"):
        c8.arm_config(BASE, "dqn", c8.C8_HAND_SET)
    with pytest.raises(ValueError, match=r"unknown knob\(s\) \['gamma'\]"):
        c8.arm_config(BASE, "plain", {**c8.C8_HAND_SET, "gamma": 0.9})


def test_both_arms_get_the_same_protocol_but_for_the_claims_name():
    a, b = (c8.c8_protocol(arm, BASE, (10_000, 10_001), (0, 1, 2)) for arm in c8.ARMS)
    assert (a.claim, b.claim) == ("C8 curriculum", "C8 plain")
    assert (a.space, a.budget, a.metric, a.tuning_seeds, a.seeds) == (
        b.space,
        b.budget,
        b.metric,
        b.tuning_seeds,
        b.seeds,
    )
    assert len(a.trials()) == 4 and "4,000,000 env steps" in a.budget


def test_run_names_keep_the_former_files_for_the_hand_set_settings():
    assert c8.run_name("curriculum", c8.C8_HAND_SET) == "curriculum"
    assert c8.run_name("plain", {"lr": 1.5e-3, "target_update_every": 250}) == "plain_trial3"
    runs = c8.reported_runs(BASE, {"plain": {"lr": 5e-4, "target_update_every": 250}}, "/tmp/x")
    assert [r.name for r in runs] == ["plain_trial1"] and not runs[0].curriculum.curriculum


class FakeSweep:
    """Stands in for ``run_sweep``: a run's score is a function of its arm and settings."""

    def __init__(self):
        self.calls = []

    def __call__(self, runs, seeds, run_fn):
        assert run_fn is run_curriculum
        self.calls.append(runs)
        rows = []
        for run in runs:
            cfg = run.curriculum
            assert cfg.eval_seed == BASE.eval_seed + c8.VALIDATION_SEED_OFFSET
            score = cfg.dqn.lr * 1000 + (cfg.dqn.target_update_every == 250) * (
                1 if cfg.curriculum else -1
            )
            for s in seeds:
                final = {"exact_ratio_to_optimum": score + s * 1e-6}
                rows.append({"status": "ok", "error": None, "seed": s, "final": final})
        return rows


def test_tune_c8_runs_both_arms_in_one_sweep_and_reads_the_records_back(tmp_path):
    fake = FakeSweep()
    out = c8.tune_c8(BASE, (10_000, 10_001), (0, 1, 2), tmp_path, tmp_path / "runs", fake)
    assert len(fake.calls) == 1 and len(fake.calls[0]) == 8  # 4 trials x 2 arms, one sweep
    assert [r.name for r in fake.calls[0]][:2] == ["curriculum_trial0", "curriculum_trial1"]
    (cur, cur_loaded), (plain, plain_loaded) = out["curriculum"], out["plain"]
    assert not cur_loaded and not plain_loaded
    check_record(cur), check_record(plain)
    assert cur["chosen"] == {"lr": 1.5e-3, "target_update_every": 250}
    assert plain["chosen"] == {"lr": 1.5e-3, "target_update_every": 1000}
    assert cur["trials"][0]["scores"] == pytest.approx([0.5 + 0.01, 0.5 + 0.010001])
    again = c8.tune_c8(BASE, (10_000, 10_001), (0, 1, 2), tmp_path, tmp_path / "runs", fake)
    assert len(fake.calls) == 1 and all(loaded for _, loaded in again.values())
    assert again["plain"][0] == plain


def test_a_failed_tuning_run_stops_with_its_traceback(tmp_path):
    def failing(runs, seeds, run_fn):
        return [{"status": "error", "error": "Traceback: boom"} for _ in runs for _ in seeds]

    with pytest.raises(RuntimeError, match="boom"):
        c8.tune_c8(BASE, (10_000,), (0,), tmp_path, tmp_path / "runs", failing)
    assert not list(tmp_path.glob("*.json"))
