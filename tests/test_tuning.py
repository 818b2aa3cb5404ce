"""The tuning protocol (``study.tuning``) and the rendezvous knobs it tunes."""

import json
from concurrent.futures import ThreadPoolExecutor

import pytest

from dronelib.common.io import CorruptFileError
from dronelib.learn.dqn import DQNConfig
from dronelib.study import tuning
from dronelib.study.rendezvous import (
    HAND_SET_02,
    HAND_SET_03,
    TUNING_SPACE,
    RendezvousConfig,
    dqn_changes,
    final_ratio,
    mean_curve_ratio,
    tune_rendezvous,
    tuning_protocol,
)


def protocol(**changes):
    args = dict(
        claim="C1",
        space={"lr": (1e-3, 1e-4), "batch": (32, 64, 128)},
        budget="100 env steps",
        metric="final return",
        tuning_seeds=(10, 11),
        seeds=(0, 1, 2),
    )
    return tuning.TuningProtocol(**{**args, **changes})


def test_trials_are_the_grid_in_product_order():
    trials = protocol().trials()
    assert len(trials) == 6
    assert trials[0] == {"lr": 1e-3, "batch": 32}
    assert trials[1] == {"lr": 1e-3, "batch": 64}
    assert trials[-1] == {"lr": 1e-4, "batch": 128}


def test_record_chooses_the_best_mean_and_keeps_every_trial():
    p = protocol()
    scores = [[0.1, 0.2], [0.5, 0.1], [0.7, 0.0], [0.4, 0.4], [0.0, 0.0], [0.2, 0.3]]
    record = p.record(scores)
    assert set(record) == set(tuning.RECORD_KEYS)
    assert record["chosen"] == {"lr": 1e-4, "batch": 32}  # mean 0.4, the highest
    assert [t["score"] for t in record["trials"]] == pytest.approx([0.15, 0.3, 0.35, 0.4, 0, 0.25])
    assert record["trials"][2]["scores"] == [0.7, 0.0]
    assert record["tuning_seeds"] == [10, 11] and record["seeds"] == [0, 1, 2]
    assert record["space"] == {"lr": [1e-3, 1e-4], "batch": [32, 64, 128]}
    json.dumps(record)  # JSON as it is
    assert tuning.check_record(record) == record


def test_a_tie_goes_to_the_earlier_trial():
    record = protocol().record([[0.5, 0.5]] * 6)
    assert record["chosen"] == {"lr": 1e-3, "batch": 32}
    scores = [[0.0, 0.0], [0.3, 0.1], [0.1, 0.3], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    assert protocol().record(scores)["chosen"] == {"lr": 1e-3, "batch": 64}


def test_the_protocol_refuses_overlapping_seeds_and_bad_spaces():
    with pytest.raises(ValueError, match=r"disjoint .* both hold \[1\]"):
        protocol(tuning_seeds=(1, 5))
    with pytest.raises(ValueError, match="tuning_seeds must not repeat"):
        protocol(tuning_seeds=(5, 5))
    with pytest.raises(ValueError, match=r"seeds\[0\] must be"):
        protocol(seeds=(-1,))
    with pytest.raises(ValueError, match="space must be a non-empty mapping"):
        protocol(space={})
    with pytest.raises(ValueError, match=r"space\['lr'\] must be a non-empty sequence"):
        protocol(space={"lr": ()})
    with pytest.raises(ValueError, match="metric must be a non-empty description"):
        protocol(metric="")


def test_record_refuses_missing_or_non_finite_scores():
    p = protocol()
    with pytest.raises(ValueError, match="one entry per trial"):
        p.record([[0.0, 0.0]])
    with pytest.raises(ValueError, match=r"scores\[1\] must hold one score per tuning seed"):
        p.record([[0.0, 0.0], [0.0]] + [[0.0, 0.0]] * 4)
    with pytest.raises(ValueError, match=r"scores\[0\] must be finite"):
        p.record([[float("nan"), 0.0]] + [[0.0, 0.0]] * 5)


def test_check_record_names_what_is_wrong():
    record = protocol().record([[0.0, 0.0]] * 6)
    with pytest.raises(ValueError, match="lacks the key"):
        tuning.check_record({k: v for k, v in record.items() if k != "chosen"})
    with pytest.raises(ValueError, match="none of its trials"):
        tuning.check_record({**record, "chosen": {"lr": 1.0, "batch": 1}})
    with pytest.raises(ValueError, match="overlap"):
        tuning.check_record({**record, "seeds": [10]})


def test_tuning_seeds_are_disjoint_from_a_notebooks_seeds():
    reported = set(range(5, 5 + 100))
    assert not reported & set(tuning.tuning_seeds(5, 3))
    assert tuning.tuning_seeds(0, 2) == [tuning.TUNING_SEED_OFFSET, tuning.TUNING_SEED_OFFSET + 1]


# ------------------------------------------------------------------ the rendezvous knobs
def test_the_hand_set_settings_are_the_grids_ends_and_map_onto_the_dqn():
    trials = tuning_protocol("C1", "b", "m", [10], [0]).trials()
    assert len(trials) == 16 and trials[0] == HAND_SET_02 and trials[-1] == HAND_SET_03
    assert dqn_changes(HAND_SET_02) == dict(
        train_every=1,
        gradient_steps=2,
        target_update_every=500,
        eps_decay_fraction=0.3,
        eps_end=0.05,
        batch_size=32,
        buffer_size=4096,
    )
    assert dqn_changes(HAND_SET_03) == dict(
        train_every=4,
        gradient_steps=1,
        target_update_every=200,
        eps_decay_fraction=0.2,
        eps_end=0.02,
        batch_size=64,
        buffer_size=10_000,
    )
    for settings in trials:
        DQNConfig(**dqn_changes(settings))  # every trial is a valid config
    with pytest.raises(ValueError, match=r"unknown knob\(s\) \['lr'\]"):
        dqn_changes({"lr": 1e-3})
    assert set(TUNING_SPACE) == set(HAND_SET_02)


def test_tune_rendezvous_scores_each_trial_over_its_runs_and_seeds():
    p = tuning.TuningProtocol(
        "C1", {"replay_ratio": (0.25, 1.0)}, "300 env steps", "final ratio", (10, 11), (0,)
    )

    def configs_of(settings):
        return [
            RendezvousConfig().with_(
                dqn=dict(
                    hidden=hidden,
                    num_envs=4,
                    total_env_steps=300,
                    learning_starts=100,
                    eval_every=100,
                    eval_episodes=0,
                    **dqn_changes(settings),
                )
            )
            for hidden in ((8,), (4,))
        ]

    record, rows = tune_rendezvous(
        p, configs_of, final_ratio, progress=False, executor=ThreadPoolExecutor(1)
    )
    assert len(rows) == 2 * 2 * 2
    by = {(r["config_index"], r["seed"]): final_ratio(r) for r in rows}
    for k, trial in enumerate(record["trials"]):
        for j, seed in enumerate((10, 11)):
            assert trial["scores"][j] == pytest.approx((by[2 * k, seed] + by[2 * k + 1, seed]) / 2)
    assert mean_curve_ratio(rows[0]) == pytest.approx(
        sum(r["exact_return"] for r in rows[0]["log"]) / len(rows[0]["log"]) / rows[0]["optimum"]
    )


def test_load_or_tune_reads_back_its_own_record_and_retunes_on_any_change(tmp_path):
    path = tmp_path / "models" / "c1_tuning.json"
    calls = []

    def tune_with(p):
        def tune():
            calls.append(p.claim)
            return p.record([[1.0, 2.0]] * len(p.trials()))

        return tune

    p = protocol()
    runs = {"runs": [{"hidden": [8]}]}
    record, loaded = tuning.load_or_tune(p, runs, path, tune_with(p))
    assert not loaded and calls == ["C1"] and tuning.check_record(record) == record
    again, loaded = tuning.load_or_tune(p, runs, path, tune_with(p))
    assert loaded and again == record and calls == ["C1"]
    # Another budget, or other runs, are another protocol: tuned again and replaced.
    other = protocol(budget="200 env steps")
    _, loaded = tuning.load_or_tune(other, runs, path, tune_with(other))
    assert not loaded and len(calls) == 2
    _, loaded = tuning.load_or_tune(other, {"runs": [{"hidden": [16]}]}, path, tune_with(other))
    assert not loaded and len(calls) == 3


def test_load_or_tune_stops_on_a_corrupt_record_naming_the_file(tmp_path):
    path = tmp_path / "c1_tuning.json"
    p = protocol()
    for text in ("{not json", json.dumps({"key": "x", "record": {"claim": "C1"}})):
        path.write_text(text)
        with pytest.raises(CorruptFileError, match="c1_tuning.json"):
            tuning.load_or_tune(p, {}, path, lambda: pytest.fail("must not tune"))
        assert path.read_text() == text  # the user's file is left as it was
