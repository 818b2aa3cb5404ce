"""The small common interface a learner trains on, and its two implementations.

A task holds ``batch_size`` independent episodes and exposes, batched over them with no Python
loop over episodes or agents:

- ``obs_dim``, ``n_actions``, ``batch_size``
- ``reset(mask=None)``: restart all episodes, or only those where ``mask`` (B,) is True
- ``observe() -> (B, obs_dim) float32``
- ``action_mask() -> (B, n_actions) bool``
- ``step(actions (B,)) -> (reward (B,), terminated (B,), truncated (B,))``
- ``state_dict()`` / ``load_state_dict(state)``: the episodes and the generator (checkpoints)
- ``t``, ``horizon``, ``gamma``, ``done()``: what ``dronelib.env.rollout`` needs, from the env

Agents act jointly: agent i's action is digit i of the joint action in base 5,
``a = sum_i a_i 5**i`` (the convention of ``Rendezvous.decode_action``).
"""

from __future__ import annotations

import numpy as np

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import check_obs, encode, obs_size
from dronelib.env.moves import N_ACTIONS
from dronelib.env.tabular import Rendezvous, RendezvousEnv
from dronelib.learn.relabel import relabel as relabel_transitions


def joint_action_digits(n_agents: int) -> np.ndarray:
    """(5**n, n) per-agent actions of every joint action ``a = sum_i a_i 5**i``."""
    joint = np.arange(N_ACTIONS**n_agents)
    return (joint[:, None] // N_ACTIONS ** np.arange(n_agents)) % N_ACTIONS


def joint_action_mask(per_drone: np.ndarray, digits: np.ndarray) -> np.ndarray:
    """(B, 5**n) joint mask from the (B, n, 5) per-drone one: a joint action is allowed where
    every drone's own action (``digits`` (5**n, n), ``joint_action_digits``) is."""
    n = per_drone.shape[1]
    if n == 1:
        return per_drone[:, 0]
    return per_drone[:, np.arange(n), digits].all(axis=-1)


def _check_actions(actions, batch_size: int, n_actions: int) -> np.ndarray:
    actions = np.asarray(actions)
    if actions.shape != (batch_size,) or not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(
            f"actions must be integers of shape ({batch_size},), got shape {actions.shape} "
            f"dtype {actions.dtype}"
        )
    if actions.size and (actions.min() < 0 or actions.max() >= n_actions):
        raise ValueError(f"actions must be joint actions in [0, {n_actions})")
    return actions


class _EnvTask:
    """What a task passes through from its env: enough for ``dronelib.env.rollout``."""

    env: DeliveryEnv | RendezvousEnv

    @property
    def t(self) -> np.ndarray:
        return self.env.t

    @property
    def horizon(self) -> int:
        return self.env.horizon

    @property
    def gamma(self) -> float:
        return self.env.gamma

    def done(self) -> np.ndarray:
        return self.env.done()

    def get_state(self) -> dict:
        return self.env.get_state()

    def state_dict(self) -> dict:
        return self.env.get_state()

    def load_state_dict(self, state: dict) -> None:
        self.env.set_state(state)


class RendezvousTask(_EnvTask):
    """The n-agent rendezvous (Fig. 3b) on ``RendezvousEnv``.

    Observation: the concatenated one-hot codes of each agent's free cell (n * C floats).
    Every joint action is allowed. Starts are uniform over non-terminal joint states.
    """

    def __init__(self, problem: Rendezvous, batch_size: int, seed):
        self.problem = problem
        self.env = RendezvousEnv(problem, batch_size, seed)
        self.batch_size = self.env.batch_size
        self.obs_dim = problem.n_agents * problem.n_cells
        self.n_actions = problem.n_joint_actions
        self._offsets = np.arange(problem.n_agents) * problem.n_cells
        self._mask = np.ones((self.batch_size, self.n_actions), bool)
        # Entry i * C + c is c * C**i: an observation's dot with it is its joint state.
        cells = np.arange(problem.n_cells)
        self._state_code = np.concatenate(
            [cells * problem.n_cells**i for i in range(problem.n_agents)]
        ).astype(np.float32)

    def reset(self, mask=None) -> None:
        self.env.reset(mask=mask)

    def encode_cells(self, cells: np.ndarray) -> np.ndarray:
        """(K, n * C) float32 observations of (K, n) per-agent free-cell indices."""
        cells = np.asarray(cells)
        out = np.zeros((cells.shape[0], self.obs_dim), np.float32)
        out[np.arange(cells.shape[0])[:, None], self._offsets + cells] = 1.0
        return out

    def observe(self) -> np.ndarray:
        return self.encode_cells(self.env.cells)

    def observation_table(self) -> np.ndarray:
        """(C^n, obs_dim) float32: every observation there is, row s that of joint state s
        (terminal ones too). With ``observation_index``, what lets ``learn.stacked`` keep its
        target networks' Q-values as a table."""
        return self.encode_cells(self.problem.decode(np.arange(self.problem.n_states)))

    def observation_index(self, obs: np.ndarray) -> np.ndarray:
        """(...) int64 rows of ``observation_table()`` of (..., obs_dim) observations."""
        # One-hot blocks: a sum of at most n integers below C^n, exact in float32.
        return (np.asarray(obs, np.float32) @ self._state_code).astype(np.int64)

    def action_mask(self) -> np.ndarray:
        return self._mask.copy()

    def step(self, actions):
        actions = _check_actions(actions, self.batch_size, self.n_actions)
        reward, terminated, truncated, _ = self.env.step(self.problem.decode_action(actions))
        return reward, terminated, truncated

    def joint_states(self) -> np.ndarray:
        """(B,) joint state index of each episode (rows of ``Rendezvous.table()``)."""
        return self.env.joint_state()

    def all_nonterminal_observations(self) -> tuple[np.ndarray, np.ndarray]:
        """Observations (S', obs_dim) and joint states (S',) of every non-terminal state."""
        states = np.arange(self.problem.n_states)
        cells = self.problem.decode(states)
        live = ~(cells == self.problem.meeting_cell).all(axis=1)
        return self.encode_cells(cells[live]), states[live]


class DeliveryTask(_EnvTask):
    """Delivery by drone (Section 4) on ``DeliveryEnv``, the n drones as one joint agent.

    Observation: the concatenation of each drone's encoding (``obs`` one of
    ``dronelib.env.encoders.OBS_KINDS``). Joint action ``a = sum_i a_i 5**i`` (5 actions for one
    drone); the joint mask is allowed where every drone's own action is allowed.

    ``relabel`` (one drone only): the fraction of each sampled training batch whose transitions
    get random new tasks (``dronelib.learn.relabel``); the replay then stores eq. 16 states
    (``replay_state``) and ``prepare_batch`` relabels and encodes them.
    """

    def __init__(
        self, config: DeliveryConfig, batch_size: int, seed, obs: str = "onehot", relabel=0.0
    ):
        check_obs(obs)
        if isinstance(relabel, bool) or not isinstance(relabel, int | float):
            raise ValueError(f"relabel must be a number in [0, 1], got {relabel!r}")
        if not 0.0 <= relabel <= 1.0:
            raise ValueError(f"relabel must be in [0, 1], got {relabel!r}")
        if relabel and config.n_agents != 1:
            raise ValueError(f"relabel needs one drone, got n_agents={config.n_agents}")
        self.relabel = float(relabel)
        self.state_dim = 7
        self.config = config
        self.env = DeliveryEnv(config, batch_size, seed)
        self.batch_size = self.env.batch_size
        self.obs = obs
        g, n = config.grid, config.n_agents
        self._shape = (g.width, g.height, config.f_max)
        per_drone = obs_size(obs, *self._shape)
        self.obs_dim = n * per_drone
        self.n_actions = N_ACTIONS**n
        self._digits = joint_action_digits(n)  # (A, n)

    def reset(self, mask=None) -> None:
        self.env.reset(mask=mask)

    def observe(self) -> np.ndarray:
        state = self.env.state()
        return encode(state, self.obs, *self._shape).reshape(self.batch_size, -1)

    def action_mask(self) -> np.ndarray:
        return joint_action_mask(self.env.action_mask(), self._digits)

    def step(self, actions):
        actions = _check_actions(actions, self.batch_size, self.n_actions)
        reward, terminated, truncated, _ = self.env.step(self._digits[actions])
        return reward, terminated, truncated

    def replay_state(self) -> np.ndarray:
        """(B, 7) float32 eq. 16 states: what the replay stores when ``relabel > 0``."""
        return self.env.state().reshape(self.batch_size, 7).astype(np.float32)

    def prepare_batch(self, batch: dict, rng: np.random.Generator) -> dict:
        """A sampled batch of stored states made ready for the network: a ``relabel`` fraction
        of its transitions gets random new tasks (``dronelib.learn.relabel``), then every state is
        encoded. Only used when ``relabel > 0`` (one-step transitions)."""
        state = batch["obs"].astype(np.int64)
        rows = rng.random(len(state)) < self.relabel
        out = relabel_transitions(
            state, batch["next_obs"].astype(np.int64), batch["reward"], self.config, rng, rows
        )
        return dict(
            batch,
            obs=encode(out["state"], self.obs, *self._shape),
            next_obs=encode(out["next_state"], self.obs, *self._shape),
            reward=out["reward"].astype(batch["reward"].dtype),
            terminated=out["terminated"],
            next_mask=out["next_mask"],
        )
