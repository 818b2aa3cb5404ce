"""Observation encoders: the paper's raw state vector (eq. 16) and a one-hot encoding.

Both take the (..., 7) int state of ``DeliveryEnv.state()`` (x, y, f, px, py, dx, dy with -1
sentinels), so a replay buffer can store the compact state and encode a sampled batch later.
"""

from __future__ import annotations

import numpy as np


def raw_observation(state: np.ndarray) -> np.ndarray:
    """The eq. 16 vector as float32, unchanged (sentinels stay -1)."""
    return np.asarray(state, dtype=np.float32)


def onehot_sizes(width: int, height: int, f_max: int) -> np.ndarray:
    """Block sizes of the one-hot code: x, y, f, px, py, dx, dy (+1 slot for each sentinel)."""
    return np.array([width, height, f_max + 1, width + 1, height + 1, width + 1, height + 1])


def onehot_size(width: int, height: int, f_max: int) -> int:
    """Length of one drone's one-hot code."""
    return int(onehot_sizes(width, height, f_max).sum())


def onehot_observation(state: np.ndarray, width: int, height: int, f_max: int) -> np.ndarray:
    """(..., D) float32: each of the 7 fields one-hot in its own block.

    A sentinel -1 (picked / delivered) lights the extra last slot of its block.
    """
    state = np.asarray(state)
    sizes = onehot_sizes(width, height, f_max)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    # -1 maps to the block's last slot: value % size does exactly that.
    slots = offsets + np.mod(state, sizes)
    lead = state.shape[:-1]
    out = np.zeros((int(np.prod(lead, dtype=np.int64)), int(sizes.sum())), np.float32)
    rows = np.arange(out.shape[0])[:, None]
    out[rows, slots.reshape(-1, 7)] = 1.0
    return out.reshape(*lead, -1)


def encode(state: np.ndarray, kind: str, width: int, height: int, f_max: int) -> np.ndarray:
    """Encode a state batch with ``kind`` in {"raw", "onehot"}."""
    if kind == "raw":
        return raw_observation(state)
    if kind == "onehot":
        return onehot_observation(state, width, height, f_max)
    raise ValueError(f"observation kind must be 'raw' or 'onehot', got {kind!r}")
