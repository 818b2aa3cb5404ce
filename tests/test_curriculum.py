"""Curriculum (Section 5.4): level configs, promotion, the network carried over, saved policy."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.learn import curriculum as cur
from dronelib.learn.curriculum import (
    CurriculumConfig,
    CurriculumRunConfig,
    level_configs,
    level_dqn_configs,
    load_or_train_curriculum,
    promoted,
    read_policy,
    run_curriculum,
    train_curriculum,
)
from dronelib.learn.dqn import DQNConfig, train
from dronelib.learn.policy import config_hash, load_q_network, stored_hash
from dronelib.learn.tasks import DeliveryTask

# Tiny runs on the 5x5 map: a few hundred env steps, a one-layer network, 4 eval tasks.
TINY_DQN = DQNConfig(
    total_env_steps=320,
    num_envs=8,
    hidden=(16,),
    batch_size=16,
    buffer_size=500,
    learning_starts=16,
    train_every=8,
    target_update_every=10,
    eval_every=40,
    eval_episodes=0,
)
TINY = CurriculumConfig(
    dqn=TINY_DQN,
    map="delivery_5x5",
    level_steps=(80, 80),
    thresholds=(1.01, 1.01),  # never reached: each level runs its budget
    eval_tasks=4,
    level_eval_tasks=4,
)


def weights(module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def problem(config: DeliveryConfig) -> tuple:
    names = "n_agents f_max horizon p_act gamma r_deliver r_pick r_refuel r_move fuel_limit"
    fields = tuple(getattr(config, name) for name in names.split())
    return (config.grid.text(), *fields, config.start_carrying)


class Spy:
    """``dronelib.dqn.train`` that records what each level started from and ended with."""

    def __init__(self):
        self.calls = []

    def __call__(self, config, make_task, **kw):
        result = train(config, make_task, **kw)
        self.calls.append(
            dict(config=config, init=kw.get("init_state"), end=weights(result.q_network))
        )
        return result


# ---------------------------------------------------------------------------------- levels
def test_level_configs_are_the_three_levels_of_section_5_4():
    l1, l2, l3 = level_configs()
    assert (l1.start_carrying, l1.fuel_limit) == (True, False)
    assert (l2.start_carrying, l2.fuel_limit) == (False, False)
    assert (l3.start_carrying, l3.fuel_limit) == (False, True)
    assert problem(l3) == problem(DeliveryConfig())  # level 3 is the full problem
    for level in (l1, l2):
        assert level.grid.text() == l3.grid.text()
        assert (level.f_max, level.horizon, level.gamma) == (l3.f_max, l3.horizon, l3.gamma)
    # One network for every level: the same observation size and 5 actions.
    tasks = [DeliveryTask(level, batch_size=2, seed=0) for level in (l1, l2, l3)]
    assert len({(t.obs_dim, t.n_actions) for t in tasks}) == 1
    assert tasks[0].n_actions == 5
    env = DeliveryEnv(l1, batch_size=50, seed=0)
    assert env.picked.all()  # level 1: navigate to the delivery point with the packet on board
    assert [problem(c) for c in CurriculumConfig(curriculum=False).levels()] == [problem(l3)]


def test_level_budgets_seeds_and_exploration():
    cfg = TINY.with_(level_eps_start=(0.4, 0.2))
    budgets = level_dqn_configs(cfg)
    assert [c.total_env_steps for c in budgets] == [80, 80, 160]
    assert [c.eps_start for c in budgets] == [TINY_DQN.eps_start, 0.4, 0.2]
    assert len({c.seed for c in budgets}) == 3
    # The last level gets what the earlier ones left over.
    assert level_dqn_configs(cfg, used=[16, 48])[-1].total_env_steps == 320 - 64
    with pytest.raises(ValueError, match="leave env steps"):
        TINY.with_(level_steps=(200, 120))
    with pytest.raises(ValueError, match="entries"):
        TINY.with_(thresholds=(0.9,))


def test_config_checks_name_the_field_and_the_allowed_values():
    for changes, message in (
        (dict(level_steps=(80, 0)), r"level_steps\[1\] must be an integer >= 1"),
        (dict(thresholds=(0.9, -0.1)), r"thresholds\[1\] must be in \[0.0, inf\]"),
        (dict(level_eps_start=(1.5, 0.2)), r"level_eps_start\[0\] must be in \[0.0, 1.0\]"),
        (dict(curriculum="no"), "curriculum must be True or False"),
        (dict(eval_tasks=0), "eval_tasks must be an integer >= 1"),
        (dict(dqn={"total_env_steps": 1}), "leave env steps"),
        (dict(obs="pixels"), "obs must be one of"),
    ):
        with pytest.raises(ValueError, match=message):
            TINY.with_(**changes)
    with pytest.raises(ValueError, match="dqn must be a DQNConfig"):
        CurriculumConfig(dqn=dataclasses.asdict(TINY_DQN))


# ------------------------------------------------------------------------------- promotion
def test_promotion_rule():
    assert promoted({"level_success_rate": 0.95}, 0.95)
    assert not promoted({"level_success_rate": 0.94}, 0.95)
    assert not promoted({}, 0.5)


def test_promotion_on_threshold_and_on_budget():
    # Threshold 0 is passed at the first evaluation (env step 0): level 1 takes no steps.
    quick = train_curriculum(TINY.with_(thresholds=(0.0, 1.01)))
    assert quick.switches[0]["env_steps"] == 0
    assert quick.switches[1]["env_steps"] == 80  # level 2 ran out of its budget
    # The last level takes the rest: curriculum and baseline see the same env steps.
    assert quick.log[-1]["env_steps"] == TINY_DQN.total_env_steps
    assert quick.log[-1]["level"] == 3
    # Unreachable thresholds: every level runs its whole budget.
    full = train_curriculum(TINY)
    assert [s["env_steps"] for s in full.switches] == [80, 160]
    assert full.log[-1]["env_steps"] == TINY_DQN.total_env_steps
    base = train_curriculum(TINY.with_(curriculum=False))
    assert base.switches == [] and {row["level"] for row in base.log} == {3}
    assert base.log[-1]["env_steps"] == TINY_DQN.total_env_steps


def test_one_log_table_with_levels_and_cumulative_counters():
    result = train_curriculum(TINY)
    log = result.log
    assert [row["level"] for row in log] == sorted(row["level"] for row in log)
    assert {row["level"] for row in log} == {1, 2, 3}
    for key in ("env_steps", "gradient_steps", "bellman_updates", "wall_s"):
        values = [row[key] for row in log]
        assert values == sorted(values), key
    for row in log:
        for key in ("return_mean", "ratio_to_optimum", "success_rate", "level_success_rate"):
            assert np.isfinite(row[key])
    # The exact yardsticks: the Q-error probe on every row, the exact scores every
    # exact_every rows and on the last.
    for row in log:
        assert {"q_rmse", "q_bias", "q_error_sd", "greedy_optimal"} <= row.keys()
        assert 0 <= row["greedy_optimal"] <= 1 and row["q_rmse"] >= abs(row["q_bias"]) - 1e-9
    exact = [i for i, row in enumerate(log) if "exact_ratio_to_optimum" in row]
    assert exact[: len(exact) - 1] == list(range(0, len(log), TINY.exact_every))[: len(exact) - 1]
    assert exact[-1] == len(log) - 1 and "exact_regret_mean" in log[-1]
    # A switch is where the next level's first row sits.
    for switch in result.switches:
        first = next(row for row in log if row["level"] == switch["level"])
        assert first["env_steps"] == switch["env_steps"]
        assert first["bellman_updates"] == switch["bellman_updates"]


# ------------------------------------------------------------------------ carried network
def test_network_is_carried_from_level_to_level():
    spy = Spy()
    result = train_curriculum(TINY, train_fn=spy)
    assert len(spy.calls) == 3
    assert spy.calls[0]["init"] is None  # level 1 starts from the seeded init
    for before, after in zip(spy.calls, spy.calls[1:], strict=False):
        assert same(after["init"]["q"], before["end"])  # level k+1 starts where k ended
        assert after["init"]["optimizer"]["state"]  # Adam's moments come along
    assert same(weights(result.q_network), spy.calls[-1]["end"])


def test_without_optimizer_carry_only_the_weights_move_on():
    spy = Spy()
    train_curriculum(TINY.with_(carry_optimizer=False), train_fn=spy)
    assert all(call["init"]["optimizer"] is None for call in spy.calls[1:])
    assert same(spy.calls[1]["init"]["q"], spy.calls[0]["end"])


def test_train_starts_from_init_state_and_stops_when_asked():
    make = functools.partial(DeliveryTask, DeliveryConfig("delivery_5x5"))
    first = train(TINY_DQN, make, progress=False)
    start = weights(first.q_network)
    # No gradient step (learning never starts): the weights stay the given ones.
    idle = train(
        dataclasses.replace(TINY_DQN, learning_starts=10_000),
        make,
        progress=False,
        init_state={"q": start, "optimizer": first.optimizer_state},
    )
    assert same(weights(idle.q_network), start)
    stopped = train(TINY_DQN, make, progress=False, stop_when=lambda row: row["env_steps"] >= 80)
    assert stopped.log[-1]["env_steps"] == 80


# -------------------------------------------------------------------------- saved policy
def test_hash_is_stable_and_follows_the_config():
    assert TINY.hash() == dataclasses.replace(TINY).hash()
    assert TINY.hash() == config_hash(TINY.to_dict())  # the one hash of every saved run
    assert TINY.hash() != TINY.with_(dqn={"lr": 5e-4}).hash()
    assert TINY.hash() != TINY.with_(thresholds=(0.9, 1.01)).hash()


def test_load_or_train_loads_on_a_matching_hash_and_retrains_otherwise(
    tmp_path, monkeypatch, caplog
):
    path = tmp_path / "models" / "drone_policy.pt"
    trained = load_or_train_curriculum(TINY, path)
    assert not trained.loaded and path.is_file()
    assert stored_hash(path) == TINY.hash()
    assert path.stat().st_size < 200_000

    calls = []
    real = cur.train_curriculum

    def counting(config, **kw):
        calls.append(config)
        return real(config, **kw)

    monkeypatch.setattr(cur, "train_curriculum", counting)
    again = load_or_train_curriculum(TINY, path)  # same config: loaded, no training
    assert again.loaded and calls == []
    assert same(weights(again.q_network), weights(trained.q_network))
    assert [row["env_steps"] for row in again.log] == [row["env_steps"] for row in trained.log]
    assert again.switches == trained.switches
    net, meta = read_policy(path)
    assert meta["config_hash"] == TINY.hash() and meta["bellman_updates"] > 0
    assert meta["learner"] == "curriculum DQN"
    # The file is also a plain ``save_q_network`` file: notebook 06 can load it either way.
    plain, delivery, _ = load_q_network(path)
    assert same(weights(plain), weights(net)) and delivery.fuel_limit

    changed = TINY.with_(dqn={"lr": 5e-4})
    # A changed config: trained again, and the file replaced.
    with caplog.at_level("WARNING", logger="dronelib.learn.policy"):
        retrained = load_or_train_curriculum(changed, path)
    assert not retrained.loaded and calls == [changed]
    assert stored_hash(path) == changed.hash()
    # ... and not silently: the log names the file it replaces.
    assert str(path) in caplog.text and "replacing the file" in caplog.text


def test_run_curriculum_for_sweeps(tmp_path):
    config = CurriculumRunConfig(TINY, out_dir=str(tmp_path), name="plain")
    path = tmp_path / "models" / "dqn_plain_seed0.pt"
    row = run_curriculum(config, 0)
    assert path.is_file() and not row["loaded"]
    assert row["final"]["env_steps"] == TINY_DQN.total_env_steps
    assert row["curriculum_hash"] == TINY.with_(dqn={"seed": 0}).hash()
    assert set(row["state_dict"]) == set(weights(read_policy(path)[0]))
    again = run_curriculum(config, 0)  # seed 0's run is now read from its file
    assert again["loaded"] and again["wall_s"] == row["wall_s"]
    assert [r["env_steps"] for r in again["log"]] == [r["env_steps"] for r in row["log"]]
    assert not run_curriculum(config, 1)["loaded"]  # another seed: its own file, trained
    assert (tmp_path / "models" / "dqn_plain_seed1.pt").is_file()
    assert not run_curriculum(CurriculumRunConfig(TINY), 0)["loaded"]  # no out_dir: it trains
    with pytest.raises(ValueError, match="curriculum must be a CurriculumConfig"):
        CurriculumRunConfig(TINY.to_dict())
    with pytest.raises(ValueError, match="name must be letters"):
        CurriculumRunConfig(TINY, name="a/b")


def test_policy_path_is_under_models(tmp_path):
    expected = tmp_path.resolve() / "models" / "dqn_plain_seed2.pt"
    assert cur.policy_path(tmp_path, "plain", 2) == expected


def test_the_exact_scores_in_the_log_are_those_of_the_network_at_the_end():
    from dronelib.learn.diagnostics import exact_scorer

    result = train_curriculum(TINY.with_(curriculum=False))
    target = TINY.levels()[-1]
    scores = exact_scorer(target, TINY.eval_tasks, TINY.eval_seed, TINY.obs)(result.q_network)
    assert result.log[-1]["exact_ratio_to_optimum"] == pytest.approx(scores["ratio_to_optimum"])
    assert result.log[-1]["exact_regret_mean"] == pytest.approx(scores["regret_mean"])


def test_a_run_s_wall_time_leaves_out_its_evaluations():
    """An evaluation that sleeps does not count as training time."""
    import time

    make = functools.partial(DeliveryTask, DeliveryConfig("delivery_5x5"))

    def slow(q):
        time.sleep(0.25)
        return {}

    started = time.perf_counter()
    result = train(TINY_DQN, make, eval_fn=slow, progress=False)
    elapsed = time.perf_counter() - started
    sleeps = 0.25 * len(result.log)
    assert result.wall_s <= elapsed - 0.9 * sleeps
    assert result.log[-1]["wall_s"] <= result.wall_s + 1e-9
