"""All-goals relabeling of single-drone delivery transitions (an optional DQN data source).

A drone's move (where it lands, how much fuel it has, whether it refuels) does not depend on its
task (which packet, which delivery point): only the pick-up and delivery rewards, the phase and
the end of the episode do, and those follow from the known reward function (eq. 19). So one
real transition ``(s, a, s')`` is also a valid transition for any other task, once the task
parts of ``s`` and ``s'``, the reward and ``terminated`` are recomputed. Relabeling a fraction
of every sampled batch with random tasks lets one flight teach the network about many tasks
(Kaelbling's all-goals updating; hindsight relabeling, HER, is the special case that picks the
cells actually reached).

The relabeled task keeps the transition's phase: a drone still looking for its packet gets a
new packet and delivery point (distinct free cells, neither its current cell), a drone carrying
its packet gets a new delivery point (not its current cell). Only one-step transitions of one
drone that was active (not delivered, fuel left) can be relabeled; those are the only ones a
single-drone ``DeliveryTask`` stores.
"""

from __future__ import annotations

import numpy as np

from dronelib.env.delivery import DeliveryConfig
from dronelib.env.moves import N_ACTIONS


def _draw_free(rng, free: np.ndarray, avoid: list[np.ndarray]) -> np.ndarray:
    """(K, 2) free cells drawn uniformly, each different from the cells of ``avoid`` in its row."""
    k = avoid[0].shape[0]
    out = free[rng.integers(len(free), size=k)]
    bad = np.zeros(k, bool)
    for cells in avoid:
        bad |= (out == cells).all(axis=1)
    while bad.any():  # rejection: at most 2 cells of >= 3 free ones are excluded
        out[bad] = free[rng.integers(len(free), size=int(bad.sum()))]
        bad[:] = False
        for cells in avoid:
            bad |= (out == cells).all(axis=1)
    return out


def relabel(
    state: np.ndarray,
    next_state: np.ndarray,
    reward: np.ndarray,
    config: DeliveryConfig,
    rng: np.random.Generator,
    rows: np.ndarray | None = None,
) -> dict:
    """Give the transitions ``rows`` (default all) of a batch random new tasks.

    ``state``, ``next_state``: (K, 7) int eq. 16 states of one drone before and after a move;
    ``reward``: (K,) the move's reward. Returns new arrays ``state``, ``next_state``,
    ``reward``, ``terminated`` (K,) and ``next_mask`` (K, 5) for every row (the rows not
    relabeled keep their task; their ``terminated`` and ``next_mask`` are recomputed the same
    way, which is what the env gave them).
    """
    state, next_state = np.array(state, np.int64), np.array(next_state, np.int64)
    reward = np.array(reward, np.float64)
    if state.ndim != 2 or state.shape[1] != 7 or next_state.shape != state.shape:
        raise ValueError(
            f"state and next_state must be (K, 7), got {state.shape}, {next_state.shape}"
        )
    if (state[:, 5] < 0).any() or (state[:, 2] <= 0).any():
        raise ValueError("only transitions of an active drone (fuel left, not delivered) relabel")
    carrying = state[:, 3] < 0
    picked_now = ~carrying & (next_state[:, 3] < 0)
    delivered_now = carrying & (next_state[:, 5] < 0)
    # The task-free part of the reward: the move cost and the refuel bonus.
    base = reward - config.r_pick * picked_now - config.r_deliver * delivered_now
    if rows is None:
        rows = np.arange(len(state))
    rows = np.asarray(rows)
    if rows.dtype == bool:
        rows = np.flatnonzero(rows)
    if rows.size:
        free = config.grid.free_cells
        here = state[rows, 0:2]
        hold = carrying[rows]
        packet = _draw_free(rng, free, [here])
        # A carried packet's delivery point is not underfoot (it would have been delivered);
        # a waiting drone may stand on its delivery point, but not on its packet.
        dest = _draw_free(rng, free, [np.where(hold[:, None], here, packet)])
        state[rows, 3:5] = np.where(hold[:, None], -1, packet)
        state[rows, 5:7] = dest
        landed = next_state[rows, 0:2]
        pick = ~hold & (landed == packet).all(axis=1)
        deliver = hold & (landed == dest).all(axis=1)
        next_state[rows, 3:5] = np.where((hold | pick)[:, None], -1, packet)
        next_state[rows, 5:7] = np.where(deliver[:, None], -1, dest)
        picked_now[rows], delivered_now[rows] = pick, deliver
    delivered = next_state[:, 5] < 0
    active = ~delivered & (next_state[:, 2] > 0)
    next_mask = np.empty((len(state), N_ACTIONS), bool)
    next_mask[:, 0] = ~active
    next_mask[:, 1:] = active[:, None]
    return {
        "state": state,
        "next_state": next_state,
        "reward": base + config.r_pick * picked_now + config.r_deliver * delivered_now,
        "terminated": ~active,
        "next_mask": next_mask,
    }
