"""The results helper and the notebook runner, on tiny notebooks in a throw-away repo layout."""

from __future__ import annotations

import json
import os
from pathlib import Path

import nbformat
import numpy as np
import pytest

from dronelib.common import io as common_io
from dronelib.common.io import CorruptFileError, to_jsonable
from dronelib.common.stats import mean_ci95
from dronelib.study import pipeline as study
from dronelib.study.pipeline import StudyRunError, render_table, run_notebooks, update_readme
from dronelib.study.results import StudyRun

CONTRACT_KEYS = {"notebook", "profile", "seeds", "wall_s", "metrics", "claims"}

PARAMETERS = 'profile = "smoke"\nout_dir = "."'
RECORDING_CELL = """\
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
from dronelib.study.results import StudyRun

run = StudyRun("{stem}", profile, out_dir, seeds=[0, 1])
fig, ax = plt.subplots(figsize=(2, 2))
ax.plot([0, 1], [0, 1])
run.savefig(fig, "line")
run.metric("answer", 42)
run.claim("{cid}", paper=1.0, ours=0.9, ci95=(0.8, 1.0), optimum=1.0, verdict="partly")
run.write()
"""


def make_notebook(path: Path, *cells: str) -> None:
    parameters = nbformat.v4.new_code_cell(PARAMETERS, metadata={"tags": ["parameters"]})
    notebook = nbformat.v4.new_notebook()
    notebook.cells = [parameters, *(nbformat.v4.new_code_cell(cell) for cell in cells)]
    path.parent.mkdir(parents=True, exist_ok=True)
    nbformat.write(notebook, path)


def recording_notebook(repo: Path, stem: str, cid: str) -> None:
    make_notebook(repo / "notebooks" / f"{stem}.ipynb", RECORDING_CELL.format(stem=stem, cid=cid))


@pytest.fixture(scope="module")
def smoke_repo(tmp_path_factory):
    """A repo with two good notebooks, run once in the smoke profile."""
    repo = tmp_path_factory.mktemp("repo")
    recording_notebook(repo, "01_alpha", "C1")
    recording_notebook(repo, "02_beta", "C10")
    (repo / "notebooks" / "notes.ipynb").write_text("{}")  # not NN_*: never run
    return repo, run_notebooks("smoke", repo_root=repo)


# ------------------------------------------------------------------------------ the runner


def test_smoke_run_writes_under_build_smoke(smoke_repo):
    repo, done = smoke_repo
    smoke = repo / "build" / "smoke"
    assert [entry["notebook"] for entry in done] == ["01_alpha", "02_beta"]
    for stem, cid in [("01_alpha", "C1"), ("02_beta", "C10")]:
        number = stem[:2]
        assert (smoke / "figures" / f"{number}_line.png").is_file()
        assert (smoke / "notebooks" / f"{stem}.ipynb").is_file()
        data = json.loads((smoke / "results" / f"{stem}.json").read_text())
        assert CONTRACT_KEYS <= set(data)
        assert data["profile"] == "smoke"
        assert data["seeds"] == [0, 1]
        assert data["metrics"] == {"answer": 42}
        assert data["claims"][cid]["ci95"] == [0.8, 1.0]
    # Smoke runs never touch the committed full outputs.
    assert not (repo / "figures").exists()
    assert not (repo / "results").exists()


def test_executed_notebook_got_the_runner_parameters(smoke_repo):
    repo, _ = smoke_repo
    executed = nbformat.read(repo / "build" / "smoke" / "notebooks" / "01_alpha.ipynb", 4)
    injected = [c for c in executed.cells if "injected-parameters" in c.metadata.get("tags", [])]
    assert len(injected) == 1
    assert f'out_dir = "{repo / "build" / "smoke"}"' in injected[0].source


def test_full_run_writes_at_the_root_and_drops_stale_figures(tmp_path):
    recording_notebook(tmp_path, "01_alpha", "C1")
    recording_notebook(tmp_path, "02_beta", "C2")
    stale = tmp_path / "figures" / "02_old.png"
    kept = tmp_path / "figures" / "01_other.png"
    for figure in (stale, kept):
        figure.parent.mkdir(exist_ok=True)
        figure.write_bytes(b"")
    done = run_notebooks("full", only=["02"], repo_root=tmp_path)
    assert [entry["notebook"] for entry in done] == ["02_beta"]
    assert (tmp_path / "figures" / "02_line.png").is_file()
    assert not stale.exists()
    assert kept.exists()
    assert json.loads((tmp_path / "results" / "02_beta.json").read_text())["profile"] == "full"
    assert (tmp_path / "build" / "full" / "notebooks" / "02_beta.ipynb").is_file()
    assert not (tmp_path / "build" / "smoke").exists()


def test_failing_cell_fails_the_run_naming_notebook_and_cell(tmp_path, capsys):
    make_notebook(tmp_path / "notebooks" / "01_broken.ipynb", "x = 1", "raise KeyError('boom')")
    recording_notebook(tmp_path, "02_after", "C2")
    with pytest.raises(StudyRunError) as failure:
        run_notebooks("smoke", repo_root=tmp_path)
    message = str(failure.value)
    assert "01_broken.ipynb" in message
    # Cell 3 of the executed notebook: parameters, injected parameters, `x = 1`, the raise.
    assert "cell 3 (In [4])" in message
    assert "KeyError" in message and "boom" in message
    # The run stops at the failure: later notebooks may need what the failed one makes.
    assert not (tmp_path / "build" / "smoke" / "results" / "02_after.json").exists()
    assert "0 of 2 notebooks done" in capsys.readouterr().out


def test_notebook_that_writes_no_results_fails_the_run(tmp_path):
    make_notebook(tmp_path / "notebooks" / "01_silent.ipynb", "x = 1")
    environment = dict(os.environ)
    with pytest.raises(StudyRunError, match="01_silent.ipynb ran but did not write"):
        run_notebooks("smoke", repo_root=tmp_path)
    assert dict(os.environ) == environment  # the kernels' PYTHONPATH does not leak out


def test_runner_rejects_unknown_profile_and_numbers(tmp_path):
    recording_notebook(tmp_path, "01_alpha", "C1")
    with pytest.raises(ValueError, match="profile"):
        run_notebooks("medium", repo_root=tmp_path)
    with pytest.raises(StudyRunError, match="no notebook numbered"):
        run_notebooks("smoke", only=["07"], repo_root=tmp_path)


def test_cli_exits_non_zero_with_the_message(monkeypatch, capsys):
    def failing_run(profile, only=None, repo_root=None):
        raise StudyRunError("notebook 03_x.ipynb failed in cell 2")

    monkeypatch.setattr(study, "run_notebooks", failing_run)
    assert study.main(["run", "--profile", "smoke"]) == 1
    assert "03_x.ipynb failed in cell 2" in capsys.readouterr().err


# ------------------------------------------------------------------------------ the report


def write_results(results_dir: Path, stem: str, claims: dict, profile: str = "full") -> None:
    results_dir.mkdir(parents=True, exist_ok=True)
    payload = {"notebook": stem, "profile": profile, "seeds": [0], "wall_s": 1.5}
    payload |= {"metrics": {}, "claims": claims}
    (results_dir / f"{stem}.json").write_text(json.dumps(payload))


CLAIM = {"paper": "5.74 min", "ours": 0.123456, "ci95": [0.1, 0.2], "optimum": 0.5}


def test_render_table_has_all_twelve_rows(tmp_path):
    write_results(tmp_path, "03_ga", {"C10": CLAIM | {"verdict": "partly", "note": "a | b"}})
    (tmp_path / "benchmarks.json").write_text('{"steps_per_s": 1}')  # not a notebook's results
    table = render_table(tmp_path)
    rows = [line for line in table.splitlines() if line.startswith("| C")]
    assert [row.split("|")[1].strip() for row in rows] == [f"C{i}" for i in range(1, 13)]
    c10 = rows[9]
    assert "0.1235 (95% CI [0.1, 0.2])" in c10
    assert "partly: a \\| b" in c10
    assert "`" + tmp_path.name + "/03_ga.json` from `notebooks/03_ga.ipynb`" in c10
    assert "paper: 5.74 min" in c10 and "Fig. 16" in c10
    assert sum("not run yet" in row for row in rows) == 11
    assert "Results files (profile, wall time, seeds): `" + tmp_path.name in table
    assert "03_ga.json` (full, 1.5 s, seeds [0])." in table
    assert "benchmarks" not in table


def test_render_table_shows_an_earlier_verdict_one_line_below_when_it_differs(tmp_path):
    earlier = {
        "settings": "under notebook 02's earlier hand-set settings",
        "ours": 0.45,
        "ci95": [0.3, 0.6],
        "verdict": "not reproduced",
        "note": "0/10 seeds",
    }
    claims = {
        "C1": CLAIM | {"verdict": "partly", "earlier": earlier},
        "C3": CLAIM | {"verdict": "partly", "earlier": earlier | {"verdict": "partly"}},
    }
    write_results(tmp_path, "02_dqn", claims)
    lines = render_table(tmp_path).splitlines()
    c1 = next(i for i, line in enumerate(lines) if line.startswith("| C1 "))
    below = lines[c1 + 1]
    assert below.startswith("|  | under notebook 02's earlier hand-set settings: | 0.45 (95% CI")
    assert "not reproduced: 0/10 seeds" in below
    c3 = next(i for i, line in enumerate(lines) if line.startswith("| C3 "))
    assert lines[c3 + 1].startswith("| C4 ")  # the same verdict: no second line


def test_study_run_checks_an_earlier_verdict(tmp_path):
    from dronelib.study.results import StudyRun

    run = StudyRun("02_dqn", "smoke", tmp_path, seeds=[0])
    earlier = {"settings": "s", "ours": 1, "ci95": None, "verdict": "partly", "note": ""}

    def claim(**changes):
        given = {k: v for k, v in (earlier | changes).items() if v is not ...}
        return run.claim("C1", "p", 1, None, None, "partly", earlier=given)

    with pytest.raises(ValueError, match="lacks \\['note'\\]"):
        claim(note=...)
    with pytest.raises(ValueError, match="earlier's verdict must be one of"):
        claim(verdict="maybe")
    assert claim(x=2)["earlier"] == earlier


def test_render_table_rejects_a_claim_in_two_files(tmp_path):
    write_results(tmp_path, "01_a", {"C1": CLAIM | {"verdict": "partly"}})
    write_results(tmp_path, "02_b", {"C1": CLAIM | {"verdict": "partly"}})
    with pytest.raises(ValueError, match="C1 is in both"):
        render_table(tmp_path)


def test_update_readme_replaces_only_between_the_markers(tmp_path):
    results_dir = tmp_path / "results"
    write_results(results_dir, "01_mdp", {"C1": CLAIM | {"verdict": "reproduced"}})
    readme = tmp_path / "README.md"
    before = "# title\n\nintro\n\n<!-- reproduction-table:start -->\n"
    after = "<!-- reproduction-table:end -->\n\nmore text\n"
    readme.write_text(before + "old table\n" + after)
    notebooks = tmp_path / "notebooks"  # the report needs one results file per notebook
    notebooks.mkdir()
    (notebooks / "01_mdp.ipynb").write_text("{}")
    update_readme(readme, results_dir, notebooks_dir=notebooks)
    text = readme.read_text()
    assert text.startswith(before) and text.endswith(after)
    assert "old table" not in text
    assert text.count("| C") == 12
    update_readme(readme, results_dir, notebooks_dir=notebooks)
    assert readme.read_text() == text  # regenerating is a no-op


def test_update_readme_needs_the_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# no markers\n")
    with pytest.raises(ValueError, match="reproduction-table:start"):
        update_readme(readme, tmp_path, partial=True)


# --------------------------------------------------------------------------- the results API


def test_study_run_validates_its_fields(tmp_path):
    with pytest.raises(ValueError, match=r"profile must be one of \['smoke', 'full'\]"):
        StudyRun("01_mdp", "fast", tmp_path, seeds=[0])
    with pytest.raises(ValueError, match="notebook"):
        StudyRun("mdp", "smoke", tmp_path, seeds=[0])
    run = StudyRun("01_mdp", "smoke", tmp_path, seeds=[0])
    good = {"paper": 1, "ours": 1, "ci95": None, "optimum": None, "verdict": "reproduced"}
    for cid in ["C0", "C13", "c1", "C01", "X1"]:
        with pytest.raises(ValueError, match="cid"):
            run.claim(cid, **good)
    with pytest.raises(ValueError, match="verdict"):
        run.claim("C1", **(good | {"verdict": "mostly"}))
    with pytest.raises(ValueError, match="ci95"):
        run.claim("C1", **(good | {"ci95": [1, 2, 3]}))
    with pytest.raises(ValueError, match="figure name"):
        run.savefig(None, "../escape")


def test_write_is_atomic_and_plain_json(tmp_path, monkeypatch):
    run = StudyRun("05_ga", "full", tmp_path, seeds=np.arange(3))
    run.metric("returns", np.array([1.0, np.nan]))
    run.metric("best", {"agents": np.int64(3), "ok": np.bool_(True)})
    run.claim(
        "C10", paper="15%", ours=np.float32(0.5), ci95=(0.25, 0.75), optimum=1, verdict="partly"
    )
    path = run.write()
    assert path == tmp_path / "results" / "05_ga.json"
    data = json.loads(path.read_text())
    assert set(data) == CONTRACT_KEYS
    assert data["seeds"] == [0, 1, 2] and data["wall_s"] >= 0
    assert data["metrics"] == {"returns": [1.0, None], "best": {"agents": 3, "ok": True}}
    assert data["claims"]["C10"]["ours"] == 0.5

    # A write that dies halfway leaves the old file whole and no temp file behind.
    def broken_dump(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(common_io.json, "dump", broken_dump)
    with pytest.raises(OSError, match="disk full"):
        run.write()
    assert json.loads(path.read_text()) == data
    assert [p.name for p in path.parent.iterdir()] == ["05_ga.json"]


def test_savefig_names_by_notebook_number(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, _ = plt.subplots()
    path = StudyRun("07_curriculum", "smoke", tmp_path, seeds=[0]).savefig(fig, "curves")
    plt.close(fig)
    assert path == tmp_path / "figures" / "07_curves.png"
    assert path.read_bytes().startswith(b"\x89PNG")


def test_mean_ci95():
    assert mean_ci95([2.0]) == (2.0, 2.0, 2.0)
    mean, lo, hi = mean_ci95([1.0, 2.0, 3.0])
    # t(0.975, 2) = 4.3027; sd = 1; half width = 4.3027 / sqrt(3).
    assert mean == 2.0 and hi - mean == pytest.approx(4.302653 / 3**0.5, rel=1e-6)
    assert mean - lo == pytest.approx(hi - mean)
    with pytest.raises(ValueError):
        mean_ci95([])


def test_to_jsonable_rejects_unknown_types():
    assert to_jsonable((np.float64(1.5), Path("a"), float("inf"))) == [1.5, "a", None]
    with pytest.raises(TypeError, match="object"):
        to_jsonable(object())


def test_update_json_keeps_other_keys_and_is_readable(tmp_path):
    from dronelib.common.io import update_json

    path = tmp_path / "bench.json"
    update_json(path, {"a": 1, "b": {"x": 2}})
    update_json(path, {"b": 3, "c": np.float64(0.5)})
    assert json.loads(path.read_text()) == {"a": 1, "b": 3, "c": 0.5}
    assert oct(path.stat().st_mode & 0o777) == "0o644"
    assert not [p for p in tmp_path.iterdir() if p.name != "bench.json"]


def test_render_policy_tables(tmp_path):
    from dronelib.study.pipeline import render_policy

    assert "not been run" in render_policy(tmp_path)
    policy = {
        "return_mean": 0.1,
        "return_ci95": [0.05, 0.15],
        "optimum_mean": 0.2,
        "ratio_to_optimum": 0.5,
        "success_rate": 0.6,
        "optimal_success_rate": 0.7,
        "train_wall_s": 400.0,
        "env_steps": 4.8e7,
        "regret_mean": 0.02,
        "normalized_score": 0.9,
        "learner": "ppo",
        "n_tasks": 1000,
    }
    bound = {"loss": "classification", "states": "uniform", "gradient_steps": 60000}
    metrics = {"policy": policy, "dqn_policy": policy | {"learner": "dqn"}, "upper_bound": bound}
    write_results(tmp_path, "05_curriculum", {})
    results = json.loads((tmp_path / "05_curriculum.json").read_text())
    (tmp_path / "05_curriculum.json").write_text(json.dumps(results | {"metrics": metrics}))
    row = {"fraction_of_optimum": 0.8, "return_mean": 1.0}
    table = {"3": {"ga": row, "optimum": {"return_mean": 1.25}}}
    results06 = results | {"notebook": "06_ga"}
    (tmp_path / "06_ga.json").write_text(json.dumps(results06 | {"metrics": {"assignment": table}}))
    text = render_policy(tmp_path)
    assert "PPO (the drone policy)" not in text  # the leaderboard's
    assert "`classification` on `uniform` states, 60000 gradient steps" in text
    assert "| GA | 0.8 |" in text and "| as given |  |" in text
    assert "| exact optimum (return) | 1.25 |" in text
    assert "held-out tasks" not in text  # 06 without the metric: no critic line
    critic = {
        "n_tasks": 1000,
        "critic": {"corr": 0.99, "rmse": 0.04},
        "logits": {"corr": 0.05, "rmse": 10.0},
    }
    metrics06 = {"assignment": table, "critic": critic}
    (tmp_path / "06_ga.json").write_text(json.dumps(results06 | {"metrics": metrics06}))
    text = render_policy(tmp_path)
    assert "on 1000 held-out tasks: correlation 0.99 with the policy's exact values" in text
    assert "(RMSE 0.04); the actor's largest logit: 0.05 (RMSE 10)." in text


def test_render_benchmarks_shows_the_stacked_speedups(tmp_path):
    from dronelib.study.pipeline import render_benchmarks

    data = {
        "env_agent_steps_per_s": 1e6,
        "stacked_dqn_speedup": {"h16": 6.56, "h64": 4.0},
        "stacked_dqn_setup": {"date": "2026-12-18"},
        "machine": {"nproc": 2},
        "date": "2026-12-16",
    }
    (tmp_path / "benchmarks.json").write_text(json.dumps(data))
    text = render_benchmarks(tmp_path)
    assert "| 36 rendezvous DQNs in lockstep vs one at a time, hidden 16 | 6.56 | x |" in text
    assert "| delivery env, best batch size | 1,000,000 | agent-steps/s |" in text
    assert "2026-12-16 (the lockstep DQN rows 2026-12-18)." in text


def test_render_scaling_tables(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    assert study.render_scaling(results) == "Notebook 07 has not been run yet."
    interval = {"mean": 2.0, "ci95": [1.5, 2.5], "episodes": 4}
    metrics = {
        "fleet_seeds": 3,
        "fleet_size": [
            {"n_agents": 10, "method": "greedy_nearest", "seconds": [0.001, 0, 0.002],
             "fraction": [0.9, 0.8, 1.0], "runs": 3},
            {"n_agents": 10000, "method": "greedy_nearest", "seconds": [0.2, 0.1, 0.3],
             "fraction": [None, None, None], "runs": 3},
            {"n_agents": 10, "method": "hungarian_exact", "seconds": [0.1, 0.05, 0.15],
             "fraction": [1.0, 1.0, 1.0], "runs": 3},
        ],
        "dispatch_drones": 10,
        "continuous_operation": [
            {"rate": 0.1, "dispatcher": "ga", "steps": 1000, "deliveries_per_100": interval,
             "mean_delivery_time": {"mean": None, "ci95": None, "episodes": 0},
             "waiting": interval, "lost": interval,
             "upper_bound_fraction": {"mean": 0.25, "ci95": [0.2, 0.3], "episodes": 4},
             "idle_share": {"mean": 0.5, "ci95": [0.4, 0.6], "episodes": 4}},
            {"rate": 0.6, "dispatcher": "ga", "steps": 1000, "deliveries_per_100": interval,
             "mean_delivery_time": interval, "waiting": interval, "lost": interval},
        ],
    }  # fmt: skip
    path = results / "07_scaling.json"
    head = {"notebook": "07_scaling", "profile": "smoke", "seeds": [0], "wall_s": 1.0, "claims": {}}
    path.write_text(json.dumps({**head, "metrics": metrics}))
    text = study.render_scaling(results)
    assert "| drones | greedy nearest | Hungarian on exact values |" in text
    assert "| 10 | 0.001 s / 0.900 | 0.1 s / 1.000 |" in text
    assert "| 10,000 | 0.2 s | - |" in text
    assert "runs of 1000 steps" in text and "(of 10)" in text
    assert "| dispatcher | 0.1 packets per step | 0.6 packets per step |" in text
    # A row written before the idle share was recorded goes without it.
    assert (
        "| ga | 2 (1.5 to 2.5), 25% of bound, lost 2, idle 50% | 2 (1.5 to 2.5), lost 2 |" in text
    )
    assert "stranded_frontier" not in text
    metrics["stranded_frontier"] = [
        {"rate": rate, "dispatcher": f"stranded {cost:g}", "steps": 1000, "stranded": cost,
         "deliveries_per_100": interval,
         "sustained_per_100": {**interval, "mean": 10 * rate - cost},
         "lost": {**interval, "mean": -1 / cost}}
        for rate in (0.1, 0.6) for cost in (-2.0, -10.0)
    ]  # fmt: skip
    path.write_text(json.dumps({**head, "metrics": metrics}))
    text = study.render_scaling(results)
    assert "| stranded cost | tasks taken | 0.1 packets per step | 0.6 packets per step |" in text
    # A file written before the share was recorded shows none.
    assert (
        "| -2 | - | 3, lost 0.5 | 8, lost 0.5 |\n| -10 | - | 11, lost 0.1 | 16, lost 0.1 |" in text
    )
    for r in metrics["stranded_frontier"]:
        r["acceptance_share"] = 0.5 if r["stranded"] == -2.0 else 0.25
    path.write_text(json.dumps({**head, "metrics": metrics}))
    text = study.render_scaling(results)
    assert "| -2 | 50% | 3, lost 0.5 | 8, lost 0.5 |\n| -10 | 25% | 11, lost 0.1 |" in text
    del metrics["continuous_operation"]
    path.write_text(json.dumps({**head, "metrics": metrics}))
    with pytest.raises(CorruptFileError, match="metrics are malformed"):
        study.render_scaling(results)


def test_the_kernel_environment_creates_its_config_folders_under_build(tmp_path, monkeypatch):
    for variable in study.CONFIG_DIRS:
        monkeypatch.delenv(variable, raising=False)
    elsewhere = tmp_path / "theirs" / "ipython"
    monkeypatch.setenv("IPYTHONDIR", str(elsewhere))
    with study.kernel_environment(tmp_path):
        for variable, folder in study.CONFIG_DIRS.items():
            if variable != "IPYTHONDIR":
                assert os.environ[variable] == str(tmp_path / "build" / ".config" / folder)
                assert Path(os.environ[variable]).is_dir()
        assert os.environ["IPYTHONDIR"] == str(elsewhere)
    # A folder the user chose outside build/ is theirs: left to the tool that uses it.
    assert not elsewhere.exists()
    assert "MPLCONFIGDIR" not in os.environ


def test_the_kernel_talks_over_ipc_so_ipykernel_warns_of_no_plain_tcp(tmp_path, capfd):
    transport = (
        "import json\nfrom ipykernel.connect import get_connection_info\n"
        "print('transport:', json.loads(get_connection_info())['transport'])"
    )
    make_notebook(
        tmp_path / "notebooks" / "01_alpha.ipynb",
        RECORDING_CELL.format(stem="01_alpha", cid="C1"),
        transport,
    )
    run_notebooks("smoke", repo_root=tmp_path)
    executed = nbformat.read(tmp_path / "build" / "smoke" / "notebooks" / "01_alpha.ipynb", 4)
    assert executed.cells[-1].outputs[0]["text"].strip() == "transport: ipc"
    assert "without encryption" not in capfd.readouterr().err
