"""Every kind of file the study writes, read back broken (truncated, empty, garbage): the run
stops with ``CorruptFileError`` naming the file, and nothing in its folder changes. Missing
files: a missing model trains, a missing results file stops the report unless ``--partial``."""

from __future__ import annotations

import dataclasses
import functools
import json
import pickle
import re
import shutil
from pathlib import Path

import pytest
import torch

from dronelib.common.io import CorruptFileError, load_torch, read_json, update_json
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.tabular import Rendezvous
from dronelib.learn import curriculum as cur
from dronelib.learn.curriculum import (
    CurriculumConfig,
    CurriculumResult,
    build_network,
    load_or_train_curriculum,
    read_policy,
    save_policy,
)
from dronelib.learn.dqn import CHECKPOINT, DQNConfig, train
from dronelib.learn.policy import load_q_network, save_q_network, stored_hash
from dronelib.learn.tasks import DeliveryTask, RendezvousTask
from dronelib.study import pipeline
from dronelib.study.pipeline import (
    ReportError,
    render_benchmarks,
    render_policy,
    render_table,
    update_readme,
)
from dronelib.study.results import StudyRun

REPO_ROOT = Path(__file__).resolve().parents[1]

CORRUPTIONS = {
    "truncated": lambda data: data[: len(data) // 2],
    "empty": lambda data: b"",
    # Not UTF-8, not JSON, a pickle protocol header followed by nonsense.
    "garbage": lambda data: b"\x80\x04\x95garbage\xff\x00\x13" * 40,
}

TINY_DQN = DQNConfig(
    total_env_steps=64,
    num_envs=8,
    hidden=(8,),
    batch_size=8,
    buffer_size=64,
    learning_starts=8,
    train_every=8,
    eval_every=32,
    eval_episodes=0,
)
TINY = CurriculumConfig(
    dqn=TINY_DQN,
    map="delivery_5x5",
    level_steps=(16, 16),
    thresholds=(1.01, 1.01),
    eval_tasks=2,
    level_eval_tasks=2,
)
make_rendezvous = functools.partial(RendezvousTask, Rendezvous(2))


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden temporary files too), by relative path."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def corrupt(path: Path, how: str) -> dict[str, bytes]:
    """Break ``path`` in place; returns the snapshot of its folder that must survive."""
    path.write_bytes(CORRUPTIONS[how](path.read_bytes()))
    return snapshot(path.parent)


def names(path: Path) -> str:
    """A ``match=`` pattern: the message names the file (its full path)."""
    return re.escape(str(path))


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def originals(tmp_path_factory) -> dict[str, Path]:
    """One good file of each kind, written by the study's own writers (made once)."""
    root = tmp_path_factory.mktemp("originals")
    files = {}
    # The drone policy: a save_policy file of TINY (an untrained network; its bytes are real).
    net = build_network(TINY)
    log = [{"env_steps": 0, "bellman_updates": 0, "level": 0}]
    result = CurriculumResult(config=TINY, log=log, q_network=net, wall_s=0.0, switches=[])
    files["policy"] = root / "models" / "drone_policy.pt"
    save_policy(files["policy"], result)
    # A plain save_q_network file.
    files["q_network"] = root / "nets" / "net.pt"
    save_q_network(files["q_network"], net, DeliveryConfig("delivery_5x5"), TINY_DQN, "onehot")
    # A DQN checkpoint (a tiny rendezvous run).
    files["checkpoint"] = root / "run" / CHECKPOINT
    train(TINY_DQN, make_rendezvous, log_dir=files["checkpoint"].parent, progress=False)
    # A notebook's results file, benchmarks.json and a README with the report's markers.
    study = StudyRun("01_mdp", "smoke", root / "study", seeds=[0])
    study.claim("C1", paper="x", ours=1.0, ci95=None, optimum=1.0, verdict="partly")
    files["results"] = study.write()
    files["benchmarks"] = root / "study" / "results" / "benchmarks.json"
    update_json(files["benchmarks"], {"env_agent_steps_per_s": 1e6, "date": "today"})
    files["readme"] = root / "study" / "README.md"
    markers = [
        (pipeline.TABLE_START, pipeline.TABLE_END),
        (pipeline.BENCH_START, pipeline.BENCH_END),
        (pipeline.POLICY_START, pipeline.POLICY_END),
    ]
    body = "".join(f"\n{start}\nold\n{end}\n" for start, end in markers)
    files["readme"].write_text("# study\n" + body + "\nthe end\n")
    return files


@pytest.fixture
def copy(originals, tmp_path):
    """``copy(kind)``: a fresh copy of the original file of that kind, with its folder."""

    def make(kind: str) -> Path:
        source = originals[kind]
        target = tmp_path / kind / source.parent.name
        shutil.copytree(source.parent, target)
        return target / source.name

    return make


@pytest.fixture
def notebooks(tmp_path) -> Path:
    """A notebooks folder with one notebook, 01_mdp (the report then needs 01_mdp.json)."""
    folder = tmp_path / "notebooks"
    folder.mkdir()
    (folder / "01_mdp.ipynb").write_text("{}")
    return folder


def no_training(*args, **kwargs):
    raise AssertionError("a broken policy file must not be retrained over")


# ------------------------------------------------------------------------- torch files
@pytest.mark.parametrize("how", CORRUPTIONS)
def test_corrupt_drone_policy_stops_the_run(copy, how, monkeypatch):
    path = copy("policy")
    kept = corrupt(path, how)
    monkeypatch.setattr(cur, "train_curriculum", no_training)
    for call in (
        lambda: load_or_train_curriculum(TINY, path),
        lambda: stored_hash(path, cur.POLICY_FILE, cur.POLICY_HINT),
        lambda: read_policy(path),
    ):
        with pytest.raises(CorruptFileError, match=names(path)) as info:
            call()
        assert "delete the file or move it away" in str(info.value)
        assert info.value.path == path
    assert snapshot(path.parent) == kept


def test_drone_policy_missing_trains_and_another_hash_retrains_loudly(copy, caplog):
    path = copy("policy")
    assert load_or_train_curriculum(TINY, path).loaded  # the hash matches: read, not trained
    other = TINY.with_(dqn={"lr": 5e-4})
    with caplog.at_level("WARNING", logger="dronelib.learn.policy"):
        assert not load_or_train_curriculum(other, path).loaded
    assert str(path) in caplog.text and "replacing" in caplog.text
    assert stored_hash(path) == other.hash()
    path.unlink()
    assert not load_or_train_curriculum(TINY, path).loaded and stored_hash(path) == TINY.hash()


def test_drone_policy_without_its_metadata_is_not_taken_for_a_missing_one(copy, monkeypatch):
    # A plain save_q_network file where the policy should be: readable, but another learner's.
    path = copy("policy")
    net = build_network(TINY)
    save_q_network(path, net, DeliveryConfig("delivery_5x5"), TINY_DQN, "onehot")
    kept = snapshot(path.parent)
    monkeypatch.setattr(cur, "train_curriculum", no_training)
    for call in (lambda: load_or_train_curriculum(TINY, path), lambda: read_policy(path)):
        with pytest.raises(CorruptFileError, match="holds a DQN network, not a curriculum DQN"):
            call()
    # The curriculum's own file without its log: named, not retrained over.
    save_q_network(
        path, net, DeliveryConfig("delivery_5x5"), TINY_DQN, "onehot", learner="curriculum DQN"
    )
    kept = snapshot(path.parent)
    for call in (lambda: load_or_train_curriculum(TINY, path), lambda: read_policy(path)):
        with pytest.raises(CorruptFileError, match=r"lacks \['log'"):
            call()
    assert snapshot(path.parent) == kept


@pytest.mark.parametrize("how", CORRUPTIONS)
def test_corrupt_q_network_file(copy, how):
    path = copy("q_network")
    kept = corrupt(path, how)
    with pytest.raises(CorruptFileError, match=names(path)) as info:
        load_q_network(path)
    assert "saved Q-network" in str(info.value) and info.value.__cause__ is not None
    assert snapshot(path.parent) == kept


@pytest.mark.parametrize(
    "payload, reason",
    [
        ([1, 2], "holds a list, not a dict"),
        ({"meta": {}}, r"lacks the key\(s\) \['state_dict'\]"),
        ({"meta": {"obs": "onehot"}, "state_dict": {}}, "do not rebuild the network"),
    ],
)
def test_q_network_file_with_the_wrong_contents(tmp_path, payload, reason):
    path = tmp_path / "net.pt"
    torch.save(payload, path)
    kept = snapshot(tmp_path)
    with pytest.raises(CorruptFileError, match=reason):
        load_q_network(path)
    assert snapshot(tmp_path) == kept


def test_missing_torch_file_is_not_a_corrupt_one(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_q_network(tmp_path / "nothing.pt")
    with pytest.raises(CorruptFileError, match="not a regular file"):
        load_torch(tmp_path, "folder")
    assert stored_hash(tmp_path / "nothing.pt") is None


@pytest.mark.parametrize("how", CORRUPTIONS)
def test_corrupt_dqn_checkpoint_is_not_resumed_over(copy, how):
    path = copy("checkpoint")
    kept = corrupt(path, how)
    with pytest.raises(CorruptFileError, match=names(path)) as info:
        train(TINY_DQN, make_rendezvous, log_dir=path.parent, progress=False)
    assert "resume=False" in str(info.value)
    assert snapshot(path.parent) == kept
    # resume=False is the explicit way to start over: it trains and overwrites.
    train(TINY_DQN, make_rendezvous, log_dir=path.parent, resume=False, progress=False)
    assert load_torch(path, "checkpoint")["counters"]["env_steps"] == TINY_DQN.total_env_steps


def test_dqn_checkpoint_with_missing_or_broken_parts(copy):
    path = copy("checkpoint")
    state = torch.load(path, weights_only=False)
    other = dataclasses.replace(TINY_DQN, lr=0.5)
    for payload, config, error, reason in [
        ({k: v for k, v in state.items() if k != "replay"}, TINY_DQN, CorruptFileError, "lacks"),
        (state | {"replay": {"config": {}}}, TINY_DQN, CorruptFileError, "does not fit this run"),
        (state | {"config": None}, TINY_DQN, CorruptFileError, "config is not a dict"),
        (state, other, ValueError, "different DQNConfig"),  # not corrupt: another run's
    ]:
        torch.save(payload, path)
        kept = snapshot(path.parent)
        with pytest.raises(error, match=f"{names(path)}.*{reason}"):
            train(config, make_rendezvous, log_dir=path.parent, progress=False)
        assert snapshot(path.parent) == kept


def test_checkpoint_keeps_only_the_filled_replay(tmp_path):
    # 64 transitions in a 100k-slot buffer: the checkpoint holds 64, not 100k, of each field.
    config = dataclasses.replace(TINY_DQN, buffer_size=100_000)
    make = functools.partial(DeliveryTask, DeliveryConfig("delivery_5x5"))
    train(config, make, log_dir=tmp_path, progress=False)
    replay = load_torch(tmp_path / CHECKPOINT, "checkpoint")["replay"]
    assert {len(arr) for arr in replay["data"].values()} == {64}
    assert (tmp_path / CHECKPOINT).stat().st_size < 300_000


def test_corrupt_file_error_pickles():
    error = CorruptFileError("/x/y.pt", "thing", "broken", "fix it")
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is CorruptFileError and str(again) == str(error)
    assert again.path == Path("/x/y.pt") and isinstance(again, ValueError)


# -------------------------------------------------------------------------- JSON files
@pytest.mark.parametrize("how", CORRUPTIONS)
def test_corrupt_benchmarks_json_is_not_overwritten(copy, how):
    path = copy("benchmarks")
    kept = corrupt(path, how)
    with pytest.raises(CorruptFileError, match=names(path)):
        update_json(path, {"train_env_steps_per_s": 5.0})
    with pytest.raises(CorruptFileError, match=names(path)):
        render_benchmarks(path.parent)
    assert snapshot(path.parent) == kept


def test_json_of_the_wrong_type(tmp_path):
    path = tmp_path / "benchmarks.json"
    path.write_text("[1, 2]")
    with pytest.raises(CorruptFileError, match="holds a JSON list, not a dict"):
        update_json(path, {"a": 1})
    path.write_text("null")
    with pytest.raises(CorruptFileError, match="holds a JSON null"):
        read_json(path, "thing")
    assert path.read_text() == "null"


@pytest.mark.parametrize("how", CORRUPTIONS)
def test_corrupt_results_file_stops_the_report(copy, how, notebooks, capsys):
    path = copy("results")
    readme = path.parent / "README.md"
    shutil.copy(copy("readme"), readme)
    kept = corrupt(path, how)
    with pytest.raises(CorruptFileError, match=names(path)):
        render_table(path.parent)
    with pytest.raises(CorruptFileError, match=names(path)):
        update_readme(readme, path.parent, notebooks_dir=notebooks)
    with pytest.raises(CorruptFileError, match=names(path)):
        update_readme(readme, path.parent, partial=True, notebooks_dir=notebooks)
    args = ["report", "--results-dir", str(path.parent), "--readme", str(readme)]
    assert pipeline.main([*args, "--notebooks-dir", str(notebooks)]) == 1
    err = capsys.readouterr().err
    assert str(path) in err and f"{readme} was not changed" in err
    assert snapshot(path.parent) == kept


@pytest.mark.parametrize(
    "edit, reason",
    [
        (lambda d: [d], "holds a JSON list"),
        (lambda d: d | {"claims": {"C1": {"ours": 1}}}, "claim C1 has no verdict"),
        (lambda d: d | {"claims": {"C1": d["claims"]["C1"] | {"verdict": "ok"}}}, "verdict 'ok'"),
        (lambda d: d | {"claims": ["C1"]}, "claims are not a JSON object"),
        (lambda d: {k: v for k, v in d.items() if k != "seeds"}, r"lacks the key\(s\) \['seeds'"),
        (lambda d: d | {"metrics": {"policy": [1]}}, r"metrics\.policy must be a dict"),
        (lambda d: d | {"notebook": "01_mdp", "metrics": {}}, "holds the results of '01_mdp'"),
    ],
)
def test_malformed_results_file_stops_the_report(copy, notebooks, edit, reason):
    path = copy("results")
    readme = path.parent / "README.md"
    shutil.copy(copy("readme"), readme)
    # Named 05_curriculum so that render_policy reads its metrics too.
    path = path.rename(path.with_name("05_curriculum.json"))
    (notebooks / "05_curriculum.ipynb").write_text("{}")
    (notebooks / "01_mdp.ipynb").unlink()
    data = json.loads(path.read_text()) | {"notebook": "05_curriculum", "metrics": {}}
    path.write_text(json.dumps(edit(data)))
    kept = snapshot(path.parent)
    with pytest.raises(CorruptFileError, match=f"{names(path)}.*{reason}"):
        update_readme(readme, path.parent, notebooks_dir=notebooks)
    with pytest.raises(CorruptFileError, match=f"{names(path)}.*{reason}"):
        render_policy(path.parent)
    assert snapshot(path.parent) == kept


@pytest.mark.parametrize("how", CORRUPTIONS)
def test_corrupt_readme_is_left_as_it_is(copy, how, notebooks):
    results = copy("results")
    readme = results.parent / "README.md"
    shutil.copy(copy("readme"), readme)
    if how == "truncated":  # cut before the end marker of the table
        text = readme.read_bytes()
        readme.write_bytes(text[: text.index(pipeline.TABLE_END.encode()) - 2])
        kept = snapshot(readme.parent)
    else:
        kept = corrupt(readme, how)
    with pytest.raises(CorruptFileError, match=names(readme)):
        update_readme(readme, results.parent, notebooks_dir=notebooks)
    assert snapshot(readme.parent) == kept


# ------------------------------------------------------------------- missing report inputs
def test_report_refuses_incomplete_results_unless_partial(copy, notebooks, capsys):
    results = copy("results")
    folder = results.parent
    readme = folder / "README.md"
    shutil.copy(copy("readme"), readme)
    (notebooks / "02_dqn.ipynb").write_text("{}")  # whose results file is missing
    kept = snapshot(folder)
    missing = folder / "02_dqn.json"
    base = ["report", "--readme", str(readme), "--notebooks-dir", str(notebooks)]

    with pytest.raises(ReportError, match=names(missing) + ".*--partial"):
        update_readme(readme, folder, notebooks_dir=notebooks)
    assert pipeline.main([*base, "--results-dir", str(folder)]) == 1
    assert str(missing) in capsys.readouterr().err
    # A mistyped results folder never becomes a table of "not run yet", --partial or not.
    for extra in ([], ["--partial"]):
        assert pipeline.main([*base, "--results-dir", str(folder / "nope"), *extra]) == 1
        assert "nope does not exist" in capsys.readouterr().err
    with pytest.raises(ReportError, match="does not exist"):
        render_table(folder / "nope")
    assert snapshot(folder) == kept

    # --partial reports what is there; the missing notebook's rows say "not run yet".
    assert pipeline.main([*base, "--results-dir", str(folder), "--partial"]) == 0
    assert str(missing) in capsys.readouterr().out
    text = readme.read_text()
    assert "| C1 |" in text and "old" not in text and text.count("not run yet") == 22
    assert pipeline.main([*base, "--results-dir", str(folder), "--partial"]) == 0
    assert "no change" in capsys.readouterr().out

    readme.unlink()
    assert pipeline.main([*base, "--results-dir", str(folder), "--partial"]) == 1
    assert f"README {readme} does not exist" in capsys.readouterr().err
    assert not readme.exists()


def test_the_committed_results_make_a_complete_report(tmp_path):
    """``make report`` needs no --partial on the repo's own results (checked on copies)."""
    readme = tmp_path / "README.md"
    shutil.copy(REPO_ROOT / "README.md", readme)
    results = tmp_path / "results"
    shutil.copytree(REPO_ROOT / "results", results)
    assert update_readme(readme, results) == []


def test_a_model_file_of_another_learner_stops_the_run_and_is_kept(tmp_path):
    """A DQN file where PPO's actor belongs, and a PPO file where 03's DQN belongs: each run
    stops naming the path, and the user's file is never retrained over."""
    from dronelib.solve.taskset import TaskSet
    from dronelib.study import per
    from dronelib.study.drone_policy import load_or_train_ppo
    from dronelib.study.profiles import ppo_config

    root = Path(__file__).resolve().parents[1] / "models"
    cases = [
        (
            root / "dqn_curriculum_seed0.pt",
            "curriculum DQN",
            lambda p: load_or_train_ppo(ppo_config("smoke", 0), p),
        ),
        (
            root / "ppo_seed0.pt",
            "ppo",
            lambda p: per.load_or_train_single_agent(
                DQNConfig(total_env_steps=64), DeliveryConfig(), TaskSet(DeliveryConfig(), 2), p
            ),
        ),
    ]
    for source, kind, run in cases:
        path = tmp_path / source.name
        shutil.copy(source, path)
        before = path.read_bytes()
        with pytest.raises(CorruptFileError, match=f"holds a {kind} network") as error:
            run(path)
        assert str(path) in str(error.value)
        assert path.read_bytes() == before


def test_a_results_file_in_place_of_the_benchmarks_stops_the_report(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    shutil.copy(
        Path(__file__).resolve().parents[1] / "results" / "01_mdp.json", results / "benchmarks.json"
    )
    before = (results / "benchmarks.json").read_bytes()
    with pytest.raises(CorruptFileError, match="none of the benchmark keys") as error:
        render_benchmarks(results)
    assert "benchmarks.json" in str(error.value)
    assert (results / "benchmarks.json").read_bytes() == before


def test_training_costs_refuse_another_notebooks_results(tmp_path):
    from dronelib.study.scaling import training_costs

    results = Path(__file__).resolve().parents[1] / "results"
    shutil.copy(results / "01_mdp.json", tmp_path / "05_curriculum.json")
    with pytest.raises(CorruptFileError, match="holds the results of '01_mdp'") as error:
        training_costs(tmp_path)
    assert "05_curriculum.json" in str(error.value)
    rows = training_costs(results)  # the committed files are each their own notebook's
    assert all(r["status"] in ("ok", "not run yet") for r in rows)


def test_the_committed_runs_are_read_back_by_the_full_profile_not_retrained(monkeypatch):
    """``make all`` reuses the committed networks: the full profile's configs match the hashes
    their files keep (the drone policy's PPO seeds and critic, notebook 04's 5x5 bases,
    notebook 08's SB3 peers), so
    nothing is trained again and no committed file is replaced."""
    from dronelib.study import drone_policy
    from dronelib.study.correction import base_config
    from dronelib.study.profiles import critic_config, ppo_config, sizes

    root = Path(__file__).resolve().parents[1]
    monkeypatch.setattr(drone_policy, "train_ppo", no_training)
    monkeypatch.setattr(drone_policy, "fit_critic", no_training)
    monkeypatch.setattr(cur, "train_curriculum", no_training)
    for seed in range(3):
        run = drone_policy.load_or_train_ppo(
            ppo_config("full", seed), drone_policy.ppo_model_path(root, seed)
        )
        assert run.loaded
        if seed == 0:
            path = drone_policy.critic_model_path(root, 0)
            assert drone_policy.load_or_fit_critic(run, critic_config("full"), path).loaded
    base = base_config(sizes("04_correction", "full"), str(root))
    for seed in range(3):
        config = base.curriculum.with_(dqn={"seed": seed})
        assert load_or_train_curriculum(config, cur.policy_path(root, base.name, seed)).loaded
    # Notebook 08's SB3 peers, each suite's full-profile budget, DQN on 03's C5 settings.
    from dronelib.study import leaderboard

    monkeypatch.setattr(leaderboard, "_train_peer", no_training)
    bench = sizes("08_benchmark", "full")
    c5 = json.loads((root / "models" / "03_per_c5_tuning.json").read_text())["record"]["chosen"]
    for name, steps in (
        ("delivery-10x10-v1", bench.peer_steps_10x10),
        ("delivery-5x5-v1", bench.peer_steps_5x5),
    ):
        for algo in leaderboard.PEERS:
            dqn = tuple(c5.items()) if algo == "sb3_dqn" else ()
            peer = leaderboard.PeerConfig(algo, name, steps, dqn)
            assert leaderboard.load_or_train_peer(peer, root / "models")["loaded"]
