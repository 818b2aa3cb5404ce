"""Shared test set-up."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    """Torch on one thread: pytest runs on 2 workers (and Dask's in-process worker shares our
    torch), so one thread beats two contended cores, and runs stay deterministic."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
