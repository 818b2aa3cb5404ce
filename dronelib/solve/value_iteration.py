"""Value iteration on an explicit table (``dronelib.env.tabular.TabularMDP``): the exact optimum
of the grid world and the rendezvous, and the exact value of any deterministic policy."""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as splinalg

from dronelib.common.checks import check_int, check_positive
from dronelib.env.tabular import TabularMDP


def value_iteration(mdp: TabularMDP, tol: float = 1e-10, max_iter: int = 100_000):
    """Optimal values by synchronous value iteration: returns ``(V, Q, policy)``.

    Stops when the largest change is below ``tol``; raises RuntimeError after ``max_iter``
    sweeps (e.g. gamma = 1 on a problem where some policy never terminates and rewards are 0).
    """
    check_positive("tol", tol)
    check_int("max_iter", max_iter, 1)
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


def evaluate_policy(mdp: TabularMDP, policy) -> np.ndarray:
    """Exact values ``V^pi`` of the deterministic policy ``policy`` ((S,) actions), by one sparse
    linear solve of ``V = r_pi + gamma P_pi V`` over the non-terminal states (terminal states
    are absorbing with value 0; their actions are ignored).

    Exact up to float64 rounding (the solve's residual is about 1e-15 on the tables here; no
    iteration tolerance). With ``gamma = 1`` a policy must reach a terminal state from every
    state with probability 1, or its values are not finite: a ValueError says from how many
    states it does not.
    """
    policy = np.asarray(policy)
    if policy.shape != (mdp.n_states,) or not np.issubdtype(policy.dtype, np.integer):
        raise ValueError(f"policy must be integers of shape ({mdp.n_states},), got {policy.shape}")
    if policy.size and (policy.min() < 0 or policy.max() >= mdp.n_actions):
        raise ValueError(f"policy must be actions in [0, {mdp.n_actions})")
    states = np.arange(mdp.n_states)
    nxt, prob = mdp.next_state[states, policy], mdp.prob[states, policy]  # (S, K)
    r_pi = (prob * mdp.reward[states, policy]).sum(axis=1)
    live = ~mdp.terminal
    if mdp.gamma == 1.0:
        stuck = int((live & ~_reaches_terminal(nxt, prob, mdp.terminal)).sum())
        if stuck:
            raise ValueError(
                f"with gamma = 1 the policy never reaches a terminal state from {stuck} of "
                f"{int(live.sum())} non-terminal states, so their values are not finite"
            )
    # The system on the live states only: moving into a terminal state adds nothing (V = 0).
    index = np.full(mdp.n_states, -1)
    index[live] = np.arange(int(live.sum()))
    rows = np.repeat(index[live], nxt.shape[1])
    cols, p = index[nxt[live]].ravel(), prob[live].ravel()
    keep = (cols >= 0) & (p > 0)
    n = int(live.sum())
    P = sparse.csr_matrix((p[keep], (rows[keep], cols[keep])), shape=(n, n))  # sums repeats
    A = (sparse.identity(n, format="csr") - mdp.gamma * P).tocsc()
    v = np.zeros(mdp.n_states)
    if n:
        v[live] = splinalg.spsolve(A, r_pi[live])
    return v


def _reaches_terminal(nxt: np.ndarray, prob: np.ndarray, terminal: np.ndarray) -> np.ndarray:
    """(S,) bool: states from which the chain ``nxt``/``prob`` reaches a terminal state."""
    reach = terminal.copy()
    step = prob > 0
    while True:  # a state reaches one if one of its possible successors does
        new = reach | (step & reach[nxt]).any(axis=1)
        if (new == reach).all():
            return reach
        reach = new
