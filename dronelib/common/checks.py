"""Boundary checks shared by configs: each raises a ValueError that names the field."""

from __future__ import annotations

import numpy as np


def check_int(name: str, value, low: int) -> int:
    """``value`` as an int >= ``low`` (bools are refused)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def check_hidden(name: str, value) -> tuple[int, ...]:
    """``value`` as a tuple of layer widths, each an int >= 1."""
    if isinstance(value, str) or not hasattr(value, "__iter__"):
        raise ValueError(f"{name} must be a tuple of layer widths >= 1, got {value!r}")
    return tuple(check_int(f"{name}[{i}]", h, 1) for i, h in enumerate(value))


def check_gamma(value, name: str = "gamma") -> float:
    """A discount factor in (0, 1]."""
    if isinstance(value, bool | str | bytes):
        raise ValueError(f"{name} must be a number in (0, 1], got {value!r}")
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


def check_float(name: str, value, low: float, high: float) -> float:
    """``value`` as a float in ``[low, high]`` (bools are refused)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number in [{low}, {high}], got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], got {value!r}")
    return float(value)


def check_type(name: str, value, kind: type):
    """``value`` itself when it is an instance of ``kind``."""
    if not isinstance(value, kind):
        raise ValueError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")
    return value


def check_tuple(name: str, values, length: int, check, *bounds) -> tuple:
    """``values`` as a tuple of ``length`` entries, each passed through ``check(name[i], value,
    *bounds)`` (e.g. ``check_int`` with its ``low``)."""
    try:
        values = tuple(values)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of {length} entries, got {values!r}") from None
    if len(values) != length:
        raise ValueError(f"{name} must have {length} entries, got {len(values)}: {values!r}")
    return tuple(check(f"{name}[{i}]", value, *bounds) for i, value in enumerate(values))


def check_positive(name: str, value) -> float:
    """``value`` as a finite float > 0 (bools are refused)."""
    value = check_float(name, value, 0.0, float("inf"))
    if value <= 0 or value == float("inf"):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def check_finite(name: str, value) -> float:
    """``value`` as a finite float (bools are refused)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if not np.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def check_choice(name: str, value, choices):
    """``value`` if it is one of ``choices``, else a ValueError listing them."""
    try:
        if value in choices:
            return value
    except TypeError:  # unhashable or uncomparable values are simply not among the choices
        pass
    raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
