"""Value iteration on an explicit table (``dronelib.env.tabular.TabularMDP``): the exact optimum
of the grid world and the rendezvous."""

from __future__ import annotations

import numpy as np

from dronelib.env.tabular import TabularMDP


def value_iteration(mdp: TabularMDP, tol: float = 1e-10, max_iter: int = 100_000):
    """Optimal values by synchronous value iteration: returns ``(V, Q, policy)``.

    Stops when the largest change is below ``tol``; raises RuntimeError after ``max_iter``
    sweeps (e.g. gamma = 1 on a problem where some policy never terminates and rewards are 0).
    """
    v = np.zeros(mdp.n_states)
    live = ~mdp.terminal
    for _ in range(max_iter):
        q = (mdp.prob * (mdp.reward + mdp.gamma * v[mdp.next_state])).sum(axis=2)
        new = np.where(live, q.max(axis=1), 0.0)
        if np.max(np.abs(new - v)) < tol:
            v = new
            break
        v = new
    else:
        raise RuntimeError(f"value iteration did not converge in {max_iter} sweeps")
    q = (mdp.prob * (mdp.reward + mdp.gamma * v[mdp.next_state])).sum(axis=2)
    q[mdp.terminal] = 0.0
    return v, q, q.argmax(axis=1)
