"""Actions and the slippery move model shared by every environment (STUDY.md, "Moves").

A move goes the intended way with probability ``p_act`` and to each of the two perpendicular
directions with ``(1 - p_act) / 2``. Do-nothing always stays. Coordinates are ``(x, y)`` with
``x`` the column and ``y`` the row, row 0 at the top, so "up" is ``y - 1``.
"""

from __future__ import annotations

import numpy as np

NOOP, UP, DOWN, LEFT, RIGHT = range(5)
N_ACTIONS = 5
ACTION_NAMES = ("noop", "up", "down", "left", "right")

#: (dx, dy) of each action.
DELTAS = np.array([[0, 0], [0, -1], [0, 1], [-1, 0], [1, 0]], dtype=np.int64)

#: OUTCOMES[a] = the three actual moves for intended action a: intended, first and second drift.
OUTCOMES = np.array(
    [
        [NOOP, NOOP, NOOP],
        [UP, LEFT, RIGHT],
        [DOWN, LEFT, RIGHT],
        [LEFT, UP, DOWN],
        [RIGHT, UP, DOWN],
    ],
    dtype=np.int64,
)


def check_p_act(p_act: float) -> float:
    """Return ``p_act`` as a float, or raise a ValueError naming the field and its range."""
    if isinstance(p_act, bool | str | bytes):
        raise ValueError(f"p_act must be a number in [0, 1], got {p_act!r}")
    try:
        value = float(p_act)
    except (TypeError, ValueError):
        raise ValueError(f"p_act must be a number in [0, 1], got {p_act!r}") from None
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"p_act must be in [0, 1], got {p_act!r}")
    return value


def outcome_probs(p_act: float) -> np.ndarray:
    """(5, 3) probabilities of OUTCOMES: ``[1, 0, 0]`` for do-nothing, ``[p, q, q]`` for moves."""
    p = check_p_act(p_act)
    q = (1.0 - p) / 2.0
    probs = np.tile(np.array([p, q, q]), (N_ACTIONS, 1))
    probs[NOOP] = [1.0, 0.0, 0.0]
    return probs


def realized_action(actions: np.ndarray, draws: np.ndarray, p_act: float) -> np.ndarray:
    """The move actually made for intended ``actions`` given uniform ``draws`` in [0, 1).

    ``draws < p_act`` keeps the intended move, the next ``(1 - p_act) / 2`` takes the first
    drift, the rest the second. Shapes broadcast; the result is an int64 array of actions.
    """
    q = (1.0 - p_act) / 2.0
    slot = (draws >= p_act).astype(np.int64) + (draws >= p_act + q)
    return OUTCOMES[actions, slot]
