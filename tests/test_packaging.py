"""The package as a researcher installs it (opt-in: ``make test-packaging``): the wheel builds
from the source tree, installs into a clean venv with its dependencies from the index, and its
benchmark CLI scores a saved policy from outside the source tree, with the suites' references
read from the installed package data."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dronelib.benchmark import suite
from dronelib.env.encoders import obs_size
from dronelib.learn.dqn import DQNConfig, QNetwork
from dronelib.learn.policy import save_q_network

ROOT = Path(__file__).resolve().parents[1]


def run(cmd, cwd) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, f"{cmd}:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
    return done


@pytest.mark.packaging
def test_the_wheel_installs_into_a_clean_venv_and_scores_a_policy(tmp_path):
    dist = tmp_path / "dist"
    run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-w", str(dist)], tmp_path)
    (wheel,) = dist.glob("dronelib-*.whl")
    run([sys.executable, "-m", "venv", str(tmp_path / "venv")], tmp_path)
    python = tmp_path / "venv" / "bin" / "python"
    run([str(python), "-m", "pip", "install", "-q", str(wheel)], tmp_path)
    cfg = suite("delivery-5x5-v1").config
    g = cfg.grid
    torch.manual_seed(0)
    net = QNetwork(obs_size("relative", g.width, g.height, cfg.f_max), 5, (16,))
    model = tmp_path / "net.pt"
    save_q_network(model, net, cfg, DQNConfig(hidden=(16,)), "relative")
    out = tmp_path / "report.json"
    cmd = [str(python), "-m", "dronelib.benchmark", "score", "--suite", "delivery-5x5-v1"]
    done = run([*cmd, "--policy", str(model), "--out", str(out)], tmp_path)
    assert "of the optimum" in done.stdout
    report = json.loads(out.read_text())
    installed = run([str(python), "-c", "import dronelib; print(dronelib.__file__)"], tmp_path)
    assert str(ROOT) not in installed.stdout  # the installed copy, not the source tree
    assert report["suite"] == "delivery-5x5-v1" and report["n_tasks"] == 1000
