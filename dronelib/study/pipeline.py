"""The study's pipeline: run the notebooks, then rebuild the README's reproduction table.

    python -m dronelib.study run --profile full|smoke [--only 01 02 ...]
    python -m dronelib.study report [--results-dir results] [--readme README.md] [--partial]
    python -m dronelib.study html [--executed build/full/notebooks] [--docs docs]

Each notebook gets three papermill parameters: ``profile``, ``INTERACTIVE = False`` (no widgets
headless) and ``out_dir`` (an absolute path:
the repo root for full, ``<repo>/build/smoke`` for smoke), and writes its figures and its
results file under ``out_dir`` through ``dronelib.study.results.StudyRun``.

``report`` rewrites the README's tables only from complete inputs: the results folder, one
results file per ``notebooks/NN_*.ipynb``, each one readable and in the contract's shape, and a
README with the markers. Otherwise it names the missing or broken file, exits with status 1
and leaves the README as it is; ``--partial`` reports from the results files that are there
("not run yet" for the others), never from a missing folder or a broken file.

``html`` renders the executed notebooks as pages under ``docs/`` with an index
(``dronelib.study.html``); the reproduction table links each claim's rendered notebook when its
page is there.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
import tempfile
import time
from pathlib import Path

from dronelib.common.io import CorruptFileError, atomic_write, read_json
from dronelib.study.claims import CLAIMS
from dronelib.study.html import export
from dronelib.study.results import PROFILES, VERDICTS
from dronelib.study.schema import SchemaError, check_metrics

REPO_ROOT = Path(__file__).resolve().parents[2]
NOTEBOOK_FILE = re.compile(r"^(\d{2})_\w+\.ipynb$")
RESULTS_FILE = re.compile(r"^\d{2}_\w+\.json$")
TABLE_START = "<!-- reproduction-table:start -->"
TABLE_END = "<!-- reproduction-table:end -->"
# Where headless runs keep Jupyter/IPython/matplotlib state, when the Makefile has not said.
CONFIG_DIRS = {
    "MPLCONFIGDIR": "matplotlib",
    "IPYTHONDIR": "ipython",
    "JUPYTER_CONFIG_DIR": "jupyter",
    "JUPYTER_DATA_DIR": "jupyter-data",
    "JUPYTER_RUNTIME_DIR": "jupyter-runtime",
}


class StudyRunError(RuntimeError):
    """A notebook failed, or did not write the results file the contract asks for."""


# ---------------------------------------------------------------------------------------- run


def find_notebooks(notebooks_dir: Path, only=None) -> list[Path]:
    """``NN_*.ipynb`` in ``notebooks_dir`` by number; ``only`` keeps numbers like "01" or 1."""
    found = {}
    for path in sorted(notebooks_dir.glob("*.ipynb")):
        match = NOTEBOOK_FILE.match(path.name)
        if match:
            found.setdefault(match.group(1), []).append(path)
    duplicated = {number: paths for number, paths in found.items() if len(paths) > 1}
    if duplicated:
        raise StudyRunError(f"two notebooks share a number: {duplicated}")
    if only is None:
        return [found[number][0] for number in sorted(found)]
    wanted = []
    for item in only:
        head = str(item).split("_")[0]
        if not head.isdigit():
            raise StudyRunError(
                f"--only takes notebook numbers such as 01 or 3, got {item!r}; "
                f"the notebooks are {sorted(found)}"
            )
        wanted.append(f"{int(head):02d}")
    missing = [number for number in wanted if number not in found]
    if missing:
        raise StudyRunError(f"no notebook numbered {missing} in {notebooks_dir}")
    return [found[number][0] for number in sorted(set(wanted))]


@contextlib.contextmanager
def kernel_environment(repo_root: Path):
    """Let kernels import the working tree's dronelib and keep their state out of ``$HOME``
    (the state folders under ``build/`` are created first); figures inline, no progress
    widgets."""
    saved = dict(os.environ)
    # The repo under run first, then the tree this runner comes from (they differ in tests).
    paths = [str(repo_root), str(REPO_ROOT), *os.environ.get("PYTHONPATH", "").split(os.pathsep)]
    os.environ["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(path for path in paths if path))
    build = (repo_root / "build").resolve()
    for variable, folder in CONFIG_DIRS.items():
        os.environ.setdefault(variable, str(repo_root / "build" / ".config" / folder))
        where = Path(os.environ[variable]).resolve()
        if where.is_relative_to(build):
            # IPython only creates its folder when the parent exists; else it warns "not a
            # writable location" and falls back to a temp directory.
            where.mkdir(parents=True, exist_ok=True)
    # The executed notebook is what docs/ renders: figures as inline PNG outputs (matplotlib's
    # inline backend; MPLBACKEND=Agg, which make exports, would show none), and no progress
    # widgets, which a page can only show frozen at 0% (papermill's bar shows the run's progress).
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    os.environ["TQDM_DISABLE"] = "1"
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def output_root(profile: str, repo_root: Path) -> Path:
    """Full results go to the repo root (committed); smoke results stay under build/smoke."""
    return repo_root if profile == "full" else repo_root / "build" / "smoke"


def kernel_config():
    """The kernel manager's config for one notebook: IPC sockets, not TCP. The kernel and
    papermill then talk over socket files in Jupyter's runtime folder (this user's, 0700), so
    ipykernel has no plain-TCP traffic to warn about on every notebook; a fresh prefix per
    kernel keeps parallel runs (pytest's workers) apart."""
    import uuid

    from jupyter_core.paths import jupyter_runtime_dir
    from traitlets.config import Config

    runtime = Path(jupyter_runtime_dir())
    if len(str(runtime)) > 70:  # a socket path must stay under the OS's ~107 characters
        runtime = Path(tempfile.gettempdir()) / f"dronelib-{os.getuid()}"
    runtime.mkdir(mode=0o700, parents=True, exist_ok=True)
    prefix = runtime / f"dronelib-kernel-{uuid.uuid4().hex[:12]}"
    return Config({"KernelManager": {"transport": "ipc", "ip": str(prefix)}})


def run_one(notebook: Path, profile: str, out_dir: Path, executed: Path) -> None:
    import papermill  # deferred: `report` and the tests of it need no Jupyter stack

    number = notebook.name[:2]
    # Stale outputs of an earlier run must not pass for this run's.
    for old_figure in (out_dir / "figures").glob(f"{number}_*.png"):
        old_figure.unlink()
    results_file = out_dir / "results" / f"{notebook.stem}.json"
    results_file.unlink(missing_ok=True)
    executed.parent.mkdir(parents=True, exist_ok=True)
    try:
        papermill.execute_notebook(
            str(notebook),
            str(executed),
            # Headless: no widgets (a person who opens the notebook gets them by default).
            parameters={"profile": profile, "out_dir": str(out_dir), "INTERACTIVE": False},
            kernel_name="python3",
            language="python",  # notebooks saved without kernel metadata run too
            cwd=str(notebook.parent),
            progress_bar=True,
            config=kernel_config(),
        )
    except papermill.PapermillExecutionError as error:
        raise StudyRunError(
            f"notebook {notebook.name} failed in cell {error.cell_index} "
            f"(In [{error.exec_count}]) of {executed}: {error.ename}: {error.evalue}"
        ) from error
    if not results_file.is_file():
        raise StudyRunError(
            f"notebook {notebook.name} ran but did not write {results_file} "
            f"(StudyRun's notebook must be {notebook.stem!r}, and write() must be called)"
        )


def run_notebooks(profile: str, only=None, repo_root=None) -> list[dict]:
    """Execute the notebooks in order; a failing notebook stops the run with StudyRunError."""
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {list(PROFILES)}, got {profile!r}")
    repo_root = Path(repo_root or REPO_ROOT).resolve()
    out_dir = output_root(profile, repo_root)
    notebooks = find_notebooks(repo_root / "notebooks", only)
    done = []
    try:
        with kernel_environment(repo_root):
            for notebook in notebooks:
                executed = repo_root / "build" / profile / "notebooks" / notebook.name
                started = time.perf_counter()
                run_one(notebook, profile, out_dir, executed)
                done.append(
                    {
                        "notebook": notebook.stem,
                        "executed": executed,
                        "results": out_dir / "results" / f"{notebook.stem}.json",
                        "wall_s": time.perf_counter() - started,
                    }
                )
    finally:
        print_summary(done, profile, len(notebooks))
    return done


def print_summary(done: list[dict], profile: str, planned: int) -> None:
    print(f"\n{profile} run: {len(done)} of {planned} notebooks done")
    for entry in done:
        print(f"  {entry['notebook']:<32} {entry['wall_s']:9.1f} s")
    print(f"  {'total':<32} {sum(entry['wall_s'] for entry in done):9.1f} s")


# ------------------------------------------------------------------------------------- report


def format_value(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(format_value(item) for item in value) + "]"
    if isinstance(value, dict):
        return ", ".join(f"{key}: {format_value(item)}" for key, item in value.items())
    return str(value)


def table_cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def results_hint(path: Path) -> str:
    """What a person can do about a broken results file ``path``."""
    return (
        "it was left as it is; re-run its notebook (python -m dronelib.study run --profile "
        f"full|smoke --only {Path(path).name[:2]}) or restore the file"
    )


RESULTS_KEYS = ("notebook", "profile", "seeds", "wall_s", "metrics", "claims")


class ReportError(ValueError):
    """The report's inputs are incomplete (a results folder or file, or the README, is
    missing): nothing is written."""


def check_results_dir(results_dir) -> Path:
    """``results_dir`` as a Path; ReportError when there is no such folder (a mistyped
    ``--results-dir`` must not turn into a table of "not run yet")."""
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise ReportError(
            f"results folder {results_dir} does not exist (run the study first, `make all`, "
            "or point --results-dir at the results)"
        )
    return results_dir


def read_results_file(path: Path) -> dict:
    """One notebook's results file, checked against the contract of ``StudyRun.write``: a JSON
    object with its keys, claims that are objects with a known verdict. Raises
    ``CorruptFileError`` naming the file otherwise."""
    hint = results_hint(path)
    data = read_json(path, "results file (JSON object)", hint=hint)

    def bad(reason):
        return CorruptFileError(path, "results file", reason, hint)

    missing = [key for key in RESULTS_KEYS if key not in data]
    if missing:
        raise bad(f"it lacks the key(s) {missing}")
    if not isinstance(data["metrics"], dict):
        raise bad("its metrics are not a JSON object")
    if not isinstance(data["claims"], dict):
        raise bad("its claims are not a JSON object")
    for cid, claim in data["claims"].items():
        if not isinstance(claim, dict):
            raise bad(f"claim {cid} is not a JSON object")
        if claim.get("verdict") not in VERDICTS:
            found = "no verdict" if "verdict" not in claim else f"verdict {claim['verdict']!r}"
            raise bad(f"claim {cid} has {found}; it needs one of {list(VERDICTS)}")
    if RESULTS_FILE.match(path.name) and data["notebook"] != path.stem:
        raise bad(f"it holds the results of {data['notebook']!r}, not of {path.stem!r}")
    try:
        check_metrics(path.stem, data["metrics"])
    except SchemaError as error:
        raise bad(f"its metrics do not fit the schema: {error}") from error
    return data


def load_results(results_dir: Path) -> list[tuple[Path, dict]]:
    """The notebooks' results files (``NN_*.json``); other JSON, e.g. benchmarks, is not one.

    ReportError when the folder does not exist; ``CorruptFileError`` naming the file for one
    that is unreadable or malformed."""
    results_dir = check_results_dir(results_dir)
    files = sorted(path for path in results_dir.glob("*.json") if RESULTS_FILE.match(path.name))
    return [(path, read_results_file(path)) for path in files]


def missing_results(results_dir, notebooks_dir) -> list[Path]:
    """The results files of the notebooks in ``notebooks_dir`` (one ``NN_*.json`` per
    ``NN_*.ipynb``) that ``results_dir`` lacks."""
    results_dir, notebooks_dir = Path(results_dir), Path(notebooks_dir)
    if not notebooks_dir.is_dir():
        raise ReportError(f"notebooks folder {notebooks_dir} does not exist")
    expected = [results_dir / f"{nb.stem}.json" for nb in find_notebooks(notebooks_dir)]
    return [path for path in expected if not path.is_file()]


def claim_row(cid: str, claim: dict | None, source: str) -> str:
    text, figure = CLAIMS[cid]
    paper = f"{text} ({figure})"
    if claim is None:
        cells = [cid, paper, "not run yet", "", "not run yet", ""]
    else:
        extra = format_value(claim.get("paper"))
        if extra and extra not in paper:  # the results file may repeat STUDY.md's text
            paper += f"; paper: {extra}"
        ours = format_value(claim.get("ours"))
        if claim.get("ci95") is not None:
            ours += f" (95% CI {format_value(claim['ci95'])})"
        verdict = claim["verdict"]
        if claim.get("note"):
            verdict += f": {claim['note']}"
        cells = [cid, paper, ours, format_value(claim.get("optimum")), verdict, source]
    row = "| " + " | ".join(table_cell(cell) for cell in cells) + " |"
    earlier = (claim or {}).get("earlier")
    if earlier and earlier.get("verdict") != claim["verdict"]:
        ours = format_value(earlier.get("ours"))
        if earlier.get("ci95") is not None:
            ours += f" (95% CI {format_value(earlier['ci95'])})"
        verdict = earlier["verdict"] + (f": {earlier['note']}" if earlier.get("note") else "")
        cells = ["", f"{earlier['settings']}:", ours, "", verdict, ""]
        row += "\n| " + " | ".join(table_cell(cell) for cell in cells) + " |"
    return row


def render_table(results_dir) -> str:
    """The reproduction table (C1..C12) and the list of results files, as Markdown."""
    results_dir = check_results_dir(results_dir)
    results = load_results(results_dir)
    claims, sources = {}, {}
    for path, data in results:
        for cid, claim in data["claims"].items():
            if cid in claims:
                raise ValueError(f"claim {cid} is in both {sources[cid]} and {path.name}")
            claims[cid] = claim
            sources[cid] = path.name
    unknown = sorted(set(claims) - set(CLAIMS))
    if unknown:
        raise ValueError(f"results carry claims that STUDY.md does not list: {unknown}")
    lines = [
        "| claim | paper | ours (95% CI) | exact optimum | verdict | source |",
        "|---|---|---|---|---|---|",
    ]
    for cid in CLAIMS:
        source = ""
        if cid in claims:
            notebook = Path(sources[cid]).stem
            source = f"`{results_dir.name}/{sources[cid]}` from `notebooks/{notebook}.ipynb`"
            page = results_dir.parent / "docs" / f"{notebook}.html"
            if page.is_file():
                source += f" ([rendered](docs/{page.name}))"
        lines.append(claim_row(cid, claims.get(cid), source))
    files = [
        f"`{results_dir.name}/{path.name}` ({data.get('profile')}, "
        f"{format_value(data.get('wall_s'))} s, seeds {_seed_range(data.get('seeds'))})"
        for path, data in results
    ]
    lines += ["", f"Results files (profile, wall time, seeds): {'; '.join(files) or 'none yet'}."]
    return "\n".join(lines)


def _seed_range(seeds) -> str:
    """``0-9`` for consecutive seeds, else the list as it is."""
    if isinstance(seeds, list) and len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return str(seeds)


BENCH_START, BENCH_END = "<!-- benchmarks:start -->", "<!-- benchmarks:end -->"

#: benchmarks.json key -> (label, unit, format); only the keys present are shown.
BENCHMARK_ROWS = {
    "env_agent_steps_per_s": ("delivery env, best batch size", "agent-steps/s", "{:,.0f}"),
    "sync_vector_env_steps_per_s": ("Gymnasium SyncVectorEnv baseline", "steps/s", "{:,.0f}"),
    "speedup_vs_sync_vector_env": ("speed-up over SyncVectorEnv", "x", "{:,.0f}"),
    "train_env_steps_per_s": ("DQN training, 10x10", "env steps/s", "{:,.0f}"),
    "train_gradient_steps_per_s": ("DQN training, 10x10", "gradient steps/s", "{:,.0f}"),
    "ppo_env_steps_per_s": (
        "PPO training with updates, 10x10 (the drone learner; target 150k)",
        "env steps/s",
        "{:,.0f}",
    ),
    "ga_10_agents_s": ("GA assignment, 10 drones, learned policy", "s", "{:.3g}"),
    "ga_10_agents_fraction_of_optimum": (
        "GA assignment, 10 drones: expected return / exact optimum",
        "fraction",
        "{:.3f}",
    ),
    "hungarian_10_agents_s": (
        "Hungarian on exact values, 10 drones (solve + assign)",
        "s",
        "{:.3g}",
    ),
    "hungarian_value_10_agents_s": (
        "Hungarian on the critic's values, 10 drones",
        "s",
        "{:.3g}",
    ),
    "inference_10_agents_ms": ("joint decision, 10 drones", "ms", "{:.3g}"),
    "inference_1000_agents_ms": ("joint decision, 1000 drones", "ms", "{:.3g}"),
    "inference_10000_agents_ms": (
        "joint decision, 10,000 drones, every core (target 30)",
        "ms",
        "{:.3g}",
    ),
    "inference_10000_agents_1_thread_ms": (
        "joint decision, 10,000 drones, 1 thread",
        "ms",
        "{:.3g}",
    ),
    "hungarian_value_1000_agents_s": (
        "Hungarian on the critic's values, 1000 drones, value matrix included (target 2)",
        "s",
        "{:.3g}",
    ),
    "env_agent_steps_per_s_10000": (
        "delivery env, 10,000 drones, shared cells (goal 20M)",
        "agent-steps/s",
        "{:,.0f}",
    ),
}


BENCH_HINT = "it was left as it is; re-run `make bench` or restore it"


def render_benchmarks(results_dir) -> str:
    """The headline figures of ``benchmarks.json`` as a Markdown table."""
    path = check_results_dir(results_dir) / "benchmarks.json"
    if not path.exists():
        return "No benchmark has been run yet (`make bench`)."
    data = read_json(path, "benchmarks file (JSON object)", hint=BENCH_HINT)
    if not any(key in data for key in BENCHMARK_ROWS):
        # Another file in its place (a notebook's results, say) would give an empty table.
        reason = f"it has none of the benchmark keys ({', '.join(sorted(BENCHMARK_ROWS)[:3])}, ...)"
        raise CorruptFileError(path, "benchmarks file (JSON object)", reason, BENCH_HINT)
    lines = ["| benchmark | figure | unit |", "|---|---|---|"]
    for key, (label, unit, fmt) in BENCHMARK_ROWS.items():
        if isinstance(data.get(key), int | float):
            lines.append(f"| {label} | {fmt.format(data[key])} | {unit} |")
    speedup = data.get("stacked_dqn_speedup")
    if isinstance(speedup, dict):
        for name, value in speedup.items():
            if isinstance(value, int | float):
                label = f"36 rendezvous DQNs in lockstep vs one at a time, hidden {name[1:]}"
                lines.append(f"| {label} | {value:.3g} | x |")
    machine = data.get("machine")
    if machine:
        # The scripts run at different times (bench-stacked is not part of make all): give the
        # date of each that records its own.
        later = [
            f"{name} {part['date']}"
            for name, part in (
                ("the assignment rows", data.get("assignment_timing")),
                ("the PPO row", (data.get("ppo_throughput") or {}).get("setup")),
                ("the scaling rows", data.get("scaling")),
                ("the lockstep DQN rows", data.get("stacked_dqn_setup")),
            )
            if isinstance(part, dict) and part.get("date") and part["date"] != data.get("date")
        ]
        dates = data.get("date", "") + (f" ({', '.join(later)})" if later else "")
        lines += ["", f"Measured on: {format_value(machine)}; {dates}."]
    return "\n".join(lines)


POLICY_START, POLICY_END = "<!-- drone-policy:start -->", "<!-- drone-policy:end -->"


def _metric(path: Path, name: str):
    """Metric ``name`` of the results file ``path``; None when the file is not there."""
    return read_results_file(path)["metrics"].get(name) if path.exists() else None


def _bound_lines(bound: dict, results_dir: Path) -> list[str]:
    """Notebook 05's upper-bound bench (metric ``upper_bound``); the drone policy's own figures
    are the leaderboard's (``render_leaderboard``)."""
    return [
        f"Upper bound (`{results_dir.name}/05_curriculum.json`, metric `upper_bound`: the drone "
        f"policy's network fitted onto the exact optimal moves, `{bound.get('loss')}` on "
        f"`{bound.get('states')}` states, {bound.get('gradient_steps')} gradient steps): ratio "
        f"{format_value(bound.get('ratio_to_optimum'))}, regret per task "
        f"{format_value(bound.get('regret_mean'))}.",
    ]


def _assignment_lines(table: dict, results_dir: Path, labels: dict) -> list[str]:
    counts = list(table)
    lines = [
        "",
        f"Expected return of each assignment method flown by the drone policy, as a fraction "
        f"of the exact optimum (`{results_dir.name}/06_ga.json`, metric `assignment`):",
        "",
        "| method | " + " | ".join(f"{n} drones" for n in counts) + " |",
        "|---|" + "---|" * len(counts),
    ]
    for key, label in labels.items():
        cells = [format_value(table[n].get(key, {}).get("fraction_of_optimum")) for n in counts]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    optimum = [format_value(table[n]["optimum"]["return_mean"]) for n in counts]
    lines.append("| exact optimum (return) | " + " | ".join(optimum) + " |")
    return lines


def _critic_lines(critic: dict, results_dir: Path) -> list[str]:
    c, logits = critic["critic"], critic["logits"]
    return [
        "",
        f"The drone policy's critic (`{results_dir.name}/06_ga.json`, metric `critic`), on "
        f"{critic['n_tasks']} held-out tasks: correlation {format_value(c['corr'])} with the "
        f"policy's exact values (RMSE {format_value(c['rmse'])}); the actor's largest logit: "
        f"{format_value(logits['corr'])} (RMSE {format_value(logits['rmse'])}).",
    ]


def render_policy(results_dir) -> str:
    """Notebook 05's upper-bound bench (``05_curriculum.json``, metric ``upper_bound``), every
    assignment method as a fraction of the exact optimum (``06_ga.json``, ``assignment``) and
    the drone policy's critic (``critic``)."""
    from dronelib.study.assignment import (
        LABELS,  # imported here: the rest of the report needs no torch
    )

    results_dir = check_results_dir(results_dir)
    lines = []
    path = results_dir / "05_curriculum.json"
    try:
        metrics = read_results_file(path)["metrics"] if path.exists() else {}
        if metrics.get("upper_bound"):
            lines += _bound_lines(metrics["upper_bound"], results_dir)
        path = results_dir / "06_ga.json"
        table = _metric(path, "assignment")
        if table:
            lines += _assignment_lines(table, results_dir, LABELS)
        critic = _metric(path, "critic")
        if critic:
            lines += _critic_lines(critic, results_dir)
    except CorruptFileError:
        raise
    except (KeyError, TypeError, AttributeError, ValueError) as error:
        reason = f"its metrics are malformed ({type(error).__name__}: {error})"
        raise CorruptFileError(path, "results file", reason, results_hint(path)) from error
    return "\n".join(lines) if lines else "Notebooks 05 and 06 have not been run yet."


SCALING_START, SCALING_END = "<!-- scaling:start -->", "<!-- scaling:end -->"
SCALING_METHODS = {
    "greedy_nearest": "greedy nearest",
    "hungarian_value": "Hungarian on the critic's values",
    "hungarian_exact": "Hungarian on exact values",
    "ga": "GA (paper)",
    "ga_noise_free": "GA, noise-free fitness",
    "policy_optimal": "best for the policy (the reference)",
}


def _interval(entry: dict) -> str:
    if entry.get("mean") is None:
        return "n/a"
    lo, hi = entry["ci95"]
    return f"{entry['mean']:.3g} ({lo:.3g} to {hi:.3g})"


def render_scaling(results_dir) -> str:
    """Notebook 07's fleet-size table (decision time and quality by method) and its
    continuous-operation table (``07_scaling.json``, metrics ``fleet_size`` and
    ``continuous_operation``)."""
    path = check_results_dir(results_dir) / "07_scaling.json"
    if not path.exists():
        return "Notebook 07 has not been run yet."
    try:
        metrics = read_results_file(path)["metrics"]
        fleet, continuous = metrics["fleet_size"], metrics["continuous_operation"]
        methods = [m for m in SCALING_METHODS if any(r["method"] == m for r in fleet)]
        sizes = sorted({int(r["n_agents"]) for r in fleet})
        cells = {(int(r["n_agents"]), r["method"]): r for r in fleet}
        lines = [
            f"Assignment against fleet size (`{path.name}`, metric `fleet_size`): mean decision "
            "time, then the expected return as a fraction of the best assignment for the same "
            f"policy, over {metrics.get('fleet_seeds', '?')} random fleets each (- : not run at "
            "that size).",
            "",
            "| drones | " + " | ".join(SCALING_METHODS[m] for m in methods) + " |",
            "|---|" + "---|" * len(methods),
        ]
        for n in sizes:
            row = []
            for m in methods:
                r = cells.get((n, m))
                if r is None:
                    row.append("-")
                    continue
                text = f"{r['seconds'][0]:.3g} s"
                if r.get("fraction") and r["fraction"][0] is not None:
                    text += f" / {r['fraction'][0]:.3f}"
                row.append(text)
            lines.append(f"| {n:,} | " + " | ".join(row) + " |")
        rates = sorted({float(r["rate"]) for r in continuous})
        steps = sorted({int(r.get("steps", 0)) for r in continuous})
        lines += [
            "",
            "Continuous operation (metric `continuous_operation`, runs of "
            f"{', '.join(map(str, steps))} steps): deliveries per 100 steps (95% interval), as "
            "a fraction of the fluid upper bound, drones lost to fuel (of "
            f"{metrics.get('dispatch_drones', '?')}), and the share of drone-steps a drone with "
            "fuel sat idle, mean over episodes.",
            "",
            "| dispatcher | " + " | ".join(f"{r:g} packets per step" for r in rates) + " |",
            "|---|" + "---|" * len(rates),
        ]
        cells = {(r["dispatcher"], float(r["rate"])): r for r in continuous}
        for name in dict.fromkeys(r["dispatcher"] for r in continuous):
            row = []
            for rate in rates:
                r = cells.get((name, rate))
                if r is None:
                    row.append("-")
                    continue
                frac = (r.get("upper_bound_fraction") or {}).get("mean")
                idle = (r.get("idle_share") or {}).get("mean")
                text = _interval(r["deliveries_per_100"])
                text += "" if frac is None else f", {frac:.0%} of bound"
                text += f", lost {r['lost']['mean']:.3g}"
                row.append(text if idle is None else f"{text}, idle {idle:.0%}")
            lines.append(f"| {name} | " + " | ".join(row) + " |")
        lines += _frontier_lines(metrics.get("stranded_frontier"))
    except CorruptFileError:
        raise
    except (KeyError, TypeError, AttributeError, ValueError, IndexError) as error:
        reason = f"its metrics are malformed ({type(error).__name__}: {error})"
        raise CorruptFileError(path, "results file", reason, results_hint(path)) from error
    return "\n".join(lines)


def _frontier_lines(frontier) -> list[str]:
    """The stranded-cost frontier's table (metric ``stranded_frontier``; none in files written
    before it): per cost and rate, the second half's deliveries per 100 steps and the drones
    lost, and per cost the share of tasks the dispatcher takes from a station (where
    recorded)."""
    if not frontier:
        return []
    rates = sorted({float(r["rate"]) for r in frontier})
    costs = sorted({float(r["stranded"]) for r in frontier}, reverse=True)
    cells = {(float(r["stranded"]), float(r["rate"])): r for r in frontier}
    shares = {
        float(r["stranded"]): r["acceptance_share"] for r in frontier if "acceptance_share" in r
    }
    lines = [
        "",
        "The fuel-aware dispatcher at each stranded cost (metric `stranded_frontier`, the same "
        "arrivals): deliveries per 100 steps over the second half of the run, and drones lost "
        "to fuel by the end; and the share of the map's tasks the dispatcher takes from a "
        "drone waiting full on a station, the rest refused as not worth their risk at that cost.",
        "",
        "| stranded cost | tasks taken | "
        + " | ".join(f"{r:g} packets per step" for r in rates)
        + " |",
        "|---|---|" + "---|" * len(rates),
    ]
    for cost in costs:
        row = []
        for rate in rates:
            r = cells.get((cost, rate))
            row.append(
                "-"
                if r is None
                else f"{r['sustained_per_100']['mean']:.3g}, lost {r['lost']['mean']:.3g}"
            )
        share = shares.get(cost)
        taken = "-" if share is None else f"{share:.0%}"
        lines.append(f"| {cost:g} | {taken} | " + " | ".join(row) + " |")
    return lines


LEADERBOARD_START, LEADERBOARD_END = "<!-- leaderboard:start -->", "<!-- leaderboard:end -->"


def _steps(value) -> str:
    if value is None:
        return "-"
    return f"{value / 1e6:.3g}M" if value >= 100_000 else f"{value:,}"


OPTIMUM = "exact optimum"
"""The leaderboard's reference row that the README table leaves out (its ratio is 1)."""


def render_leaderboard(results_dir) -> str:
    """Notebook 08's leaderboard (``08_benchmark.json``, metric ``leaderboard``): one line per
    learner, its exact ratio to the optimum on each suite (95% interval over seeds), then its
    env steps and training wall time on each."""
    path = check_results_dir(results_dir) / "08_benchmark.json"
    if not path.exists():
        return "Notebook 08 has not been run yet."
    try:
        rows = read_results_file(path)["metrics"]["leaderboard"]
        suites = list(dict.fromkeys(r["suite"] for r in rows))
        cells = {(r["learner"], r["suite"]): r for r in rows}
        tasks = ", ".join(
            f"{s} {next(r['n_tasks'] for r in rows if r['suite'] == s)}" for s in suites
        )
        lines = [
            f"Exact value / exact optimum on each suite (`{path.name}`, metric `leaderboard`; "
            f"tasks: {tasks}), 95% interval over seeds; then env steps and training wall time "
            "(s) on each suite (- : none). The optimum is 1 by definition.",
            "",
            "| learner | " + " | ".join(f"`{s}`" for s in suites) + " | env steps | train s |",
            "|---|" + "---|" * (len(suites) + 2),
        ]
        for learner in dict.fromkeys(r["learner"] for r in rows if r["learner"] != OPTIMUM):
            here = [cells.get((learner, s)) for s in suites]
            ratio = [
                "-"
                if r is None
                else f"{r['ratio_to_optimum']:.3f}"
                + (
                    f" [{r['ratio_ci95'][0]:.3f}, {r['ratio_ci95'][1]:.3f}]"
                    if r["seeds"] > 1
                    else ""
                )
                for r in here
            ]
            steps = " / ".join("-" if r is None else _steps(r["env_steps"]) for r in here)
            walls = " / ".join(
                "-" if r is None or r["train_wall_s"] is None else f"{r['train_wall_s']:.0f}"
                for r in here
            )
            lines.append(f"| {learner} | " + " | ".join(ratio) + f" | {steps} | {walls} |")
    except CorruptFileError:
        raise
    except (KeyError, TypeError, AttributeError, ValueError, IndexError, StopIteration) as error:
        reason = f"its metrics are malformed ({type(error).__name__}: {error})"
        raise CorruptFileError(path, "results file", reason, results_hint(path)) from error
    return "\n".join(lines)


README_HINT = "it was left as it is; restore it (e.g. from git) and run the report again"


def _replace_between(text: str, start_marker: str, end_marker: str, body: str, where) -> str:
    start, end = text.find(start_marker), text.find(end_marker)
    if start < 0 or end < start:
        raise CorruptFileError(
            where, "README", f"it needs the lines {start_marker} and then {end_marker}", README_HINT
        )
    return f"{text[: start + len(start_marker)]}\n{body}\n{text[end:]}"


def read_readme(readme_path) -> str:
    """The README's text; ReportError when it is missing, CorruptFileError when it is not
    UTF-8 text."""
    readme_path = Path(readme_path)
    if not readme_path.is_file():
        raise ReportError(
            f"README {readme_path} does not exist; the report rewrites the tables between the "
            "markers of an existing README and writes no new one"
        )
    try:
        return readme_path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as error:
        reason = f"it is not UTF-8 text ({error})"
        raise CorruptFileError(readme_path, "README", reason, README_HINT) from error


def update_readme(readme_path, results_dir, partial: bool = False, notebooks_dir=None) -> list:
    """Replace the text between the README's reproduction-table markers with a fresh table,
    and between the benchmark and drone-policy markers (when present) with their figures.

    Only complete inputs make a report: the results folder must exist, hold one results file
    for each notebook in ``notebooks_dir`` (the repo's ``notebooks/`` by default) and every
    file must read; otherwise ReportError (missing) or ``CorruptFileError`` (unreadable or
    malformed), naming the file, and the README is not touched. ``partial=True`` allows
    missing results files (their rows say "not run yet"), never a missing folder or a broken
    file. Everything is rendered before the README is written (atomically, and only when its
    text changes). Returns the results files that were missing (``partial`` only).
    """
    readme_path, results_dir = Path(readme_path), check_results_dir(results_dir)
    notebooks_dir = Path(notebooks_dir) if notebooks_dir is not None else REPO_ROOT / "notebooks"
    missing = missing_results(results_dir, notebooks_dir)
    if missing and not partial:
        names = ", ".join(str(path) for path in missing)
        raise ReportError(
            f"missing results file(s) {names}: their notebooks have not been run (run them, "
            'or pass --partial to report what is there, with "not run yet" for the rest)'
        )
    before = read_readme(readme_path)
    text = _replace_between(before, TABLE_START, TABLE_END, render_table(results_dir), readme_path)
    if BENCH_START in text:
        body = render_benchmarks(results_dir)
        text = _replace_between(text, BENCH_START, BENCH_END, body, readme_path)
    if POLICY_START in text:
        body = render_policy(results_dir)
        text = _replace_between(text, POLICY_START, POLICY_END, body, readme_path)
    if SCALING_START in text:
        body = render_scaling(results_dir)
        text = _replace_between(text, SCALING_START, SCALING_END, body, readme_path)
    if LEADERBOARD_START in text:
        body = render_leaderboard(results_dir)
        text = _replace_between(text, LEADERBOARD_START, LEADERBOARD_END, body, readme_path)
    if text != before:
        atomic_write(readme_path, lambda handle: handle.write(text))
    return missing


# ---------------------------------------------------------------------------------------- CLI


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dronelib.study",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="execute the notebooks with papermill")
    run.add_argument("--profile", required=True, choices=PROFILES)
    run.add_argument("--only", nargs="+", metavar="NN", help="notebook numbers, e.g. 01 03")
    report = commands.add_parser("report", help="rebuild README.md's reproduction table")
    report.add_argument("--results-dir", type=Path, default=REPO_ROOT / "results")
    report.add_argument("--readme", type=Path, default=REPO_ROOT / "README.md")
    report.add_argument(
        "--notebooks-dir",
        type=Path,
        default=REPO_ROOT / "notebooks",
        help="the notebooks whose results files the report needs (one NN_*.json per NN_*.ipynb)",
    )
    report.add_argument(
        "--partial",
        action="store_true",
        help='report from the results files that are there ("not run yet" for the others)',
    )
    pages = commands.add_parser("html", help="render the executed notebooks into docs/")
    pages.add_argument(
        "--executed",
        type=Path,
        default=REPO_ROOT / "build" / "full" / "notebooks",
        help="the executed notebooks (make all's full run writes them here)",
    )
    pages.add_argument("--docs", type=Path, default=REPO_ROOT / "docs")
    pages.add_argument("--notebooks-dir", type=Path, default=REPO_ROOT / "notebooks")
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            run_notebooks(args.profile, only=args.only)
        elif args.command == "html":
            written = export(args.executed, args.docs, args.notebooks_dir)
            for path in written:
                print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
        else:
            before = args.readme.read_bytes() if args.readme.is_file() else None
            missing = update_readme(
                args.readme,
                args.results_dir,
                partial=args.partial,
                notebooks_dir=args.notebooks_dir,
            )
            same = args.readme.read_bytes() == before
            print(f"{'checked' if same else 'updated'} the README's tables in {args.readme}")
            if same:
                print("  (no change: they already show these results)")
            for path in missing:
                print(f"partial report: {path} is missing, its rows say 'not run yet'")
    except (StudyRunError, ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        if args.command == "report" and args.readme.is_file():
            print(f"error: {args.readme} was not changed", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
