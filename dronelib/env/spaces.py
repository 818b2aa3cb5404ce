"""State-space and state-action counts of the delivery problem, from the definitions (eq. 16-18).

Per drone: position ``x, y`` over the C x R grid, fuel ``f`` in {0..F_max}, packet position
``px, py`` over the grid or the picked sentinel, delivery point ``dx, dy`` likewise. Counts are
exact Python integers (they overflow floats' precision long before 10 drones).
"""

from __future__ import annotations

from dronelib.env.moves import N_ACTIONS


def states_per_agent(width: int, height: int, f_max: int) -> int:
    """|S_i| = (C R) (F_max + 1) (C R + 1)^2, counting every cell as the definitions do."""
    cells = width * height
    return cells * (f_max + 1) * (cells + 1) ** 2


def joint_states(width: int, height: int, f_max: int, n_agents: int) -> int:
    """|S| = |S_i|^n."""
    return states_per_agent(width, height, f_max) ** n_agents


def joint_state_actions(width: int, height: int, f_max: int, n_agents: int) -> int:
    """|S x A| = (|S_i| |A_i|)^n with |A_i| = 5."""
    return (states_per_agent(width, height, f_max) * N_ACTIONS) ** n_agents


def tabular_parameters(n_states: int, n_actions: int) -> int:
    """Entries of a tabular Q (one per state-action pair): the paper's parameter yardstick."""
    return n_states * n_actions


def space_table(width: int, height: int, f_max: int, agents=(1, 2, 3, 5, 10)) -> list[dict]:
    """Rows ``{n_agents, states, state_actions, joint_actions}`` for a table in a notebook."""
    return [
        {
            "n_agents": n,
            "states": joint_states(width, height, f_max, n),
            "state_actions": joint_state_actions(width, height, f_max, n),
            "joint_actions": N_ACTIONS**n,
        }
        for n in agents
    ]
