"""The stacked trainer: a stack of runs is those runs trained one at a time, within float
rounding over a short run, and statistically over a long one (``learn.stacked``'s contract).

A stack draws the same seeds, tasks, exploration and replay as each ``dqn.train`` run and does
the same float operations batched, so over a test's 100-300 gradient steps every count is
equal and every float within ``ROUNDING``; a systematic error (a wrong mask, clip, padding,
Adam step or target update) shows as far more than rounding.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch
from scipy import stats

from dronelib.env.delivery import DeliveryConfig
from dronelib.env.tabular import Rendezvous
from dronelib.learn.dqn import DQNConfig, QNetwork, train
from dronelib.learn.stacked import SHARED, ResidualParts, _Group, check_stack, train_stacked
from dronelib.learn.tasks import DeliveryTask, RendezvousTask
from dronelib.study.rendezvous import (
    RENDEZVOUS_DQN,
    RendezvousConfig,
    RendezvousStack,
    run_rendezvous_dqn,
    run_rendezvous_stack,
)

RENDEZVOUS = Rendezvous(2)
make_rendezvous = functools.partial(RendezvousTask, RENDEZVOUS)

# Tiny, but every moving part: PER, double DQN, n-step, Polyak targets, several epochs.
BASE = DQNConfig(
    total_env_steps=320,
    num_envs=4,
    hidden=(16, 16),
    batch_size=16,
    buffer_size=128,
    learning_starts=64,
    gradient_steps=2,
    target_update_every=1,
    tau=0.1,
    double_dqn=True,
    n_step=3,
    prioritized=True,
    per_alpha=0.6,
    eval_every=80,
    eval_episodes=4,
)
STATES = torch.from_numpy(make_rendezvous(seed=0, batch_size=1).all_nonterminal_observations()[0])


def value_probe(q_network) -> dict:
    """An eval_fn: the mean of max_a Q over every non-terminal state (as notebook 02's mse)."""
    return {"mean_max_q": q_network(STATES).max(dim=1).values.mean()}


def without_wall(log: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in log]


ROUNDING = dict(rtol=1e-4, atol=1e-6)
"""How far a stack may drift from its single runs over a test's 100-300 gradient steps: float32
rounding of batched gemms against F.linear's, compounded."""


def assert_close_run(stacked, single) -> None:
    """The same log rows (every count equal, every float within ``ROUNDING``, NaN where the
    single run has NaN), final weights and Adam state."""
    assert stacked.config == single.config
    assert len(stacked.log) == len(single.log)
    for ra, rb in zip(without_wall(stacked.log), without_wall(single.log), strict=True):
        assert ra.keys() == rb.keys()
        for k in ("env_steps", "gradient_steps", "bellman_updates", "episodes"):
            assert ra[k] == rb[k], k
        for k in ra:
            np.testing.assert_allclose(ra[k], rb[k], **ROUNDING, err_msg=k)
    a, b = stacked.q_network.state_dict(), single.q_network.state_dict()
    assert a.keys() == b.keys()
    for k in b:
        torch.testing.assert_close(a[k], b[k], **ROUNDING)
    sa, sb = stacked.optimizer_state, single.optimizer_state
    assert sa["param_groups"] == sb["param_groups"]
    assert sa["state"].keys() == sb["state"].keys()
    for i, state in sb["state"].items():
        assert state.keys() == sa["state"][i].keys()
        for k, v in state.items():
            torch.testing.assert_close(sa["state"][i][k], v, **ROUNDING)


def assert_stack_is_the_single_runs(configs, make_task, eval_fns=None) -> list:
    """Train ``configs`` as one stack and one at a time; ``assert_close_run`` of each pair."""
    stack = train_stacked(configs, make_task, eval_fns, progress=False)
    if eval_fns is None or callable(eval_fns):
        eval_fns = [eval_fns] * len(configs)
    for config, eval_fn, stacked in zip(configs, eval_fns, stack, strict=True):
        assert_close_run(stacked, train(config, make_task, eval_fn, progress=False))
    return stack


def test_a_stack_of_one_is_dqn_train():
    (stacked,) = assert_stack_is_the_single_runs([BASE], make_rendezvous, value_probe)
    assert stacked.log[-1]["gradient_steps"] > 0 and "mean_max_q" in stacked.log[-1]
    assert isinstance(stacked.q_network, QNetwork) and not stacked.q_network.training


def test_a_stack_of_five_is_five_single_runs():
    # Different seeds, batch sizes (padded), buffers, epochs, replay (PER alphas and betas,
    # uniform), double DQN or not, Huber deltas, targets, learning rates and schedules (three
    # groups, so three Adams), clipping.
    replace = functools.partial(dataclasses.replace, BASE)
    configs = [
        replace(
            seed=1,
            batch_size=32,
            buffer_size=512,
            gradient_steps=3,
            per_alpha=0.2,
            learning_starts=96,
        ),
        replace(
            seed=2,
            gradient_steps=1,
            per_alpha=1.0,
            per_beta0=0.1,
            double_dqn=False,
            n_step=1,
            tau=1.0,
            target_update_every=7,
            lr=3e-4,
            max_grad_norm=0.1,  # some rounds clip, the others not
            train_every=2,
            learning_starts=100,
            eps_decay_fraction=0.2,
            eval_every=120,
        ),
        replace(seed=3, prioritized=False, gamma=0.9, huber_delta=0.5, eval_episodes=0),
        replace(seed=4, batch_size=32, per_alpha=0.0, double_dqn=False),
        replace(seed=5, batch_size=24, prioritized=False, max_grad_norm=0.05),
    ]
    eval_fns = [value_probe, None, value_probe, value_probe, None]
    stack = assert_stack_is_the_single_runs(configs, make_rendezvous, eval_fns)
    assert [len(r.log) for r in stack] == [5, 4, 5, 5, 5]  # each run's own eval_every
    assert len({r.log[-1]["gradient_steps"] for r in stack}) == 3


def test_runs_that_differ_in_seed_only_are_the_single_runs():
    # The common stack (seeds of one config), and two runs of one seed with different buffers.
    base = dataclasses.replace(BASE, total_env_steps=200, eval_every=100)
    configs = [dataclasses.replace(base, seed=s) for s in (7, 8)]
    configs.append(dataclasses.replace(base, seed=7, buffer_size=512))
    assert_stack_is_the_single_runs(configs, make_rendezvous)


def test_uniform_runs_that_clip_are_the_single_runs():
    # Uniform replay only (a group's batches drawn once per env step), odd batch sizes, and
    # gradient norms of about 0.01-0.2 against max_grad_norm 0.05: some runs clipped, others not.
    base = dataclasses.replace(
        BASE, hidden=(16, 10), prioritized=False, double_dqn=False, n_step=1, max_grad_norm=0.05
    )
    base = dataclasses.replace(base, total_env_steps=200, eval_every=100)
    configs = [
        base,
        dataclasses.replace(base, seed=1, batch_size=31, buffer_size=64),
        dataclasses.replace(base, seed=2, batch_size=7, max_grad_norm=10.0),
    ]
    assert_stack_is_the_single_runs(configs, make_rendezvous, value_probe)


class _SomeActionsBarred(RendezvousTask):
    """The rendezvous with one joint action barred in each state: next-state masks that are
    not all True."""

    def action_mask(self) -> np.ndarray:
        mask = super().action_mask()
        mask[np.arange(self.batch_size), self.joint_states() % self.n_actions] = False
        return mask


def test_runs_with_barred_actions_are_the_single_runs():
    # Uniform replay: PER's stratified draws are a step function of the priorities, so there
    # a rounding-sized TD difference can pick another transition and the runs part early.
    base = dataclasses.replace(
        BASE, total_env_steps=200, eval_every=100, gradient_steps=4, prioritized=False
    )
    configs = [base, dataclasses.replace(base, seed=1, double_dqn=False, tau=1.0)]
    assert_stack_is_the_single_runs(configs, functools.partial(_SomeActionsBarred, RENDEZVOUS))


@pytest.mark.parametrize(
    "make_task", [make_rendezvous, functools.partial(_SomeActionsBarred, RENDEZVOUS)]
)
def test_runs_with_a_target_table_are_the_single_runs(monkeypatch, make_task):
    # target_update_every * batch_size >= TABLE_WHEN * 625 observations: the group keeps its
    # targets' Q-values as a table, refreshed for all runs at once (runs 0 and 1) or for one
    # (run 2, whose target moves at other steps).
    base = dataclasses.replace(
        BASE,
        total_env_steps=200,
        eval_every=100,
        gradient_steps=4,
        target_update_every=80,
        prioritized=False,
    )
    configs = [
        base,
        dataclasses.replace(base, seed=1, double_dqn=False, tau=1.0),
        dataclasses.replace(base, seed=2, double_dqn=False, batch_size=32, target_update_every=50),
    ]
    refreshes = {"n": 0}
    target_values = _Group._target_values

    def counted(self, *args):
        refreshes["n"] += 1
        return target_values(self, *args)

    monkeypatch.setattr(_Group, "_target_values", counted)
    assert_stack_is_the_single_runs(configs, make_task)
    assert refreshes["n"] > 3


def test_a_stack_of_relabeling_delivery_runs_is_the_single_runs():
    # A task that keeps raw states in the replay and relabels each sampled batch; run 0's
    # batch of 16 padded to run 1's 24.
    make_task = functools.partial(DeliveryTask, DeliveryConfig("delivery_5x5"), relabel=0.5)
    base = dataclasses.replace(BASE, hidden=(16,), n_step=1, total_env_steps=160, eval_every=80)
    run_1 = dataclasses.replace(base, seed=5, batch_size=24, prioritized=False)
    assert_stack_is_the_single_runs([base, run_1], make_task)


def test_ten_stacked_seeds_end_where_ten_single_runs_do():
    # The long-run half of the contract: notebook 02's learner on the rendezvous, 10 seeds, the
    # greedy policies' exact returns at the end, stacked against one at a time.
    dqn = dataclasses.replace(
        RENDEZVOUS_DQN, hidden=(16, 16), total_env_steps=1_000, eval_every=1_000, eval_episodes=0
    )
    config, seeds = RendezvousConfig(dqn), tuple(range(10))
    stacked = run_rendezvous_stack(RendezvousStack((config,) * len(seeds), seeds))["runs"]
    single = [run_rendezvous_dqn(config, s) for s in seeds]
    a = np.array([r["final_exact_return"] for r in stacked])
    b = np.array([r["final_exact_return"] for r in single])
    assert np.std(b) > 0  # the seeds differ, so the test has something to tell apart
    assert stats.ttest_ind(a, b, equal_var=False).pvalue > 0.05
    assert stats.mannwhitneyu(a, b).pvalue > 0.05


@pytest.mark.parametrize("field", SHARED)
def test_runs_that_must_share_a_field_are_refused_naming_it(field):
    other = {"hidden": (32, 32), "num_envs": 8, "total_env_steps": 640, "device": "meta"}
    configs = [BASE, dataclasses.replace(BASE, **{field: other[field]})]
    with pytest.raises(ValueError, match=rf"configs\[1\]\.{field}"):
        check_stack(configs)
    with pytest.raises(ValueError, match=field):
        train_stacked(configs, make_rendezvous, progress=False)


def test_bad_stacks_are_refused():
    with pytest.raises(ValueError, match="at least one"):
        check_stack([])
    with pytest.raises(ValueError, match="configs"):
        check_stack([BASE, {"seed": 1}])
    with pytest.raises(ValueError, match="eval_fn"):
        train_stacked([BASE, BASE], make_rendezvous, [value_probe], progress=False)
    # Two runs of one schedule must both have transitions when their group starts learning.
    early = dataclasses.replace(BASE, learning_starts=8)
    with pytest.raises(ValueError, match=r"configs\[0\]\.learning_starts"):
        train_stacked([early, dataclasses.replace(early, seed=1)], make_rendezvous)


class _Residual(torch.nn.Module):
    """A residual network of the rendezvous: a zero prior and a QNetwork on the observation."""

    def __init__(self, obs_dim, n_actions, key=0):
        super().__init__()
        self.mlp, self.key = QNetwork(obs_dim, n_actions, BASE.hidden), key

    def residual_parts(self):
        def split(obs):
            return torch.zeros(len(obs), self.mlp.net[-1].out_features), obs

        return ResidualParts(mlp=self.mlp, split=split, split_key=self.key)


def test_a_stack_refuses_networks_it_cannot_learn():
    with pytest.raises(TypeError, match=r"a QNetwork or have residual_parts\(\)"):
        train_stacked([BASE], make_rendezvous, network_fn=torch.nn.Linear, progress=False)
    mixed = [None, _Residual]
    with pytest.raises(ValueError, match="all be QNetworks or all residual networks"):
        train_stacked([BASE, BASE], make_rendezvous, network_fn=mixed, progress=False)
    keys = [functools.partial(_Residual, key=k) for k in (0, 1)]
    with pytest.raises(ValueError, match="split alike"):
        train_stacked([BASE, BASE], make_rendezvous, network_fn=keys, progress=False)
    with pytest.raises(ValueError, match="network_fn"):
        train_stacked([BASE, BASE], make_rendezvous, network_fn=[None], progress=False)
