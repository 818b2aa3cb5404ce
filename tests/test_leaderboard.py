"""Notebook 08's leaderboard (``study.leaderboard``) and the heuristics it ranks: the shortest
path policy against a brute-force breadth-first search, ``score``'s first tasks, the reference
rows, the peers' and the bench's files (read back on a matching hash, a broken or wrong-kind
file stops the run by name), and the README table."""

from __future__ import annotations

import json
import pickle
import shutil
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from dronelib.benchmark import score, suite
from dronelib.benchmark.heuristics import shortest_path_policy
from dronelib.common.io import CorruptFileError
from dronelib.env.encoders import drone_states
from dronelib.env.moves import N_ACTIONS, NOOP
from dronelib.learn.bench import BenchConfig
from dronelib.study import leaderboard as lb
from dronelib.study.pipeline import render_leaderboard
from dronelib.study.schema import check_metric

SMALL, LARGE = "delivery-5x5-v1", "delivery-10x10-v1"
ROOT = Path(__file__).resolve().parents[1]


def bfs(grid, goal: int) -> dict[int, int]:
    """Moves from every free cell to ``goal``, by a plain breadth-first search."""
    dist, queue = {goal: 0}, deque([goal])
    while queue:
        cell = queue.popleft()
        for nxt in range(grid.n_cells):
            if nxt not in dist and cell in set(grid.next_cell[nxt, 1:]) and nxt != cell:
                dist[nxt] = dist[cell] + 1
                queue.append(nxt)
    return dist


@pytest.mark.parametrize("name", [SMALL, LARGE])
def test_shortest_path_moves_one_step_closer_every_time(name):
    cfg = suite(name).config
    g = cfg.grid
    free = np.flatnonzero(~g.blocked.reshape(-1))
    rng = np.random.default_rng(0)
    cell, packet, dest = (free[rng.integers(0, free.size, 200)] for _ in range(3))
    carrying = rng.random(200) < 0.5
    states = drone_states(g.width, cell, cfg.f_max, packet, dest, carrying)
    mask = np.ones((200, N_ACTIONS), bool)
    mask[:, NOOP] = False
    actions = shortest_path_policy(cfg)(states, mask)
    assert (actions != NOOP).all()
    for k in range(200):
        goal = dest[k] if carrying[k] else packet[k]
        dist = bfs(g, int(goal))
        if cell[k] != goal:
            assert dist[int(g.next_cell[cell[k], actions[k]])] == dist[int(cell[k])] - 1


def test_refuel_heads_for_the_nearest_station_only_when_short():
    cfg = suite(LARGE).config
    g = cfg.grid
    stations = np.flatnonzero(g.fuel.reshape(-1))
    act = shortest_path_policy(cfg, refuel=True)
    plain = shortest_path_policy(cfg)
    mask = np.ones((1, N_ACTIONS), bool)
    mask[:, NOOP] = False
    cell, dest = 0, g.n_cells - 1  # opposite corners: 18 moves, more than the fuel
    short = drone_states(g.width, cell, 2, -1, dest, True)[None]
    near = {s: bfs(g, int(s))[cell] for s in stations}
    nearest = min(near, key=near.get)
    step = int(act(short, mask)[0])
    assert bfs(g, int(nearest))[int(g.next_cell[cell, step])] == near[nearest] - 1
    enough = drone_states(g.width, dest - 1, 2, -1, dest, True)[None]  # one move away
    assert act(enough, mask)[0] == plain(enough, mask)[0]
    assert g.next_cell[dest - 1, act(enough, mask)[0]] == dest
    with pytest.raises(ValueError, match="refuel"):
        shortest_path_policy(cfg.with_(map="....\n....\n...."), refuel=True)


def test_score_of_the_first_tasks_is_the_head_of_the_full_score():
    act = shortest_path_policy(suite(SMALL).config)
    full = score(act, SMALL, "raw")
    head = score(act, SMALL, "raw", first=30)
    assert head["n_tasks"] == 30
    assert head["regret"] == pytest.approx(full["regret"][:30], abs=1e-12)
    for bad in (0, 1001, 2.5):
        with pytest.raises(ValueError, match="first"):
            score(act, SMALL, "raw", first=bad)


def test_a_score_job_is_the_score_of_its_policy_after_a_trip_through_pickle():
    """``run_score`` (the leaderboard's scoring in a worker process) gives ``score``'s report,
    plus its seconds, for a heuristic rebuilt from its arguments and for a saved network."""
    jobs = [
        lb.ScoreJob(SMALL, (("refuel", True),), "raw", first=40, heuristic=True),
        lb.ScoreJob(SMALL, str(ROOT / "models" / "dqn_plain5x5_seed0.pt"), first=40),
    ]
    policies = [shortest_path_policy(suite(SMALL).config, refuel=True), jobs[1].policy]
    for job, policy in zip(jobs, policies, strict=True):
        report = lb.run_score(pickle.loads(pickle.dumps(job)))["report"]
        assert report.pop("score_s") > 0
        assert report == score(policy, SMALL, job.obs, first=40)


def test_reference_rows_are_the_suites_optimum_and_random_values():
    best, random = lb.reference_rows(SMALL)
    assert best["ratio_to_optimum"] == 1.0 and best["regret_mean"] == 0.0
    assert best["normalized_score"] == 1.0 and random["normalized_score"] == 0.0
    s = suite(SMALL)
    assert random["ratio_to_optimum"] == pytest.approx(s.random_values().mean() / s.optima().mean())
    assert random["success_rate"] is None
    for row in (best, random):
        check_metric("08_benchmark", "leaderboard", [row])


def test_study_networks_are_the_committed_tuned_files():
    nets = lb.study_networks(LARGE, ROOT / "models")
    assert len(nets) == 4
    record = json.loads((ROOT / "models" / "05_c8_tuning_plain.json").read_text())
    chosen = record["record"]["chosen"]
    plain = nets["plain DQN (notebook 05, C8)"]
    assert str(chosen) in plain["settings"] and all(p.is_file() for p in plain["files"])
    assert len(lb.study_networks(SMALL, ROOT / "models")) == 1
    with pytest.raises(FileNotFoundError, match="committed"):
        lb.study_networks(SMALL, ROOT / "no-such-models")


def test_a_peer_is_read_back_on_its_hash_and_a_broken_record_stops_the_run(tmp_path, caplog):
    pytest.importorskip("stable_baselines3")
    peer = lb.PeerConfig("sb3_dqn", SMALL, 300, (("lr", 5e-4), ("target_update_every", 250)))
    first = lb.load_or_train_peer(peer, tmp_path)
    assert not first["loaded"] and first["model"].is_file()
    again = lb.load_or_train_peer(peer, tmp_path)
    assert again["loaded"] and again["train_wall_s"] == first["train_wall_s"]
    # SB3 trains whole rounds of its vector envs: the steps reported are the ones it took.
    from stable_baselines3 import DQN

    taken = DQN.load(first["model"]).num_timesteps
    assert first["env_steps"] == again["env_steps"] == taken >= 300
    report = score(again["model"], SMALL, "relative", "dqn", first=10)
    assert 0 < report["n_tasks"] == 10
    other = lb.PeerConfig("sb3_dqn", SMALL, 512, peer.dqn_settings)
    assert other.hash() != peer.hash()
    side = tmp_path / f"{peer.name()}.json"
    record = side.read_text()
    assert json.loads(record)["learner"] == "sb3_dqn"
    # The one rule of learn.policy.load_or_train: a record of another learner, a record
    # whose model is gone, or one that is not JSON stops the run and is left as it is.
    side.write_text(json.dumps({**json.loads(record), "learner": "maskable_ppo"}))
    with pytest.raises(CorruptFileError, match="maskable_ppo"):
        lb.load_or_train_peer(peer, tmp_path)
    side.write_text(record)
    saved = first["model"].read_bytes()
    first["model"].write_bytes(b"not a zip")
    with pytest.raises(CorruptFileError, match=f"{first['model']}.*num_timesteps"):
        lb.load_or_train_peer(peer, tmp_path)
    first["model"].write_bytes(saved)
    first["model"].rename(tmp_path / "elsewhere.zip")
    with pytest.raises(CorruptFileError, match="missing"):
        lb.load_or_train_peer(peer, tmp_path)
    side.write_text("{not json")
    with pytest.raises(CorruptFileError, match=str(side)):
        lb.load_or_train_peer(peer, tmp_path)
    assert side.read_text() == "{not json"
    with pytest.raises(ValueError, match="dqn_settings"):
        lb.PeerConfig("sb3_dqn", SMALL, 300)
    with pytest.raises(ValueError, match="algo"):
        lb.PeerConfig("a3c", SMALL, 300)


def test_a_bench_file_of_another_learner_is_refused_and_kept(tmp_path):
    config = BenchConfig(train_tasks=8, eval_tasks=4, gradient_steps=4, eval_every=4)
    fitted = lb.load_or_fit_bench(config, SMALL, tmp_path)
    assert not fitted["loaded"]
    assert lb.load_or_fit_bench(config, SMALL, tmp_path)["loaded"]
    path = tmp_path / f"08_bench_{SMALL}_seed0.pt"
    shutil.copy(ROOT / "models" / "dqn_plain5x5_seed0.pt", path)
    before = path.read_bytes()
    with pytest.raises(CorruptFileError, match="08_bench"):
        lb.load_or_fit_bench(config, SMALL, tmp_path)
    assert path.read_bytes() == before


def test_the_readme_table_has_one_line_per_learner(tmp_path):
    rows = lb.reference_rows(SMALL) + lb.reference_rows(LARGE)
    head = {"notebook": "08_benchmark", "profile": "smoke", "seeds": [0], "wall_s": 1.0}
    path = tmp_path / "08_benchmark.json"
    path.write_text(json.dumps(head | {"claims": {}, "metrics": {"leaderboard": rows}}))
    table = render_leaderboard(tmp_path).splitlines()
    assert sum(line.startswith("| uniformly random | ") for line in table) == 1
    assert not any(line.startswith("| exact optimum") for line in table)
    assert len([line for line in table if line.startswith("| ")]) == 2
    path.write_text(json.dumps(head | {"claims": {}, "metrics": {"leaderboard": [{"x": 1}]}}))
    with pytest.raises(CorruptFileError, match="08_benchmark.json"):
        render_leaderboard(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "not been run" in render_leaderboard(empty)
