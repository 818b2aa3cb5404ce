"""Shared test set-up."""

from __future__ import annotations

import os

# Before torch loads, here and in every process the tests start (xdist's workers, the notebooks'
# kernels and their pools): pytest runs 2 workers on the study's 2 cores, and a second thread
# per process only spins against the other worker. A module-scoped fixture runs before the
# function-scoped one below, so this default is what it gets.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import obs_size
from dronelib.learn.dqn import QNetwork


@pytest.fixture(autouse=True)
def one_thread():
    """Torch on one thread: pytest runs on 2 workers (and Dask's in-process worker shares our
    torch), so one thread beats two contended cores, and runs stay deterministic."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def net():
    """An untrained single-drone network on 10x10 (relative observation, hidden 16, seed 0):
    the drone network of the assignment and scaling tests."""
    torch.manual_seed(0)
    base = DeliveryConfig("delivery_10x10")
    g = base.grid
    return QNetwork(obs_size("relative", g.width, g.height, base.f_max), 5, (16,)).eval()
