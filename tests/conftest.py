"""Shared test set-up."""

from __future__ import annotations

import pytest
import torch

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
