"""Utility decomposition with deep correction (``dronelib.learn.correction``): the joint-action
broadcast against loops, masks, ``delta = 0`` at init, and the sum fusion of exact single-drone
values against a brute-force joint solver."""

from __future__ import annotations

import copy
import functools
import itertools

import numpy as np
import pytest
import torch
from test_exact import free_cells, outcomes, read

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import encode, obs_size
from dronelib.env.moves import NOOP
from dronelib.env.rollout import RandomPolicy
from dronelib.learn.correction import (
    CORRECTION_DQN,
    BaseValuedTask,
    CorrectedQ,
    CorrectionConfig,
    DecomposedQ,
    TrustRegionPolicy,
    corrected_policy,
    correction_network,
    done_drones,
    evaluation_tasks,
    joint_q,
    margin_key,
    network_factory,
    train_correction,
    train_corrections,
)
from dronelib.learn.dqn import QNetwork
from dronelib.learn.exact_q import TabularQ
from dronelib.learn.policy import JointQPolicy, QPolicy
from dronelib.learn.tasks import DeliveryTask, joint_action_digits, joint_action_mask
from dronelib.solve.single_drone import SingleDroneModel


def single_network(config: DeliveryConfig, obs: str, seed: int = 0) -> QNetwork:
    torch.manual_seed(seed)
    g = config.grid
    return QNetwork(obs_size(obs, g.width, g.height, config.f_max), 5, (32,)).eval()


def random_states(config: DeliveryConfig, batch: int, steps: int, seed: int) -> DeliveryEnv:
    """An env after ``steps`` random moves: some drones delivered, some out of fuel."""
    env = DeliveryEnv(config, batch, seed)
    policy = RandomPolicy(seed)
    for _ in range(steps):
        env.step(policy.act(env))
    return env


# ------------------------------------------------------------------------ joint actions
@pytest.mark.parametrize("n", [1, 2, 3, 4])
@pytest.mark.parametrize("fusion", ["sum", "min"])
def test_joint_q_equals_a_loop_over_joint_actions(n, fusion):
    rng = np.random.default_rng(n)
    per_drone = torch.from_numpy(rng.normal(size=(4, n, 5)))
    got = joint_q(per_drone, fusion).numpy()
    assert got.shape == (4, 5**n)
    for b in range(4):
        for a, actions in enumerate(itertools.product(range(5), repeat=n)):
            # a = sum_i a_i 5**i: itertools' last item varies fastest, so reverse it
            joint = sum(x * 5**i for i, x in enumerate(actions[::-1]))
            values = [per_drone[b, i, actions[::-1][i]].item() for i in range(n)]
            want = sum(values) if fusion == "sum" else min(values)
            assert got[b, joint] == pytest.approx(want, abs=1e-12), (b, a)


def test_joint_q_adds_the_drones_in_order_bit_for_bit():
    """Five drones in float32: ``((Q_0 + Q_1) + Q_2) + ...`` exactly, the documented order (a
    reduction over a gathered table may reassociate it), and the min of the same table."""
    rng = np.random.default_rng(5)
    per_drone = torch.from_numpy(rng.normal(size=(16, 5, 5)).astype(np.float32))
    digits = torch.from_numpy(joint_action_digits(5))
    terms = [per_drone[:, i, digits[:, i]] for i in range(5)]  # (16, 3125) each
    total, least = terms[0], terms[0]
    for term in terms[1:]:
        total, least = total + term, torch.minimum(least, term)
    assert torch.equal(joint_q(per_drone, "sum"), total)
    assert torch.equal(joint_q(per_drone, "min"), least)


def test_joint_q_rejects_bad_shapes_and_fusions():
    with pytest.raises(ValueError, match="fusion"):
        joint_q(torch.zeros(1, 2, 5), "max")
    with pytest.raises(ValueError, match="per_drone"):
        joint_q(torch.zeros(1, 2, 4))
    with pytest.raises(ValueError, match="per_drone"):
        joint_q(torch.zeros(2, 5))


def test_joint_action_mask_equals_a_loop():
    rng = np.random.default_rng(0)
    per_drone = rng.random((6, 3, 5)) < 0.6
    digits = joint_action_digits(3)
    got = joint_action_mask(per_drone, digits)
    for b in range(6):
        for a in range(125):
            assert got[b, a] == all(per_drone[b, i, digits[a, i]] for i in range(3))


@pytest.mark.parametrize("obs", ["onehot", "relative", "raw"])
def test_done_drones_read_back_from_the_encoding(obs):
    cfg = DeliveryConfig("delivery_5x5", n_agents=3)
    env = random_states(cfg, 64, 12, seed=1)
    g = cfg.grid
    encoded = encode(env.state(), obs, g.width, g.height, cfg.f_max)
    done = done_drones(encoded, obs, g.width, g.height, cfg.f_max)
    np.testing.assert_array_equal(done, ~env.active())
    assert done.any() and not done.all()  # both kinds occur
    tensor = torch.from_numpy(encoded)
    np.testing.assert_array_equal(done_drones(tensor, obs, g.width, g.height, cfg.f_max), done)


# ------------------------------------------------------------------------ the networks
def corrected(config, obs, seed=0, fusion="sum"):
    single = single_network(config.with_(n_agents=1), obs, seed)
    decomposed = DecomposedQ(single, config, obs, fusion)
    g = config.grid
    obs_dim = config.n_agents * obs_size(obs, g.width, g.height, config.f_max)
    torch.manual_seed(seed + 1)
    delta = correction_network(obs_dim, 5**config.n_agents, (16,))
    return single, decomposed, CorrectedQ(decomposed, delta)


def test_decomposition_is_the_single_network_per_drone_and_zero_when_done():
    cfg = DeliveryConfig("delivery_5x5", n_agents=3)
    single, decomposed, _ = corrected(cfg, "relative")
    env = random_states(cfg, 32, 10, seed=2)
    g = cfg.grid
    obs = encode(env.state(), "relative", g.width, g.height, cfg.f_max)
    with torch.no_grad():
        q, done = decomposed.per_drone_q(torch.from_numpy(obs.reshape(32, -1)))
        own = single(torch.from_numpy(obs)).numpy()
    np.testing.assert_array_equal(done.numpy(), ~env.active())
    np.testing.assert_allclose(q.numpy(), np.where(env.active()[..., None], own, 0.0), atol=1e-6)


def test_delta_is_zero_at_init_and_reproduces_the_decomposed_greedy_actions():
    cfg = DeliveryConfig("delivery_5x5", n_agents=3)
    single, decomposed, full = corrected(cfg, "relative")
    env = random_states(cfg, 128, 6, seed=3)
    task_obs = encode(env.state(), "relative", 5, 5, cfg.f_max).reshape(128, -1)
    with torch.no_grad():
        x = torch.from_numpy(task_obs)
        assert torch.equal(full(x), decomposed(x))
        assert not full.delta(x).any()
    joint = JointQPolicy(full, cfg, "relative").act(env)
    np.testing.assert_array_equal(joint, QPolicy(single, cfg, "relative").act(env))


def test_delta_is_zero_while_its_last_layer_is_and_q_is_then_the_decomposition():
    """``CorrectedQ.delta_is_zero`` holds while delta's last layer is zero (at init and with
    moved hidden layers), and ``Q`` is then the decomposition; any nonzero output weight ends
    it."""
    cfg = DeliveryConfig("delivery_5x5", n_agents=2)
    _, decomposed, full = corrected(cfg, "relative")
    env = random_states(cfg, 64, 6, seed=4)
    x = torch.from_numpy(encode(env.state(), "relative", 5, 5, cfg.f_max).reshape(64, -1))
    with torch.no_grad():
        full.delta.net[0].weight.mul_(3.0)  # hidden layers do not matter while the last is 0
        assert full.delta_is_zero()
        assert torch.equal(full(x), decomposed(x) + full.weight * full.delta(x))
        full.delta.net[-1].bias[7] = 0.25
        assert not full.delta_is_zero()
        assert torch.equal(full(x), decomposed(x) + full.weight * full.delta(x))
        assert not torch.equal(full(x), decomposed(x))


def moved_delta(cfg, scale=0.05, seed=0):
    """A corrected network whose delta is not zero (its last layer drawn at ``scale``)."""
    single, _, full = corrected(cfg, "relative", seed)
    torch.manual_seed(seed + 7)
    with torch.no_grad():
        last = full.delta.net[-1]
        last.weight.normal_(0.0, scale)
        last.bias.normal_(0.0, scale)
    return single, full


def test_a_wide_trust_region_flies_the_decomposition_and_a_zero_one_plain_greedy():
    cfg = DeliveryConfig("delivery_5x5", n_agents=3)
    single, full = moved_delta(cfg)
    env = random_states(cfg, 256, 4, seed=4)
    plain = JointQPolicy(full, cfg, "relative").act(env)
    decomposition = QPolicy(single, cfg, "relative").act(env)
    assert (plain != decomposition).any()  # delta does move greedy actions here
    wide = TrustRegionPolicy(full, cfg, "relative", 1e6).act(env)
    np.testing.assert_array_equal(wide, decomposition)
    np.testing.assert_array_equal(TrustRegionPolicy(full, cfg, "relative", 0.0).act(env), plain)
    # In between, each state takes one of the two, and a wider region never leaves more often.
    left = []
    for margin in (0.001, 0.01, 0.1):
        acts = TrustRegionPolicy(full, cfg, "relative", margin).act(env)
        same = (acts == plain).all(axis=1) | (acts == decomposition).all(axis=1)
        assert same.all() and env.action_mask()[np.arange(256)[:, None], np.arange(3), acts].all()
        left.append(int((acts != decomposition).any(axis=1).sum()))
    assert left == sorted(left, reverse=True)
    assert isinstance(corrected_policy(full, cfg, "relative", 0.1), TrustRegionPolicy)
    assert type(corrected_policy(full, cfg, "relative")) is JointQPolicy


def test_joint_policies_run_the_network_on_episodes_with_a_drone_flying_only():
    """An episode whose drones are all done waits (do-nothing) without a forward pass; the
    others act as on the whole batch."""
    cfg = DeliveryConfig("delivery_5x5", n_agents=2)
    _, full = moved_delta(cfg)
    env = random_states(cfg, 256, 10, seed=6)
    live = env.active().any(axis=1)
    assert live.any() and not live.all()
    policy = JointQPolicy(full, cfg, "relative")
    whole = policy.q_values(env)
    np.testing.assert_allclose(policy.q_values(env, np.flatnonzero(live)), whole[live], rtol=1e-6)
    np.testing.assert_allclose(policy.q_values(env, live), whole[live], rtol=1e-6)
    acts = policy.act(env)
    np.testing.assert_array_equal(acts[live], policy.digits[whole.argmax(axis=1)][live])
    trust = TrustRegionPolicy(full, cfg, "relative", 0.01).act(env)
    assert (acts[~live] == NOOP).all() and (trust[~live] == NOOP).all()
    seen = []
    full.register_forward_hook(lambda module, args, out: seen.append(len(args[0])))
    policy.act(env)
    assert seen == [int(live.sum())]


def test_trust_region_settings_are_checked_and_scored_on_the_kept_network():
    with pytest.raises(ValueError, match="margin"):
        CorrectionConfig("delivery_5x5", n_agents=2, margin=-0.1)
    with pytest.raises(ValueError, match="margins"):
        CorrectionConfig("delivery_5x5", n_agents=2, margins=(0.1, float("nan")))
    with pytest.raises(ValueError, match="decomposition"):
        CorrectionConfig("delivery_5x5", n_agents=2, method="joint", margin=0.1)
    two = DeliveryConfig("delivery_5x5", n_agents=2)
    with pytest.raises(ValueError, match="q_network must be a CorrectedQ"):
        TrustRegionPolicy(QNetwork(4, 25, (4,)), two, "relative", 0.1)
    cfg = CorrectionConfig("delivery_5x5", n_agents=2, eval_tasks=16, margins=(0.0, 1e6))
    cfg = cfg.with_(dqn=dict(total_env_steps=1_000, learning_starts=200, eval_every=500))
    out = train_correction(cfg, TabularQ.optimal(cfg.delivery(), cfg.obs))
    final = out["log"][-1]
    assert final is out["final"] is out["kept"] and out["kept_row"] == len(out["log"]) - 1
    assert margin_key(0.0) not in out["log"][0]
    assert final[margin_key(0.0)] == final["ratio_to_optimum"]  # margin 0: the plain policy
    assert final[margin_key(1e6)] == out["log"][0]["ratio_to_optimum"]  # the decomposition


def test_the_kept_network_beats_row_0_on_the_validation_tasks_or_is_row_0():
    """With validation tasks, every row scores them too, with the 95% interval of its paired
    gain over row 0; the run keeps row 0 unless some row's interval lies above 0, and then the
    first best such row. Its state_dict scores exactly that row's ratio on the evaluation tasks,
    and the margins' ablation scores it, not the last network."""
    with pytest.raises(ValueError, match="validation_seed"):
        CorrectionConfig(
            "delivery_5x5", n_agents=2, validation_tasks=4, validation_seed=1, eval_seed=1
        )
    with pytest.raises(ValueError, match="validation_tasks"):
        CorrectionConfig("delivery_5x5", n_agents=2, validation_tasks=-1)
    cfg = CorrectionConfig(
        "delivery_5x5",
        n_agents=2,
        obs="onehot",
        eval_tasks=32,
        validation_tasks=128,
        margins=(1e6,),
    )
    cfg = cfg.with_(
        dqn=dict(
            total_env_steps=2048,
            num_envs=16,
            learning_starts=64,
            hidden=(16,),
            lr=3e-3,
            eval_every=256,
        )
    )
    single = single_network(cfg.delivery().with_(n_agents=1), "onehot")
    out = train_correction(cfg, single)
    log = out["log"]
    validation = np.array([row["validation_ratio_to_optimum"] for row in log])
    lower = np.array([row["validation_gain_lo"] for row in log])
    assert log[0]["validation_gain"] == log[0]["validation_gain_lo"] == 0.0
    eligible = np.flatnonzero(lower > 0)
    assert eligible.size  # an untrained base: training beats it, so the choice means something
    assert out["kept_row"] == eligible[np.argmax(validation[eligible])]
    assert out["kept"] is log[out["kept_row"]]
    gains = np.array([row["validation_gain"] for row in log])
    assert gains == pytest.approx(validation - validation[0], abs=1e-12)
    assert np.all(lower <= gains)
    # keep="best": the first best row, however small its lead (the same training, bit for bit).
    best = train_correction(cfg.with_(keep="best"), single)
    assert [r["validation_ratio_to_optimum"] for r in best["log"]] == list(validation)
    assert best["kept_row"] == int(np.argmax(validation))
    with pytest.raises(ValueError, match="keep"):
        cfg.with_(keep="last")
    assert out["kept"][margin_key(1e6)] == log[0]["ratio_to_optimum"]  # the decomposition
    assert margin_key(1e6) not in log[-1] or out["kept_row"] == len(log) - 1
    net = network_factory(cfg, single)(2 * obs_size("onehot", 5, 5, 5), 25)
    net.load_state_dict(out["state_dict"])
    net.eval()
    tasks = evaluation_tasks(cfg.delivery(), cfg.eval_tasks, cfg.eval_seed)
    with torch.no_grad():
        again = tasks.evaluate(corrected_policy(net, cfg.delivery(), cfg.obs), optimal=False)
    assert again["ratio_to_optimum"] == pytest.approx(out["kept"]["ratio_to_optimum"], abs=1e-12)


def test_runs_on_one_base_share_its_exact_scoring(monkeypatch):
    """``study.correction.run_correction`` scores a base's decomposition once per process and
    tasks; the runs on it get the same numbers as a run that scores it itself."""
    from dronelib.study import correction as study

    calls = []
    real = study.decomposition_scores

    def counted(*args):
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(study, "decomposition_scores", counted)
    monkeypatch.setattr(study, "_DECOMPOSITIONS", {})
    cfg = CorrectionConfig("delivery_5x5", n_agents=2, eval_tasks=8, eval_seed=77)
    cfg = cfg.with_(dqn=dict(total_env_steps=256, num_envs=16, learning_starts=64, hidden=(8,)))
    run = study.CorrectionRunConfig(cfg, None, "exact")
    first, second = study.run_correction(run, 0), study.run_correction(run, 1)
    assert len(calls) == 1 and first["decomposition"] == second["decomposition"]
    alone = train_correction(cfg.with_(dqn={"seed": 0}), run.single(0))
    assert alone["decomposition"] == first["decomposition"]


@pytest.mark.parametrize("fusion", ["sum", "min"])
def test_base_valued_observations_give_the_same_q_with_one_base_pass(fusion):
    """``BaseValuedTask`` puts the base's per-drone values into each observation; the corrected
    network reads them instead of running the base, and gives the same Q as on the plain joint
    observation. DQN's target network (``copy.deepcopy``) shares the frozen base."""
    cfg = DeliveryConfig("delivery_5x5", n_agents=2)
    _, decomposed, full = corrected(cfg, "relative", fusion=fusion)
    target = copy.deepcopy(full)
    assert target.decomposed is full.decomposed and target.delta is not full.delta
    task = BaseValuedTask(cfg, 16, seed=6, obs="relative", decomposed=decomposed)
    plain = DeliveryTask(cfg, 16, seed=6, obs="relative")
    rng = np.random.default_rng(0)
    for _ in range(6):  # some drones deliver or run dry: their values are 0
        keys = np.where(plain.action_mask(), rng.random((16, 25)), -1.0)
        actions = keys.argmax(axis=1)  # a random allowed joint action
        task.step(actions), plain.step(actions)
    raw = plain.observe()
    valued = task.observe()
    assert valued.shape == (16, task.obs_dim) and task.obs_dim == raw.shape[1] + 2 * 5
    np.testing.assert_array_equal(valued[:, : raw.shape[1]], raw)
    calls = []
    decomposed.single.register_forward_hook(lambda *_: calls.append(1))
    with torch.no_grad():
        from_values = full(torch.from_numpy(valued))
        assert calls == []  # read, not recomputed
        torch.testing.assert_close(from_values, full(torch.from_numpy(raw)))
    with pytest.raises(ValueError, match="joint observation has"):
        full(torch.zeros(3, 7))


def test_min_fusion_ignores_drones_that_are_done():
    cfg = DeliveryConfig("delivery_5x5", n_agents=2)
    _, decomposed, _ = corrected(cfg, "onehot", fusion="min")
    env = random_states(cfg, 64, 12, seed=4)
    obs = torch.from_numpy(encode(env.state(), "onehot", 5, 5, cfg.f_max).reshape(64, -1))
    with torch.no_grad():
        q, done = decomposed.per_drone_q(obs)
        got = decomposed(obs).numpy()
    digits = joint_action_digits(2)
    for b in range(64):
        live = [i for i in range(2) if not done[b, i]]
        for a in range(25):
            want = min(q[b, i, digits[a, i]].item() for i in live) if live else 0.0
            assert got[b, a] == pytest.approx(want, abs=1e-6)


def test_joint_policy_never_takes_a_masked_action():
    cfg = DeliveryConfig("delivery_5x5", n_agents=2)
    torch.manual_seed(0)
    net = QNetwork(2 * obs_size("onehot", 5, 5, cfg.f_max), 25, (16,))
    env = random_states(cfg, 64, 8, seed=5)
    actions = JointQPolicy(net, cfg, "onehot").act(env)
    assert env.action_mask()[np.arange(64)[:, None], np.arange(2), actions].all()
    with pytest.raises(ValueError, match="25 joint Q-values"):
        JointQPolicy(QNetwork(2 * obs_size("onehot", 5, 5, 5), 5, (4,)), cfg, "onehot").act(env)


def test_training_moves_only_delta():
    cfg = CorrectionConfig("delivery_5x5", n_agents=2, obs="onehot", eval_tasks=8)
    cfg = cfg.with_(
        dqn=dict(total_env_steps=512, num_envs=16, learning_starts=64, hidden=(16,), eval_every=256)
    )
    single = single_network(cfg.delivery().with_(n_agents=1), "onehot")
    before = {k: v.clone() for k, v in single.state_dict().items()}
    out = train_correction(cfg, single)
    state = out["state_dict"]
    for k, v in before.items():
        assert torch.equal(state[f"decomposed.single.{k}"], v), k  # the frozen part is untouched
        assert torch.equal(single.state_dict()[k], v)  # and so is the caller's network
    assert state["delta.net.2.weight"].abs().sum() > 0  # the zero last layer did learn
    first = out["log"][0]
    assert first["bellman_updates"] == 0
    assert first["ratio_to_optimum"] == pytest.approx(
        out["decomposition"]["rollout_ratio_to_optimum"]
    )
    assert out["final"]["bellman_updates"] > 0


def assert_same_run(stacked: dict, single: dict) -> None:
    """Two correction results that are the same run to float rounding (``learn.stacked``)."""
    assert stacked["kept_row"] == single["kept_row"]
    assert len(stacked["log"]) == len(single["log"])
    for a, b in zip(stacked["log"], single["log"], strict=True):
        assert a.keys() == b.keys()
        for k in a.keys() - {"wall_s"}:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-6, err_msg=k)
    assert stacked["decomposition"] == single["decomposition"]
    assert stacked["state_dict"].keys() == single["state_dict"].keys()
    for k, v in single["state_dict"].items():
        torch.testing.assert_close(stacked["state_dict"][k], v, rtol=1e-4, atol=1e-6)


def test_corrections_in_lockstep_are_the_single_runs():
    """``train_corrections``: three seeds on two different bases (the exact Q* and a network),
    with an L2 penalty, PER, double DQN, validation tasks and a margin ablation, stacked, are
    the single runs of ``train_correction`` to float rounding; so is a stack of joint
    baselines."""
    cfg = CorrectionConfig(
        "delivery_5x5", n_agents=2, eval_tasks=16, validation_tasks=16, delta_l2=0.1,
        margins=(0.0, 0.05), keep="best",
    )  # fmt: skip
    cfg = cfg.with_(
        dqn=dict(total_env_steps=768, num_envs=16, learning_starts=128, hidden=(16,),
                 eval_every=256, lr=1e-3, target_update_every=20)
    )  # fmt: skip
    one = cfg.delivery().with_(n_agents=1)
    singles = [
        TabularQ.optimal(one, cfg.obs),
        single_network(one, cfg.obs),
        single_network(one, cfg.obs, 1),
    ]
    configs = [cfg.with_(dqn={"seed": s}) for s in range(3)]
    stacked = train_corrections(configs, singles)
    for c, single, result in zip(configs, singles, stacked, strict=True):
        assert_same_run(result, train_correction(c, single))
    assert stacked[1]["state_dict"]["delta.net.2.weight"].abs().sum() > 0  # delta learned
    joint = [c.with_(method="joint", margins=()) for c in configs[:2]]
    for c, result in zip(joint, train_corrections(joint, [None, None]), strict=True):
        assert_same_run(result, train_correction(c))


def test_runs_on_one_base_roll_out_their_start_once(monkeypatch):
    """``train_corrections``: seeds on one base object score row 0 (delta = 0) with one
    rollout per task set, and get the numbers of a run on its own copy of that base; later
    rows, and the runs on another base, roll out their own."""
    from dronelib.solve.taskset import TaskSet

    calls = []
    real = TaskSet.rollout

    def counted(self, policy):
        calls.append(self.n_tasks)
        return real(self, policy)

    cfg = CorrectionConfig("delivery_5x5", n_agents=2, eval_tasks=16, validation_tasks=12)
    cfg = cfg.with_(
        dqn=dict(total_env_steps=512, num_envs=16, learning_starts=128, hidden=(16,),
                 eval_every=256, lr=1e-3, target_update_every=20)
    )  # fmt: skip
    one = cfg.delivery().with_(n_agents=1)
    base = single_network(one, cfg.obs)
    configs = [cfg.with_(dqn={"seed": s}) for s in range(3)]
    alone = train_correction(configs[2], copy.deepcopy(base))
    monkeypatch.setattr(TaskSet, "rollout", counted)
    shared = train_corrections(configs, [base, base, single_network(one, cfg.obs, 1)])
    rows = len(shared[0]["log"])
    assert rows == 3
    # Row 0: one rollout per task set for the two runs on ``base``, two for the other run;
    # each later row: two per run; and each run's decomposition (``decomposition_scores``).
    assert sorted(calls) == sorted([16, 12] * 2 + [16, 12] * 3 * (rows - 1) + [16] * 3)
    assert shared[0]["log"][0] == shared[1]["log"][0]
    for k in shared[0]["log"][0].keys() - {"wall_s", "env_steps", "gradient_steps"}:
        if k.startswith("validation") or k in ("ratio_to_optimum", "return_mean"):
            assert shared[0]["log"][0][k] == alone["log"][0][k], k
    assert shared[0]["log"][-1] != shared[1]["log"][-1]  # the seeds part after the start


def test_corrections_in_lockstep_refuse_mixed_stacks():
    cfg = CorrectionConfig("delivery_5x5", n_agents=2, eval_tasks=8)
    cfg = cfg.with_(dqn=dict(total_env_steps=256, num_envs=16, learning_starts=64, hidden=(8,)))
    single = single_network(cfg.delivery().with_(n_agents=1), cfg.obs)
    with pytest.raises(ValueError, match="one single"):
        train_corrections([cfg, cfg], [single])
    with pytest.raises(ValueError, match="split alike"):
        train_corrections([cfg, cfg.with_(fusion="min")], [single, single])
    with pytest.raises(ValueError, match="tasks differ"):
        train_corrections([cfg, cfg.with_(method="joint")], [single, None])
    with pytest.raises(ValueError, match="hidden"):
        train_corrections([cfg, cfg.with_(dqn={"hidden": (4,)})], [single, single])


def test_the_joint_baseline_trains_a_plain_network():
    cfg = CorrectionConfig("delivery_5x5", n_agents=2, method="joint", obs="onehot", eval_tasks=8)
    cfg = cfg.with_(dqn=dict(total_env_steps=256, num_envs=16, learning_starts=64, hidden=(8,)))
    out = train_correction(cfg)
    assert out["decomposition"] is None
    assert set(out["state_dict"]) == {"net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias"}


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="method"):
        CorrectionConfig(method="tabular")
    with pytest.raises(ValueError, match="fusion"):
        CorrectionConfig(fusion="max")
    with pytest.raises(ValueError, match="n_agents"):
        CorrectionConfig(n_agents=0)
    with pytest.raises(ValueError, match="needs the single-drone network"):
        train_correction(CorrectionConfig("delivery_5x5", n_agents=2))
    wrong = QNetwork(7, 5, (4,))
    with pytest.raises(ValueError, match="single must map"):
        train_correction(CorrectionConfig("delivery_5x5", n_agents=2), wrong)
    with pytest.raises(ValueError, match="single"):
        train_correction(CorrectionConfig("delivery_5x5", n_agents=2), {"not": "a network"})


# ---------------------------------------------------- exact Q_i against a joint solver
MAP_5X5 = ".....\n.#...\n...F.\n.....\n....."


def brute_joint_q(text, f_max, horizon, gamma, p_act, starts, tasks):
    """Q(0, s, a) of two drones from ``starts`` by explicit recursion over the JOINT state and
    joint moves (no decomposition), for every pair of moves. A drone's state is (cell, fuel,
    phase): phase 0 before the pick-up, 1 carrying, 2 delivered; done when delivered or out of
    fuel (it then does nothing and earns nothing)."""
    rows, _, _ = read(text)

    def drone_step(state, a, task):
        """[(p, reward, next state)] of one drone; a done drone stays with reward 0."""
        cell, f, ph = state
        if ph == 2 or f == 0:
            return [(1.0, 0.0, state)]
        packet, dest = task
        out = []
        for p, nxt in outcomes(cell[0], cell[1], a, p_act, rows):
            f2, r = f - (nxt != cell), -0.04
            if rows[nxt[1]][nxt[0]] == "F":
                r += 0.05 if f2 < f_max else 0.0
                f2 = f_max
            ph2 = ph
            if ph == 0 and nxt == packet:
                r, ph2 = r + 0.1, 1
            elif ph == 1 and nxt == dest:
                r, ph2 = r + 1.0, 2
            out.append((p, r, (nxt, f2, ph2)))
        return out

    def moves(state):
        cell, f, ph = state
        return (0,) if ph == 2 or f == 0 else (1, 2, 3, 4)

    @functools.cache
    def value(t, s1, s2):
        if t == horizon:
            return 0.0
        return max(q(t, s1, s2, a1, a2) for a1 in moves(s1) for a2 in moves(s2))

    def q(t, s1, s2, a1, a2):
        total = 0.0
        for p1, r1, n1 in drone_step(s1, a1, tasks[0]):
            for p2, r2, n2 in drone_step(s2, a2, tasks[1]):
                total += p1 * p2 * (r1 + r2 + gamma * value(t + 1, n1, n2))
        return total

    s1, s2 = ((starts[i], f_max, 0) for i in range(2))
    return {(a1, a2): q(0, s1, s2, a1, a2) for a1 in (1, 2, 3, 4) for a2 in (1, 2, 3, 4)}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sum_of_exact_single_drone_q_is_the_exact_joint_q(seed):
    """With exact Q_i plugged in, Q_lo = sum_i Q_i* is the brute-force joint Q*, so its greedy
    joint action is an optimal one (5x5, 2 drones, a short horizon so fuel and time bind)."""
    f_max, horizon, gamma, p_act = 3, 5, 0.95, 0.8
    cfg = DeliveryConfig(MAP_5X5, n_agents=2, f_max=f_max, horizon=horizon, gamma=gamma)
    rows, w, _ = read(MAP_5X5)
    cells = free_cells(rows)
    rng = np.random.default_rng(seed)
    # Tasks near the start, so that deliveries happen within the horizon.
    picks = rng.choice(len(cells), 6, replace=False)
    starts = [cells[picks[0]], cells[picks[1]]]
    tasks = [(cells[picks[2]], cells[picks[3]]), (cells[picks[4]], cells[picks[5]])]
    flat = lambda xy: xy[1] * w + xy[0]  # noqa: E731
    model = SingleDroneModel.of(cfg.with_(n_agents=1))
    q_single = model.q_values([flat(p) for p, _ in tasks], [flat(d) for _, d in tasks])
    # q[k, phase, f - 1, cell, a - 1]: drone k at its start, phase 0, full fuel
    per_drone = np.zeros((1, 2, 5))
    for k in range(2):
        per_drone[0, k, 1:] = q_single[k, 0, f_max - 1, flat(starts[k])]
    digits = joint_action_digits(2)
    mask = np.zeros((1, 2, 5), bool)
    mask[..., 1:] = True
    low = joint_q(torch.from_numpy(per_drone), "sum").numpy()[0]
    low = np.where(joint_action_mask(mask, digits)[0], low, -np.inf)
    brute = brute_joint_q(MAP_5X5, f_max, horizon, gamma, p_act, starts, tasks)
    for (a1, a2), want in brute.items():
        assert low[a1 + 5 * a2] == pytest.approx(want, abs=1e-9)
    best = digits[int(low.argmax())]
    assert brute[tuple(int(a) for a in best)] == pytest.approx(max(brute.values()), abs=1e-12)
    assert any(abs(v) > 0.05 for v in brute.values())  # the rewards are really in play


def test_decomposed_network_is_the_drones_own_greedy_policy_on_a_training_task():
    cfg = DeliveryConfig("delivery_5x5", n_agents=3)
    single, _, full = corrected(cfg, "onehot")
    task = DeliveryTask(cfg, 64, seed=7, obs="onehot")
    with torch.no_grad():
        q = full(torch.from_numpy(task.observe())).numpy()
    greedy = np.where(task.action_mask(), q, -np.inf).argmax(axis=1)
    own = QPolicy(single, cfg, "onehot").act(task.env)
    np.testing.assert_array_equal(joint_action_digits(3)[greedy], own)


def test_default_learner_is_the_papers_dqn_with_unbiased_per():
    assert CORRECTION_DQN.prioritized and CORRECTION_DQN.double_dqn
    assert CORRECTION_DQN.per_beta0 == 1.0


def test_correction_explorer_builds_and_steps():
    from dronelib.viz import widgets

    cfg = DeliveryConfig("delivery_5x5", n_agents=2)
    single, _, full = corrected(cfg, "onehot")
    policies = {
        "decomposition": QPolicy(single, cfg, "onehot"),
        "corrected": JointQPolicy(full, cfg, "onehot"),
    }
    box = widgets.correction_explorer(policies, cfg, seed=1)
    c = box.controls
    assert c["image"].value and "exact optimum" in c["status"].value
    runs = box.episode["runs"]
    # delta = 0: the corrected network flies exactly the decomposition's episode
    assert runs["decomposition"]["return"] == runs["corrected"]["return"]
    c["step"].value = c["step"].max
    c["new_episode"].click()
    assert c["seed"].value == 2 and c["image"].value
    with pytest.raises(ValueError, match="policies"):
        widgets.correction_explorer({}, cfg)


# ------------------------------------------------------------- the L2 penalty on delta
def test_penalty_is_l2_of_delta_outputs_from_the_same_pass():
    cfg = DeliveryConfig("delivery_5x5", n_agents=2)
    _, decomposed, _ = corrected(cfg, "onehot")
    g = cfg.grid
    delta = QNetwork(2 * obs_size("onehot", g.width, g.height, cfg.f_max), 25, (8,))
    net = CorrectedQ(decomposed, delta, weight=0.5, delta_l2=3.0)
    obs = torch.from_numpy(DeliveryTask(cfg, 16, seed=2, obs="onehot").observe())
    q, penalty = net.q_and_penalty(obs)
    torch.testing.assert_close(q, net(obs))
    torch.testing.assert_close(penalty, 3.0 * delta(obs).square().sum(dim=1).mean())
    assert CorrectedQ(decomposed, delta).q_and_penalty(obs)[1] is None
    with pytest.raises(ValueError, match="delta_l2"):
        CorrectedQ(decomposed, delta, delta_l2=-1.0)
    with pytest.raises(ValueError, match="delta_l2"):
        CorrectionConfig(delta_l2=float("inf"))


def test_the_penalty_keeps_delta_small_in_training():
    """The same run with and without a large penalty: the penalised delta stays near 0."""

    def delta_size(l2):
        cfg = CorrectionConfig("delivery_5x5", n_agents=2, obs="onehot", eval_tasks=8, delta_l2=l2)
        cfg = cfg.with_(
            dqn=dict(total_env_steps=2048, num_envs=16, learning_starts=64, hidden=(16,), lr=1e-3)
        )
        single = single_network(cfg.delivery().with_(n_agents=1), "onehot")
        out = train_correction(cfg, single)
        build = network_factory(cfg, single)
        net = build(2 * obs_size("onehot", 5, 5, 5), 25)
        net.load_state_dict(out["state_dict"])
        obs = torch.from_numpy(DeliveryTask(cfg.delivery(), 64, seed=9, obs="onehot").observe())
        with torch.no_grad():
            return float(net.delta(obs).abs().mean())

    assert delta_size(100.0) < 0.2 * delta_size(0.0)


# -------------------------------------------------------------------- the oracle test
@pytest.mark.parametrize(("n_agents", "env_steps"), [(2, 12_000), (3, 8_000)])
def test_a_correction_keeps_an_exact_base(n_agents, env_steps):
    """The oracle test: on the exact single-drone Q*, the decomposition is the joint optimum;
    the study's correction trained on top of it (its learner and L2 coefficient) must stay
    within 0.02 of it. The corrected ratio is the decomposition's exact ratio plus the paired
    rollout gain on 500 fixed tasks (a coupled joint policy has no exact evaluator here)."""
    cfg = CorrectionConfig("delivery_5x5", n_agents=n_agents, eval_tasks=500)
    cfg = cfg.with_(
        dqn=dict(total_env_steps=env_steps, learning_starts=2_000, eval_every=env_steps // 2)
    )
    out = train_correction(cfg, TabularQ.optimal(cfg.delivery(), cfg.obs))
    exact = out["decomposition"]["exact_ratio_to_optimum"]
    assert exact == pytest.approx(1.0, abs=1e-4)
    gain = out["final"]["ratio_to_optimum"] - out["log"][0]["ratio_to_optimum"]
    assert out["final"]["bellman_updates"] >= 90_000
    assert exact + gain >= 0.98, (exact, gain)


# ------------------------------------------------------------ notebook 04's settings
def test_run_configs_name_their_base():
    from dronelib.study.correction import BASE_SEEDS, CorrectionRunConfig

    cfg = CorrectionConfig("delivery_5x5", n_agents=2)
    run = CorrectionRunConfig(cfg, "m/dqn_seed{seed}.pt", "dqn")
    assert run.base_path(BASE_SEEDS + 1).name == "dqn_seed1.pt"
    oracle = CorrectionRunConfig(cfg, None, "exact")
    assert isinstance(oracle.single(7), TabularQ)
    # One exact table per process: every seed's run shares its solved tasks.
    assert oracle.single(0) is oracle.single(7)
    with pytest.raises(ValueError, match="base_kind"):
        CorrectionRunConfig(cfg, "m/{seed}.pt", "sarsa")
    with pytest.raises(ValueError, match="base"):
        CorrectionRunConfig(cfg, "m/{seed}.pt", "exact")
    with pytest.raises(ValueError, match="base"):
        CorrectionRunConfig(cfg, None, "dqn")
    with pytest.raises(FileNotFoundError, match="notebook 05"):
        CorrectionRunConfig(cfg, "missing/{seed}.pt", "ppo").single(0)


def test_settings_put_an_oracle_beside_every_real_base(tmp_path):
    from dronelib.study.correction import settings
    from dronelib.study.profiles import sizes

    found = {s.key: s for s in settings(sizes("04_correction", "smoke"), tmp_path, tmp_path, 2.5)}
    for key, s in found.items():
        if s.run.correction.method == "correction" and s.run.base_kind != "exact":
            if "lr" not in key:
                stem = key.removesuffix("_ppo")
                assert found[f"{stem}_oracle"].run.base_kind == "exact", key
            assert s.run.correction.delta_l2 == 2.5
    assert {"10x10_n3_ppo", "10x10_n5_ppo", "10x10_n3_joint", "5x5_n4_oracle"} <= set(found)


def test_a_trust_region_setting_also_scores_and_summarizes_the_plain_greedy_policy(tmp_path):
    from dronelib.study.correction import setting_summary, settings
    from dronelib.study.profiles import sizes

    found = settings(sizes("04_correction", "smoke"), tmp_path, tmp_path, 1.0, margin=0.02)
    for s in found:
        c = s.run.correction
        if c.method == "joint":
            assert (c.margin, c.margins) == (0.0, ())
        else:
            assert (c.margin, c.margins) == (0.02, (0.0,)), s.key
    rows = [
        {
            "seed": seed,
            "wall_s": 1.0,
            "bellman_updates": 100,
            "decomposition": {"exact_ratio_to_optimum": 0.8},
            "log": [
                {"ratio_to_optimum": 0.7, "bellman_updates": 0},
                {
                    "ratio_to_optimum": 0.75,
                    margin_key(0.0): 0.6 + 0.01 * seed,
                    "bellman_updates": 100,
                },
            ],
        }
        for seed in range(3)
    ]
    for row in rows:
        row["kept"] = row["log"][-1]
    plain = setting_summary(rows, y_key=margin_key(0.0))
    assert plain["gain"]["values"] == pytest.approx([-0.1, -0.09, -0.08])
    assert plain["corrected_ratio"]["mean"] == pytest.approx(0.8 - 0.09)
    assert plain["updates_to_95pct_of_final"] is None
    assert setting_summary(rows)["gain"]["mean"] == pytest.approx(0.05)


def test_a_setting_summarizes_its_kept_networks_beside_its_last_ones():
    from dronelib.study.correction import setting_summary

    def run(seed, kept_row):
        log = [
            {"ratio_to_optimum": 0.7, "bellman_updates": 0},
            {"ratio_to_optimum": 0.8, "bellman_updates": 50},
            {"ratio_to_optimum": 0.6 + 0.01 * seed, "bellman_updates": 100},
        ]
        return {
            "seed": seed,
            "wall_s": 1.0,
            "bellman_updates": 100,
            "decomposition": {"exact_ratio_to_optimum": 0.9},
            "log": log,
            "kept": log[kept_row],
        }

    summary = setting_summary([run(0, 1), run(1, 0), run(2, 1)])
    assert summary["final_ratio"]["values"] == pytest.approx([0.8, 0.7, 0.8])
    assert summary["gain"]["values"] == pytest.approx([0.1, 0.0, 0.1])
    assert summary["corrected_ratio"]["values"] == pytest.approx([1.0, 0.9, 1.0])
    assert summary["kept_bellman_updates"] == [50, 0, 50]
    last = summary["last"]
    assert last["final_ratio"]["values"] == pytest.approx([0.6, 0.61, 0.62])
    assert last["gain"]["values"] == pytest.approx([-0.1, -0.09, -0.08])
    assert last["corrected_ratio"]["mean"] == pytest.approx(0.9 - 0.09)


def test_the_tuning_record_chooses_the_coefficient_and_the_margin_by_the_mean_over_bases():
    from dronelib.study.correction import (
        DELTA_L2_SPACE,
        MARGIN_SPACE,
        CorrectionRunConfig,
        tuning_protocol,
        tuning_record,
    )
    from dronelib.study.profiles import sizes
    from dronelib.study.tuning import check_record

    protocol = tuning_protocol(sizes("04_correction", "smoke"), (100, 101), (0, 1))
    configs = [
        CorrectionRunConfig(
            CorrectionConfig("delivery_5x5", n_agents=3, delta_l2=l2, margins=MARGIN_SPACE),
            None if kind == "exact" else "m/b{seed}.pt",
            kind,
        )
        for l2 in DELTA_L2_SPACE
        for kind in ("dqn", "exact")
    ]
    # The DQN base gains most at l2 = 0.1 without a margin, but the oracle loses there; margin
    # 0.03 at l2 = 0.01 is best on average, l2 = 1 ties it, and the earlier trial wins.
    dqn_gains = {(0.1, 0.0): 0.06, (0.01, 0.03): 0.03, (1.0, 0.03): 0.03}
    exact_gains = {(0.1, 0.0): -0.05}

    def gain(l2, margin, kind):
        return (dqn_gains if kind == "dqn" else exact_gains).get((l2, margin), 0.0)

    rows = []
    for i, c in enumerate(configs):
        last = {
            margin_key(m): 0.5 + gain(c.correction.delta_l2, m, c.base_kind) for m in MARGIN_SPACE
        }
        rows += [
            {"config_index": i, "seed": s, "log": [{"ratio_to_optimum": 0.5}, last], "kept": last}
            for s in (100, 101)
        ]
    record = check_record(tuning_record(protocol, configs, rows))
    assert record["chosen"] == {"delta_l2": 0.01, "margin": 0.03}
    assert record["space"] == {"delta_l2": list(DELTA_L2_SPACE), "margin": list(MARGIN_SPACE)}
    assert len(record["trials"]) == len(DELTA_L2_SPACE) * len(MARGIN_SPACE)
    best = next(t for t in record["trials"] if t["settings"] == record["chosen"])
    assert best["score"] == pytest.approx(0.015)
    assert best["by_base"]["dqn"] == pytest.approx([0.03, 0.03])
    with pytest.raises(ValueError, match="no tuning run"):
        tuning_record(protocol, configs, rows[:-1])


def test_the_cost_model_starts_the_widest_stacks_first(tmp_path):
    """``run_cost`` puts the 5-drone stacks (3,125 joint actions) before the 3-drone ones,
    and those before the 5x5 ones, as their training times in the full profile are ordered."""
    from dronelib.study.correction import CorrectionStack, run_cost, settings
    from dronelib.study.profiles import sizes

    found = {
        s.key: s.run for s in settings(sizes("04_correction", "full"), tmp_path, tmp_path, 0.01)
    }
    cost = {k: run_cost(CorrectionStack(run, tuple(range(5)))) for k, run in found.items()}
    assert cost["10x10_n5"] > cost["10x10_n3"] > cost["5x5_n4"] > cost["5x5_n3"] > cost["5x5_n2"]
    assert cost["10x10_n3_joint"] == cost["10x10_n3"]


def test_a_sweep_of_stacks_gives_the_rows_of_the_single_runs(tmp_path):
    """``sweep_corrections``: each config's seeds as one stack, rows in ``run_sweep``'s order
    with the single runs' numbers (to float rounding); a failed stack marks each of its runs."""
    from concurrent.futures import Future

    from test_rendezvous import _Inline as Inline

    from dronelib.study.correction import (
        CorrectionRunConfig,
        CorrectionStack,
        run_correction,
        run_cost,
        sweep_corrections,
    )

    class Dead(Inline):
        def submit(self, fn, *args):
            future = Future()
            future.set_exception(RuntimeError("the worker died"))
            return future

    cfg = CorrectionConfig("delivery_5x5", n_agents=2, eval_tasks=8)
    cfg = cfg.with_(dqn=dict(total_env_steps=256, num_envs=16, learning_starts=64, hidden=(8,)))
    runs = [
        CorrectionRunConfig(cfg, base_kind="exact"),
        CorrectionRunConfig(cfg.with_(method="joint")),
    ]
    rows = sweep_corrections(runs, [0, 1], executor=Inline(), progress=False)
    assert [(r["config_index"], r["seed"], r["status"]) for r in rows] == [
        (0, 0, "ok"), (0, 1, "ok"), (1, 0, "ok"), (1, 1, "ok"),
    ]  # fmt: skip
    for row in rows:
        single = run_correction(runs[row["config_index"]], row["seed"])
        assert_same_run(row, single)
        assert row["correction.n_agents"] == 2
    assert run_cost(CorrectionStack(runs[0], (0, 1))) > run_cost(runs[0]) > 0
    failed = sweep_corrections(runs[:1], [0, 1], executor=Dead(), progress=False)
    assert [r["status"] for r in failed] == ["error", "error"]
    assert all("the worker died" in r["error"] for r in failed)
    with pytest.raises(ValueError, match="at least one seed"):
        CorrectionStack(runs[0], ())
    with pytest.raises(ValueError, match=r"runs\[0\] must be a CorrectionRunConfig"):
        sweep_corrections([cfg], [0], executor=Inline(), progress=False)


def test_a_kept_stack_is_read_back_retrained_when_it_changes_and_never_overwritten(tmp_path):
    """``CorrectionStack.kept``: the first sweep trains and saves the stack, the next reads the
    same runs back (and costs nothing to schedule); another config retrains and replaces the
    file; a corrupt file stops the run, names its path and stays as it is."""
    from test_rendezvous import _Inline as Inline

    from dronelib.common.io import CorruptFileError
    from dronelib.study.correction import (
        CorrectionRunConfig,
        CorrectionStack,
        run_correction_stack,
        run_cost,
        sweep_corrections,
    )

    cfg = CorrectionConfig("delivery_5x5", n_agents=2, eval_tasks=8)
    cfg = cfg.with_(dqn=dict(total_env_steps=256, num_envs=16, learning_starts=64, hidden=(8,)))
    runs = [
        CorrectionRunConfig(cfg, base_kind="exact"),
        CorrectionRunConfig(cfg.with_(method="joint")),
    ]
    path = tmp_path / "models" / "04_correction_x.pt"
    first = sweep_corrections(runs, [0, 1], Inline(), progress=False, kept=[path, None])
    assert [r["loaded"] for r in first] == [False] * 4 and path.is_file()
    stack = CorrectionStack(runs[0], (0, 1), str(path))
    assert run_cost(stack) == 0.0 < run_cost(CorrectionStack(runs[0], (0, 1)))
    again = sweep_corrections(runs, [0, 1], Inline(), progress=False, kept=[path, None])
    assert [r["loaded"] for r in again] == [True, True, False, False]
    for a, b in zip(first[:2], again[:2], strict=True):
        assert repr(a["log"]) == repr(b["log"]) and a["wall_s"] == b["wall_s"]  # NaN rows too
        for k, v in a["state_dict"].items():
            assert torch.equal(v, b["state_dict"][k])
    other = CorrectionStack(
        CorrectionRunConfig(cfg.with_(eval_tasks=4), base_kind="exact"), (0, 1), str(path)
    )
    assert not any(r["loaded"] for r in run_correction_stack(other)["runs"])
    assert all(r["loaded"] for r in run_correction_stack(other)["runs"])  # replaced
    path.write_bytes(b"not a torch file")
    with pytest.raises(CorruptFileError, match="04_correction_x.pt"):
        run_correction_stack(stack)
    assert path.read_bytes() == b"not a torch file"
    with pytest.raises(ValueError, match="one file"):
        sweep_corrections(runs, [0], Inline(), progress=False, kept=[path])


def test_a_kept_stack_hashes_its_base_files_and_the_10x10_three_drone_settings_keep_theirs(
    tmp_path,
):
    from dronelib.study.correction import CorrectionRunConfig, CorrectionStack, settings, stack_hash
    from dronelib.study.profiles import sizes

    for s in range(3):
        (tmp_path / f"dqn_seed{s}.pt").write_bytes(b"base %d" % s)
    run = CorrectionRunConfig(
        CorrectionConfig("delivery_5x5", n_agents=2), str(tmp_path / "dqn_seed{seed}.pt")
    )
    before = stack_hash(CorrectionStack(run, (0, 1, 2, 3)))
    assert stack_hash(CorrectionStack(run, (0, 1, 2))) != before
    (tmp_path / "dqn_seed1.pt").write_bytes(b"retrained")
    assert stack_hash(CorrectionStack(run, (0, 1, 2, 3))) != before
    (tmp_path / "dqn_seed2.pt").unlink()
    with pytest.raises(FileNotFoundError, match="notebook 05"):
        stack_hash(CorrectionStack(run, (2,)))
    found = settings(sizes("04_correction", "smoke"), tmp_path, tmp_path, 0.01)
    kept = {s.key: s.kept for s in found if s.kept is not None}
    assert sorted(kept) == ["10x10_n3", "10x10_n3_joint", "10x10_n3_oracle", "10x10_n3_ppo"]
    assert kept["10x10_n3"] == str(tmp_path.resolve() / "models" / "04_correction_10x10_n3.pt")


def test_a_full_setting_is_found_by_its_key_and_a_wrong_key_names_them(tmp_path):
    from dronelib.study.correction import full_setting

    setting = full_setting("10x10_n3_ppo", tmp_path)
    assert setting.key == "10x10_n3_ppo" and setting.run.base_kind == "ppo"
    with pytest.raises(ValueError, match=r"setting must be one of \[.*'5x5_n2'.*got 'n3'"):
        full_setting("n3", tmp_path)
