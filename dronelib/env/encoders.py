"""Observation encoders: the paper's raw state vector (eq. 16), a one-hot encoding, and the
one-hot encoding plus the drone's offsets to its packet and its delivery point ("relative").

Both take the (..., 7) int state of ``DeliveryEnv.state()`` (x, y, f, px, py, dx, dy with -1
sentinels), so a replay buffer can store the compact state and encode a sampled batch later.
"""

from __future__ import annotations

import numpy as np

from dronelib.common.checks import check_choice


def drone_states(width: int, cell, fuel, packet, dest, carrying) -> np.ndarray:
    """(N, 7) int64 eq. 16 states of single drones from flat cells (``y * width + x``): at
    ``cell`` with ``fuel``, to carry ``packet`` to ``dest``; ``carrying`` (bool) writes the
    picked sentinel ``-1`` for the packet. Arguments broadcast to one length."""
    cell, fuel, packet, dest, carrying = np.broadcast_arrays(cell, fuel, packet, dest, carrying)
    y, x = np.divmod(cell, width)
    py, px = np.divmod(packet, width)
    dy, dx = np.divmod(dest, width)
    px, py = np.where(carrying, -1, px), np.where(carrying, -1, py)
    return np.stack([x, y, fuel, px, py, dx, dy], axis=-1).astype(np.int64)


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
    return _scatter(
        hot_slots(state, "onehot", width, height, f_max), obs_size("onehot", width, height, f_max)
    )


def relative_observation(state: np.ndarray, width: int, height: int, f_max: int) -> np.ndarray:
    """(..., D) float32: the one-hot code, then the offsets (packet - drone) and
    (delivery point - drone) in x and y, each one-hot over ``2 * size - 1`` values plus a
    sentinel slot (packet picked / packet delivered).

    Why: "the packet is to the right" is one feature here, the same at every cell, whereas the
    plain one-hot code makes the network discover it for every pair of cells on its own.
    """
    return _scatter(
        hot_slots(state, "relative", width, height, f_max),
        obs_size("relative", width, height, f_max),
    )


def hot_slots(state: np.ndarray, kind: str, width: int, height: int, f_max: int) -> np.ndarray:
    """(..., m) int64: the slots that are 1 in the ``kind`` code of ``state`` (every other slot
    is 0), m = 7 for "onehot" and 11 for "relative" (one per block, in block order).

    The sparse form of ``encode``: a first linear layer applied to the code is the sum of m
    weight columns (``QNetwork.forward_slots``), which is much cheaper than the dense product
    for big batches.
    """
    check_choice("kind", kind, SPARSE_KINDS)
    state = np.asarray(state)
    sizes = onehot_sizes(width, height, f_max)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    # -1 maps to the block's last slot: value % size does exactly that.
    slots = offsets + np.mod(state, sizes)
    if kind == "onehot":
        return slots.astype(np.int64)
    x, y = state[..., 0], state[..., 1]
    blocks, start = [slots], int(sizes.sum())
    for tx, ty in ((state[..., 3], state[..., 4]), (state[..., 5], state[..., 6])):
        for target, own, size in ((tx, x, width), (ty, y, height)):
            span = 2 * size - 1
            blocks.append((start + np.where(target < 0, span, target - own + size - 1))[..., None])
            start += span + 1
    return np.concatenate(blocks, axis=-1).astype(np.int64)


def decode(obs, kind: str, width: int, height: int, f_max: int) -> np.ndarray:
    """(..., 7) int64 eq. 16 states of (..., D) observations of encoding ``kind``: the inverse
    of ``encode`` (a sparse code is read from its first seven blocks, whose hot slot is each
    field; a block's last slot is the -1 sentinel)."""
    check_obs(kind)
    obs = np.asarray(obs)
    if kind == "raw":
        return np.rint(obs).astype(np.int64)
    sizes = onehot_sizes(width, height, f_max)
    bounds = np.concatenate([[0], np.cumsum(sizes)])
    fields = [obs[..., a:b].argmax(axis=-1) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    state = np.stack(fields, axis=-1).astype(np.int64)
    return np.where(state == sizes - 1, np.where(np.arange(7) >= 3, -1, state), state)


def _scatter(slots: np.ndarray, size: int) -> np.ndarray:
    lead = slots.shape[:-1]
    out = np.zeros((int(np.prod(lead, dtype=np.int64)), size), np.float32)
    rows = np.arange(out.shape[0])[:, None]
    out[rows, slots.reshape(out.shape[0], -1)] = 1.0
    return out.reshape(*lead, size)


OBS_KINDS = ("onehot", "raw", "relative")
"""The observation encodings every learner and policy accepts."""

SPARSE_KINDS = ("onehot", "relative")
"""The encodings that are all 0 but one slot per block (``hot_slots`` gives those slots)."""


def check_obs(kind: str) -> str:
    """``kind`` if it is one of ``OBS_KINDS``, else a ValueError naming them."""
    return check_choice("obs", kind, OBS_KINDS)


def obs_size(kind: str, width: int, height: int, f_max: int) -> int:
    """Length of one drone's observation under encoding ``kind``."""
    check_obs(kind)
    if kind == "raw":
        return 7
    size = onehot_size(width, height, f_max)
    return size if kind == "onehot" else size + 2 * (2 * width) + 2 * (2 * height)


def encode(state: np.ndarray, kind: str, width: int, height: int, f_max: int) -> np.ndarray:
    """Encode a state batch with ``kind`` in ``OBS_KINDS``."""
    check_obs(kind)
    if kind == "raw":
        return raw_observation(state)
    if kind == "onehot":
        return onehot_observation(state, width, height, f_max)
    return relative_observation(state, width, height, f_max)
