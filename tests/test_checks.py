"""The boundary checks of configs: each error names the field and what it allows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dronelib.common.checks import check_float, check_int, check_tuple, check_type


def test_check_float():
    assert check_float("p", 1, 0.0, 1.0) == 1.0 and isinstance(check_float("p", 1, 0, 1), float)
    assert check_float("p", np.float32(0.5), 0.0, 1.0) == 0.5
    assert check_float("t", 7.0, 0.0, math.inf) == 7.0
    for value in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"p must be in \[0.0, 1.0\], got"):
            check_float("p", value, 0.0, 1.0)
    for value in ("0.5", True, None):
        with pytest.raises(ValueError, match=r"p must be a number in \[0.0, 1.0\], got"):
            check_float("p", value, 0.0, 1.0)


def test_check_type():
    assert check_type("name", "x", str) == "x"
    with pytest.raises(ValueError, match="name must be a str, got int"):
        check_type("name", 3, str)


def test_check_tuple():
    assert check_tuple("steps", [1, np.int64(2)], 2, check_int, 1) == (1, 2)
    with pytest.raises(ValueError, match=r"steps must have 2 entries, got 1: \(1,\)"):
        check_tuple("steps", (1,), 2, check_int, 1)
    with pytest.raises(ValueError, match=r"steps\[1\] must be an integer >= 1, got 0"):
        check_tuple("steps", (1, 0), 2, check_int, 1)
    with pytest.raises(ValueError, match="steps must be a sequence of 2 entries, got 5"):
        check_tuple("steps", 5, 2, check_int, 1)
    with pytest.raises(ValueError, match=r"eps\[0\] must be in \[0.0, 1.0\]"):
        check_tuple("eps", (2.0, 0.1), 2, check_float, 0.0, 1.0)
