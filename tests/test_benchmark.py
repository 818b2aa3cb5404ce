"""The benchmark's scoring API (``dronelib.benchmark``): the published suites never change,
``score`` keeps the answer (the exact policy scores 1, the random one 0), agrees with rollouts,
takes every kind of policy it documents (a network, its file, a module, a callable, an SB3
model), counts forbidden actions as the Gymnasium face plays them, and its CLI writes a report
and refuses bad input by name."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dronelib.benchmark import PUBLISHED_HASHES, SUITES, export_suite, score, suite
from dronelib.benchmark.scoring import action_table
from dronelib.benchmark.suites import REFERENCES, references, solve_references
from dronelib.env.delivery import DeliveryEnv
from dronelib.env.encoders import obs_size
from dronelib.env.rollout import rollout
from dronelib.learn.dqn import DQNConfig, QNetwork
from dronelib.learn.exact_q import TabularQ
from dronelib.learn.policy import QPolicy, save_q_network

SMALL = "delivery-5x5-v1"
ROOT = Path(__file__).resolve().parents[1]


def network(obs="relative", seed=0, hidden=(16,)):
    cfg = suite(SMALL).config
    g = cfg.grid
    torch.manual_seed(seed)
    return QNetwork(obs_size(obs, g.width, g.height, cfg.f_max), 5, hidden).eval()


@pytest.mark.parametrize("name", sorted(SUITES))
def test_published_suites_draw_the_published_tasks(name):
    s = suite(name)
    assert s.content_hash() == PUBLISHED_HASHES[name]
    starts, packets, dests = s.tasks()
    assert len(starts) == s.n_tasks and (packets != dests).all()
    assert s.optima().shape == (s.n_tasks,) and (s.optima() >= s.random_values() - 1e-9).all()
    # The shipped references are the solver's (on 10x10, on every 25th task: a full solve
    # takes half a minute).
    index = slice(None) if s.config.grid.n_cells <= 25 else slice(None, None, 25)
    solved = solve_references(s, index)
    for key in REFERENCES:
        assert np.allclose(references(s)[key][index], solved[key], atol=1e-12), key


def test_the_exact_policy_scores_one_and_the_random_policy_zero():
    """The oracle: given the answer (exact Q*), the score keeps it."""
    cfg = suite(SMALL).config
    report = score(TabularQ.optimal(cfg, "onehot"), SMALL, obs="onehot")
    assert report["ratio_to_optimum"] == pytest.approx(1.0, abs=1e-3)
    assert report["regret_mean"] == pytest.approx(0.0, abs=1e-3)
    assert report["normalized_score"] == pytest.approx(1.0, abs=1e-3)
    assert report["success_rate"] == pytest.approx(report["optimal_success_rate"], abs=1e-3)
    # A callable that always does nothing: every move is the env's random one.
    idle = score(lambda obs, mask: np.zeros(len(obs), int), SMALL, obs="raw")
    assert idle["normalized_score"] == pytest.approx(0.0, abs=1e-9)
    assert idle["invalid_action_states"] > 0


def test_score_agrees_with_rollouts():
    net = network(seed=3)
    report = score(net, SMALL, obs="relative")
    s = suite(SMALL)
    env = DeliveryEnv(s.config, s.n_tasks, s.seed)  # the suite's own draw: its tasks
    assert np.array_equal(env.task_packet[:, 0], s.tasks()[1])
    returns = rollout(env, QPolicy(net, s.config, "relative")).returns
    mean, half = returns.mean(), 1.96 * returns.std() / np.sqrt(len(returns))
    assert abs(report["return_mean"] - mean) < half


def test_every_kind_of_policy_gives_the_same_report(tmp_path):
    net = network(seed=1)
    path = tmp_path / "net.pt"
    save_q_network(path, net, suite(SMALL).config, DQNConfig(hidden=(16,)), "relative")
    direct = score(net, SMALL, obs="relative")
    as_file = score(path, SMALL)
    as_module = score(torch.nn.Sequential(*net.net), SMALL, obs="relative")

    def call(obs, mask):
        with torch.no_grad():
            q = net(torch.from_numpy(obs)).numpy()
        return np.where(mask, q, -np.inf).argmax(axis=1)

    as_callable = score(call, SMALL, obs="relative")
    for other in (as_file, as_module, as_callable):
        assert other["regret"] == pytest.approx(direct["regret"], abs=1e-6)


def test_a_stable_baselines3_model_is_scored_through_predict(tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    from dronelib.env.adapters import DeliveryGymEnv

    env = DeliveryGymEnv(map="delivery_5x5", obs="relative")
    model = sb3.DQN("MlpPolicy", env, learning_starts=10, seed=0, device="cpu")
    model.learn(200)
    report = score(model, SMALL, obs="relative")
    obs_dim = env.observation_space.shape[0]

    def by_hand(obs, mask):
        assert obs.shape[1] == obs_dim
        return model.predict(obs, deterministic=True)[0]

    assert report["regret"] == pytest.approx(score(by_hand, SMALL, obs="relative")["regret"])
    path = tmp_path / "dqn.zip"
    model.save(path)
    assert score(path, SMALL, obs="relative", algo="dqn")["regret"] == report["regret"]


def test_a_forbidden_action_counts_as_the_random_move(tmp_path):
    cfg = suite(SMALL).config
    starts, packets, dests = suite(SMALL).tasks()
    table, invalid = action_table(
        lambda obs, mask: np.zeros(len(obs), int), cfg, "raw", packets[:3], dests[:3]
    )
    assert invalid == 2 * cfg.f_max * len(np.flatnonzero(~cfg.grid.blocked)) * 3
    assert (table == 0).all()


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="suite must be one of"):
        score(network(), "delivery-9x9-v1")
    with pytest.raises(FileNotFoundError, match="policy"):
        score("no/such/model.pt", SMALL)
    with pytest.raises(ValueError, match="obs"):
        score(network(), SMALL, obs="pixels")
    with pytest.raises(ValueError, match="5 scores"):
        score(torch.nn.Linear(obs_size("relative", 5, 5, suite(SMALL).config.f_max), 3), SMALL)
    with pytest.raises(ValueError, match="one action in 0..4"):
        score(lambda obs, mask: np.full(len(obs), 7), SMALL, obs="raw")
    with pytest.raises(TypeError, match="policy must be"):
        score(42, SMALL)


def test_export_writes_the_suite_with_its_optima(tmp_path):
    npz, doc = export_suite(SMALL, tmp_path)
    s = suite(SMALL)
    arrays = np.load(npz)
    assert np.array_equal(arrays["packets"], s.tasks()[1])
    assert np.allclose(arrays["optima"], s.optima())
    meta = json.loads(doc.read_text())
    assert meta["content_hash"] == PUBLISHED_HASHES[SMALL] and len(meta["optima"]) == s.n_tasks


def test_cli_scores_a_file_and_refuses_to_overwrite(tmp_path):
    path = tmp_path / "net.pt"
    save_q_network(path, network(), suite(SMALL).config, DQNConfig(hidden=(16,)), "relative")
    out = tmp_path / "report.json"
    cmd = [sys.executable, "-m", "dronelib.benchmark", "score", "--suite", SMALL]
    cmd += ["--policy", str(path), "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr
    report = json.loads(out.read_text())
    assert report["suite"] == SMALL and report["n_tasks"] == 1000
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert again.returncode == 2 and "exists" in again.stderr
    zip_cmd = [*cmd[:-2], "--out", str(tmp_path / "x.json")]
    zip_cmd[zip_cmd.index(str(path))] = str(tmp_path / "missing.zip")
    missing = subprocess.run(zip_cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert missing.returncode == 2 and "policy" in missing.stderr
