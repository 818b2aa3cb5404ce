"""Boundary checks shared by configs: each raises a ValueError that names the field."""

from __future__ import annotations

import numpy as np


def check_int(name: str, value, low: int) -> int:
    """``value`` as an int >= ``low`` (bools are refused)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def check_gamma(value, name: str = "gamma") -> float:
    """A discount factor in (0, 1]."""
    try:
        gamma = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in (0, 1], got {value!r}") from None
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"{name} must be in (0, 1], got {value!r}")
    return gamma


def check_bool(name: str, value) -> bool:
    """``value`` as a bool: True or False only (papermill passes ``-p NAME no`` as the string
    "no", which Python would count as true)."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    raise ValueError(f"{name} must be True or False, got {value!r}")


def check_indices(indices, capacity: int, name: str = "indices") -> np.ndarray:
    """``indices`` as a flat int64 array, or a ValueError naming ``name`` if any is invalid."""
    arr = np.asarray(indices)
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{name} must be integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64, copy=False).ravel()
    if arr.min() < 0 or arr.max() >= capacity:
        raise ValueError(
            f"{name} must be in [0, {capacity}), got values in [{arr.min()}, {arr.max()}]"
        )
    return arr
