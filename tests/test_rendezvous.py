"""The one rendezvous runner of notebooks 02 and 03: its config, its log columns, its references."""

from __future__ import annotations

import math
from concurrent.futures import Future

import numpy as np
import pytest
import torch
from test_stacked import ROUNDING, without_wall

from dronelib.env.tabular import Rendezvous
from dronelib.learn.dqn import QNetwork
from dronelib.learn.policy import rendezvous_greedy_values
from dronelib.study.rendezvous import (
    GRID_SEARCH,
    RENDEZVOUS_DQN,
    RendezvousConfig,
    RendezvousStack,
    fixed_starts,
    grid_search_configs,
    log_scores,
    q_network_parameters,
    rendezvous_reference,
    rendezvous_stacks,
    run_rendezvous_dqn,
    stack_cost,
    sweep_rendezvous,
    value_mse,
)
from dronelib.study.sweeps import run_sweep

TINY = RendezvousConfig().with_(
    dqn=dict(
        total_env_steps=320,
        num_envs=16,
        hidden=(16,),
        batch_size=16,
        buffer_size=500,
        learning_starts=64,
        train_every=8,
        prioritized=True,
        per_alpha=0.5,
        eval_every=160,
        eval_episodes=8,
    ),
    eval_tasks=20,
)


class _Inline:
    """A minimal in-process Executor (submit -> finished future) for a fast test."""

    def submit(self, fn, *args):
        future = Future()
        future.set_result(fn(*args))
        return future

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def test_one_run_logs_what_notebooks_02_and_03_read():
    rows = run_sweep([TINY], [0, 1], run_rendezvous_dqn, executor=_Inline(), progress=False)
    assert [r["status"] for r in rows] == ["ok", "ok"], rows[0]["error"]
    row = rows[0]
    log = row["log"]
    assert [r["env_steps"] for r in log] == [0, 160, 320]
    for column in ("mse", "eval_return", "greedy_return"):
        assert all(np.isfinite(r[column]) for r in log), column
    assert row["final_mse"] == log[-1]["mse"] and row["final_return"] == log[-1]["eval_return"]
    reference = rendezvous_reference(2)
    assert row["optimum"] == pytest.approx(reference.optimum)
    starts = fixed_starts(reference.problem, 20)
    assert row["eval_optimum"] == pytest.approx(reference.start_optimum(starts))
    assert 0 < row["eval_optimum"] < 1
    assert row["parameters"] == q_network_parameters(50, 25, (16,)) == 50 * 16 + 16 + 16 * 25 + 25
    # The row's columns: the config's fields, the learner's as dqn.<field>; the sweep's seed.
    assert [r["dqn.per_alpha"] for r in rows] == [0.5, 0.5]
    assert [r["seed"] for r in rows] == [0, 1] and rows[0]["eval_tasks"] == 20
    assert rows[0]["log"] != rows[1]["log"]


def test_the_scores_do_not_change_the_training():
    """The fixed-start rollouts and the MSE read the network only: a run with them trains
    exactly as a run without (same losses, same default evaluation)."""
    scored = run_rendezvous_dqn(TINY, 3)
    plain = run_rendezvous_dqn(TINY.with_(eval_tasks=0), 3)
    assert plain["eval_optimum"] is None
    assert all("greedy_return" not in r for r in plain["log"])
    for a, b in zip(scored["log"], plain["log"], strict=True):
        for column in ("loss", "eval_return", "mse", "bellman_updates"):
            assert a[column] == b[column] or (math.isnan(a[column]) and math.isnan(b[column]))
    quiet = run_rendezvous_dqn(TINY.with_(dqn={"eval_episodes": 0}), 3)
    assert all(math.isnan(r["eval_return"]) for r in quiet["log"])
    assert [r["greedy_return"] for r in quiet["log"]] == [r["greedy_return"] for r in scored["log"]]


def test_config_defaults_and_checks():
    assert RendezvousConfig().dqn == RENDEZVOUS_DQN and RendezvousConfig().eval_tasks == 0
    assert TINY.with_(dqn={"lr": 0.1}).dqn.hidden == (16,)  # a dict changes some knobs only
    for changes, message in (
        (dict(n_agents=0), "n_agents must be an integer >= 1"),
        (dict(eval_tasks=-1), "eval_tasks must be an integer >= 0"),
        (dict(eval_seed=1.5), "eval_seed must be an integer >= 0"),
    ):
        with pytest.raises(ValueError, match=message):
            TINY.with_(**changes)
    with pytest.raises(ValueError, match="dqn must be a DQNConfig, got dict"):
        RendezvousConfig(dqn={"lr": 0.1})


def _close_rows(a: dict, b: dict) -> None:
    """Rows equal in every count, every float within ``test_stacked.ROUNDING``, but the wall
    times (``learn.stacked``'s contract over a short run)."""
    assert a.keys() == b.keys()
    for key in a.keys() - {"wall_s"}:
        if key == "log":
            for ra, rb in zip(without_wall(a["log"]), without_wall(b["log"]), strict=True):
                for k in ra:
                    np.testing.assert_allclose(ra[k], rb[k], **ROUNDING, err_msg=k)
        elif isinstance(a[key], float):
            np.testing.assert_allclose(a[key], b[key], **ROUNDING, err_msg=key)
        else:
            np.testing.assert_equal(a[key], b[key])


def test_the_stacked_sweep_gives_the_rows_of_the_one_at_a_time_sweep():
    """The same rows to float rounding, in the same order, for configs that stack together
    (two learning rates and two batch sizes) and one that needs a stack of its own (another
    hidden size), with stacks smaller than the runs that could share one."""
    configs = [
        TINY,
        TINY.with_(dqn={"lr": 3e-3, "batch_size": 8}),
        TINY.with_(dqn={"hidden": (8, 8)}, eval_tasks=0),
    ]
    seeds = [0, 1]
    one = run_sweep(configs, seeds, run_rendezvous_dqn, executor=_Inline(), progress=False)
    stacked = sweep_rendezvous(configs, seeds, max_stack=3, executor=_Inline(), progress=False)
    assert [r["status"] for r in stacked] == ["ok"] * 6, stacked[0]["error"]
    stacks, pairs = rendezvous_stacks(configs, seeds, max_stack=3)
    assert [len(p) for p in pairs] == [2, 2, 2]  # 4 runs split evenly, and the other hidden size
    assert sorted(p for chunk in pairs for p in chunk) == [(i, s) for i in range(3) for s in seeds]
    for a, b in zip(one, stacked, strict=True):
        _close_rows(a, b)


def test_the_grid_search_configs_are_table_2_s_36_cells():
    configs = grid_search_configs(5000, 250)
    cells = [
        (c.dqn.batch_size, c.dqn.buffer_size, c.dqn.hidden[0], c.dqn.gradient_steps)
        for c in configs
    ]
    assert cells == list(GRID_SEARCH) and len(set(cells)) == 36
    assert (32, 128, 64, 16) in cells  # the paper's best
    assert {(c.dqn.total_env_steps, c.dqn.eval_every, c.dqn.learning_starts) for c in configs} == {
        (5000, 250, 200)
    }


def test_the_costliest_stack_starts_first():
    """More gradient steps or a bigger network cost more; the sweep submits by cost, and its
    rows do not depend on the order."""
    light = TINY.with_(dqn={"gradient_steps": 1})
    heavy = TINY.with_(dqn={"gradient_steps": 4})
    wide = heavy.with_(dqn={"hidden": (32, 32)})
    cost = lambda config: stack_cost(RendezvousStack((config,), (0,)))  # noqa: E731
    assert cost(light) < cost(heavy) < cost(wide)

    class Recording(_Inline):
        started = []

        def submit(self, fn, run_fn, stack, seed, pid):
            self.started.append(stack.configs[0].dqn.hidden)
            return super().submit(fn, run_fn, stack, seed, pid)

    executor = Recording()
    rows = sweep_rendezvous([light, wide], [0], executor=executor, progress=False)
    assert executor.started == [(32, 32), light.dqn.hidden]
    assert [(r["config_index"], r["dqn.hidden"]) for r in rows] == [
        (0, light.dqn.hidden),
        (1, (32, 32)),
    ]


def test_the_exact_return_column_is_the_greedy_policy_s_exact_value():
    """The mean, over the non-terminal joint states, of the greedy policy's exact values on the
    joint table (no rollouts), bounded by the exact optimum."""
    reference = rendezvous_reference(2)
    torch.manual_seed(0)
    net = QNetwork(50, 25, (16,)).eval()
    scores = log_scores(TINY, 0.99, reference)(net)
    values = rendezvous_greedy_values(net, Rendezvous(2))
    assert scores["exact_return"] == pytest.approx(values[reference.states].mean())
    assert scores["exact_return"] <= reference.optimum
    assert scores["mse"] == pytest.approx(value_mse(net, reference))
    row = run_rendezvous_dqn(TINY.with_(eval_tasks=0), 0)
    assert row["final_exact_return"] == row["log"][-1]["exact_return"]
    assert all(r["exact_return"] <= reference.optimum + 1e-12 for r in row["log"])


def test_a_failing_stack_marks_each_of_its_runs():
    class Dead(_Inline):
        def submit(self, fn, *args):
            future = Future()
            future.set_exception(RuntimeError("the worker died"))
            return future

    rows = sweep_rendezvous([TINY], [0, 1], executor=Dead(), progress=False)
    assert [r["status"] for r in rows] == ["error", "error"]
    assert all("the worker died" in r["error"] for r in rows)
    assert [r["seed"] for r in rows] == [0, 1]


def test_stack_checks():
    with pytest.raises(ValueError, match="one seed per config"):
        RendezvousStack((TINY,), (0, 1))
    with pytest.raises(ValueError, match="share n_agents"):
        RendezvousStack((TINY, TINY.with_(dqn={"hidden": (8,)})), (0, 1))
    with pytest.raises(ValueError, match="max_stack must be an integer >= 1"):
        rendezvous_stacks([TINY], [0], max_stack=0)


def test_a_sweep_of_one_group_is_split_so_every_worker_gets_a_stack():
    configs = [TINY, TINY.with_(dqn={"lr": 3e-3})]
    seeds = [0, 1, 2]
    stacks, pairs = rendezvous_stacks(configs, seeds, max_stack=36, min_stacks=4)
    assert sorted(len(p) for p in pairs) == [1, 1, 2, 2]  # 6 runs over 4 workers
    assert sorted(p for chunk in pairs for p in chunk) == [(i, s) for i in range(2) for s in seeds]
    # Two groups (two hidden sizes) on two workers already fill them: no split.
    two = [TINY, TINY.with_(dqn={"hidden": (8, 8)})]
    assert len(rendezvous_stacks(two, seeds, min_stacks=2)[0]) == 2
    # Never more stacks than runs.
    assert len(rendezvous_stacks([TINY], [0], min_stacks=8)[0]) == 1
    # Each worker's stack gets its share of every gradient-step schedule, so that the stack of
    # the busiest runs does not end long after the other.
    mixed = [TINY, TINY.with_(dqn={"train_every": 1, "gradient_steps": 2})]
    stacks, _ = rendezvous_stacks(mixed, [0, 1, 2, 3], min_stacks=2)
    for stack in stacks:
        assert sorted(c.dqn.train_every for c in stack.configs) == [1, 1, 8, 8]
    with pytest.raises(ValueError, match="min_stacks"):
        rendezvous_stacks(configs, seeds, min_stacks=0)
