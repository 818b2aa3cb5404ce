"""Gymnasium and PettingZoo interfaces over the study's environments.

The adapters add no dynamics: every transition is made by ``dronelib.env.delivery.DeliveryEnv`` or
drawn from ``dronelib.env.tabular.GridWorld.table()``, so their returns are the study's returns.

``DeliveryGymEnv`` (``gymnasium.Env``, id ``"dronelib/Delivery-v0"``)
    One drone (``DeliveryConfig`` with ``n_agents = 1``). Actions: ``Discrete(5)``, ``0`` do
    nothing, ``1`` up, ``2`` down, ``3`` left, ``4`` right; ``info["action_mask"]`` (int8, 5) is
    ``[0, 1, 1, 1, 1]`` while the drone can fly and ``[1, 0, 0, 0, 0]`` once it is done.
    Observations: ``obs="raw"`` the eq. 16 vector ``x, y, f, px, py, dx, dy`` as int64 with
    ``-1`` sentinels; ``obs="onehot"`` its float32 one-hot code, ``obs="relative"`` the one-hot code
    plus one-hot offsets to the packet and the delivery point (the study's drone policy's
    encoding, so that policy flies here as it was trained; ``dronelib.env.encoders``).
    Rewards: eq. 19, with each term in ``info`` (``reward_deliver``, ``reward_pick``,
    ``reward_refuel``, ``reward_move``). Episode end: *terminated* when the drone has delivered
    or is out of fuel, *truncated* at the horizon ``T``. ``reset(options=...)`` takes an
    explicit task ``{"starts", "packets", "destinations"}``, each an (x, y) cell.

``DeliveryVectorEnv`` (``gymnasium.vector.VectorEnv``, ``make_vec("dronelib/Delivery-v0")``)
    ``num_envs`` single-drone episodes held by one ``DeliveryEnv(batch_size=num_envs)`` and
    stepped together. Autoreset is ``AutoresetMode.NEXT_STEP`` (Gymnasium's default, and the
    only mode every Gymnasium vector wrapper accepts): the step after an episode ends ignores
    its action and returns the first observation of a new episode with reward 0.
    ``AutoresetMode.DISABLED`` is also available (restart with
    ``reset(options={"reset_mask": ...})``). One generator serves all episodes, so ``reset``
    takes one int seed, not one per episode.

``DeliveryParallelEnv`` (``pettingzoo.ParallelEnv``)
    ``n`` drones ``"drone_0"`` .. ``"drone_{n-1}"``. Each agent observes its own eq. 16 vector
    (raw, one-hot or relative), because drones do not interact: a drone's optimal action
    depends on its own state only, which is what the utility decomposition
    ``Q = sum_i Q_i(s_i, a_i)`` uses; ``state()`` gives the joint (n * 7,) vector for
    centralised critics such as the deep correction. Reward of an agent: its own sum of the
    eq. 19 terms. An agent *terminates* when its drone is done and leaves ``agents``; every
    remaining agent is *truncated* at ``T``.

``GridWorldGymEnv`` (``gymnasium.Env``, id ``"dronelib/GridWorld-v0"``)
    The grid world of Fig. 3a. Observation: the state index (``Discrete(n_states)``). Actions:
    ``Discrete(5)``, all allowed (the mask is all ones). Transitions are sampled from
    ``GridWorld.table()``; *terminated* on the goal or the penalty cell, *truncated* after
    ``max_episode_steps`` (default 100; None for no limit).

``RendezvousGymEnv`` (``gymnasium.Env``, id ``"dronelib/Rendezvous-v0"``)
    The n-agent rendezvous of Fig. 3b, the agents as one joint agent (as the paper's DQN sees
    it). Observation: the concatenated one-hot codes of each agent's free cell (float32,
    ``n * C``; agent i's block first at ``i * C``), the study's DQN's own input. Actions:
    ``Discrete(5**n)``, joint action ``a = sum_i a_i 5**i``, all allowed. Transitions by
    ``RendezvousEnv``; *terminated* when every agent stands on the rendezvous cell, *truncated*
    at the horizon. Starts are uniform over the non-terminal joint states, the start
    distribution of ``study.rendezvous``'s exact score, so a client's greedy Q-network can be
    scored by ``learn.policy.rendezvous_greedy_values`` like the study's own.

Invalid actions
    Gymnasium's convention is that every action of the declared space can be stepped, so by
    default (``invalid_action="random"``) an action the mask forbids (in a running episode,
    only do-nothing) is replaced by a uniformly random allowed action from the env's generator,
    and ``info["invalid_action"]`` is True. A forbidden action then acts as a mix of allowed
    ones, so the study's MDP and every exact optimal value stay as they are. (A wait-in-place
    no-op would add an action the MDP does not have: a free "wait" is worth more than any move
    on a task that cannot be delivered, and the exact optimum would no longer bound the
    client's returns.) Unmasked clients (Gymnasium's and SB3's ``check_env``, SB3's DQN,
    PettingZoo's API tests) run on the defaults; masked ones read ``info["action_mask"]`` or
    ``action_masks()`` (the method sb3-contrib's ``MaskablePPO`` calls).
    ``invalid_action="raise"`` raises ValueError instead, as ``DeliveryEnv`` does (the study's
    own code). An action outside ``Discrete(5)`` always raises ValueError.

Seeding
    ``reset(seed=s)`` seeds the env's generator (Gymnasium's ``np_random``), which draws the
    start tasks and every drift, as ``DeliveryEnv(seed=s)`` would: the same seed and actions
    give the same trajectory as the core env.
"""

from __future__ import annotations

import difflib
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from pettingzoo import ParallelEnv

from dronelib.common.checks import check_choice, check_int
from dronelib.env.delivery import REWARD_TERMS, DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import OBS_KINDS, encode, obs_size
from dronelib.env.moves import N_ACTIONS, NOOP
from dronelib.env.tabular import GridWorld, Rendezvous, RendezvousEnv
from dronelib.env.text import text_delivery

__all__ = [
    "DeliveryGymEnv",
    "DeliveryParallelEnv",
    "DeliveryVectorEnv",
    "GridWorldGymEnv",
    "RendezvousGymEnv",
    "register_envs",
]

INVALID_ACTION_MODES = ("raise", "random")
TASK_KEYS = ("starts", "packets", "destinations")
_TERM_KEYS = tuple(f"reward_{term}" for term in REWARD_TERMS)


# ------------------------------------------------------------------------------- helpers
def _config(config: DeliveryConfig | None, overrides: dict) -> DeliveryConfig:
    if config is None:
        return DeliveryConfig(**overrides)
    if not isinstance(config, DeliveryConfig):
        raise TypeError(f"config must be a DeliveryConfig or None, got {type(config).__name__}")
    return config.with_(**overrides) if overrides else config


def _single_agent_config(config, overrides: dict, owner: str) -> DeliveryConfig:
    cfg = _config(config, overrides)
    if cfg.n_agents != 1:
        raise ValueError(
            f"{owner} is single-agent (n_agents = 1), got n_agents={cfg.n_agents}; "
            "use DeliveryParallelEnv for several drones"
        )
    return cfg


def _observation_space(cfg: DeliveryConfig, obs: str) -> spaces.Box:
    """The Box of one drone's observation: eq. 16 (int64), or a float32 0/1 code of it
    (``onehot``, or ``relative``: one-hot plus the offsets to the packet and delivery point)."""
    g = cfg.grid
    if obs != "raw":
        size = obs_size(obs, g.width, g.height, cfg.f_max)
        return spaces.Box(0.0, 1.0, shape=(size,), dtype=np.float32)
    w, h = g.width - 1, g.height - 1
    # x, y and f are never sentinels; packet and delivery cells are -1 once done.
    low = np.array([0, 0, 0, -1, -1, -1, -1], np.int64)
    high = np.array([w, h, cfg.f_max, w, h, w, h], np.int64)
    return spaces.Box(low, high, dtype=np.int64)


def _encode(state: np.ndarray, cfg: DeliveryConfig, obs: str) -> np.ndarray:
    """(..., 7) int64 states to observations of ``_observation_space`` (always a new array)."""
    if obs == "raw":
        return np.array(state, dtype=np.int64)
    return encode(state, obs, cfg.grid.width, cfg.grid.height, cfg.f_max)


def _check_action_values(actions: np.ndarray, what: str) -> None:
    if not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"{what} must be integers in 0..4, got dtype {actions.dtype}")
    bad = (actions < 0) | (actions >= N_ACTIONS)
    if bad.any():
        raise ValueError(f"{what} must be in 0..4 (Discrete(5)), got {actions[bad].flat[0]!r}")


def _legalize(core: DeliveryEnv, actions: np.ndarray, mode: str, rng) -> tuple[np.ndarray, ...]:
    """(B, n) actions with forbidden ones replaced per ``mode``, and (B, n) bool: replaced.

    With "raise" nothing is replaced and ``DeliveryEnv.step`` raises on a forbidden action.
    """
    if mode == "raise":
        return actions, np.zeros(actions.shape, bool)
    active = core.active()
    allowed = np.where(active, actions != NOOP, actions == NOOP)
    invalid = ~allowed
    if invalid.any():
        # Drawn only when needed, so valid play consumes the generator exactly as the core env.
        moves = rng.integers(1, N_ACTIONS, size=actions.shape)
        actions = np.where(invalid, np.where(active, moves, NOOP), actions)
    return actions, invalid


def _task_cells(value) -> np.ndarray:
    """Single-drone explicit cells: (x, y), (1, 2) or (k, 1, 2); (k, 2) means one per episode."""
    xy = np.asarray(value)
    if xy.ndim == 1:
        return xy[None]
    if xy.ndim == 2 and xy.shape[0] != 1:
        return xy[:, None]
    return xy


def _task_options(options: dict | None, owner: str, single: bool, extra=()) -> dict:
    """The explicit-task keywords of ``DeliveryEnv.reset`` from Gymnasium reset options."""
    options = {} if options is None else dict(options)
    unknown = set(options) - set(TASK_KEYS) - set(extra)
    if unknown:
        raise ValueError(
            f"{owner}.reset options may only hold {TASK_KEYS + tuple(extra)}, got {sorted(unknown)}"
        )
    task = {k: options[k] for k in TASK_KEYS if options.get(k) is not None}
    if single:
        task = {k: _task_cells(v) for k, v in task.items()}
    return task


def _mask_int8(core: DeliveryEnv) -> np.ndarray:
    """(B, n, 5) int8 action masks (int8, as Gymnasium's ``Discrete.sample(mask=...)`` wants)."""
    return core.action_mask().astype(np.int8)


# ------------------------------------------------------------------------- single drone
class DeliveryGymEnv(gymnasium.Env):
    """Single-drone delivery as a ``gymnasium.Env`` (see the module docstring).

    Args:
        config: a ``DeliveryConfig`` with ``n_agents = 1``, or None for the defaults.
        obs: ``"raw"`` (eq. 16, int64), ``"onehot"`` or ``"relative"`` (float32).
        invalid_action: ``"random"`` (default) or ``"raise"`` (module docstring, "Invalid
            actions").
        render_mode: None or ``"ansi"`` (``render()`` returns the text picture of
            ``dronelib.env.text.text_delivery``).
        **overrides: ``DeliveryConfig`` fields, e.g. ``map="delivery_5x5"``, ``f_max=5``.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(
        self,
        config: DeliveryConfig | None = None,
        *,
        obs: str = "raw",
        invalid_action: str = "random",
        render_mode: str | None = None,
        **overrides,
    ):
        self.config = _single_agent_config(config, overrides, type(self).__name__)
        self.obs_kind = check_choice("obs", obs, OBS_KINDS)
        self.invalid_action = check_choice("invalid_action", invalid_action, INVALID_ACTION_MODES)
        self.render_mode = check_choice("render_mode", render_mode, (None, "ansi"))
        self.core = DeliveryEnv(self.config, batch_size=1)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = _observation_space(self.config, self.obs_kind)

    def _obs(self) -> np.ndarray:
        return _encode(self.core.state()[0, 0], self.config, self.obs_kind)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode: a random task, or ``options`` ``starts``/``packets``/``destinations``.

        Returns ``(obs, {"action_mask": int8 (5,)})``.
        """
        super().reset(seed=seed)
        task = _task_options(options, type(self).__name__, single=True)
        self.core.rng = self.np_random
        self.core.reset(**task)
        return self._obs(), {"action_mask": _mask_int8(self.core)[0, 0]}

    def step(self, action):
        """One step; returns ``(obs, reward, terminated, truncated, info)``.

        ``info``: ``action_mask`` (int8, 5) for the next step, the four ``reward_*`` terms and
        ``invalid_action``. Raises ValueError on an action outside 0..4, and on a forbidden one
        with ``invalid_action="raise"``.
        """
        a = np.asarray(action)
        if a.shape != ():
            raise ValueError(f"action must be one integer in 0..4, got shape {a.shape}")
        _check_action_values(a, "action")
        self.core.rng = self.np_random
        actions, invalid = _legalize(
            self.core, a.reshape(1, 1).astype(np.int64), self.invalid_action, self.np_random
        )
        reward, terminated, truncated, info = self.core.step(actions)
        out = {"action_mask": _mask_int8(self.core)[0, 0]}
        out.update({k: float(info[k][0, 0]) for k in _TERM_KEYS})
        out["invalid_action"] = bool(invalid[0, 0])
        return self._obs(), float(reward[0]), bool(terminated[0]), bool(truncated[0]), out

    def action_masks(self) -> np.ndarray:
        """(5,) bool: the actions allowed now (sb3-contrib's ``MaskablePPO`` reads this)."""
        return self.core.action_mask()[0, 0].copy()

    def render(self):
        """The episode as text (``render_mode="ansi"``); None without a render mode."""
        if self.render_mode != "ansi":
            return None
        return text_delivery(self.core, 0)


class DeliveryVectorEnv(VectorEnv):
    """``num_envs`` single-drone delivery episodes in one batched ``DeliveryEnv``.

    Args:
        num_envs: number of episodes (the core env's ``batch_size``).
        config, obs, invalid_action, **overrides: as ``DeliveryGymEnv``.
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (default) or ``AutoresetMode.DISABLED``
            (or their string values).
        render_mode: None or ``"ansi"`` (``render()`` returns one text picture per episode).

    ``step(actions (num_envs,))`` returns observations ``(num_envs, D)``, rewards (float64),
    terminations, truncations and ``info`` with ``action_mask`` (num_envs, 5) int8, the four
    ``reward_*`` terms and ``invalid_action`` (num_envs,). Under NEXT_STEP a step first advances
    every episode (finished ones with a dummy allowed action), then restarts the episodes that
    had ended on the previous step with ``DeliveryEnv.reset(mask=...)``, like Gymnasium's own
    batched ``CartPoleVectorEnv``; ``DeliveryEnv`` driven in that order gives the same numbers.
    """

    metadata = {
        "render_modes": ["ansi"],
        "render_fps": 4,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        config: DeliveryConfig | None = None,
        *,
        obs: str = "raw",
        invalid_action: str = "random",
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        **overrides,
    ):
        self.config = _single_agent_config(config, overrides, type(self).__name__)
        self.obs_kind = check_choice("obs", obs, OBS_KINDS)
        self.invalid_action = check_choice("invalid_action", invalid_action, INVALID_ACTION_MODES)
        self.render_mode = check_choice("render_mode", render_mode, (None, "ansi"))
        mode = AutoresetMode(autoreset_mode)
        if mode == AutoresetMode.SAME_STEP:
            raise ValueError(
                "DeliveryVectorEnv supports AutoresetMode.NEXT_STEP and DISABLED, not SAME_STEP"
            )
        self.autoreset_mode = mode
        self.metadata = dict(type(self).metadata, autoreset_mode=mode)
        self.core = DeliveryEnv(self.config, batch_size=check_int("num_envs", num_envs, 1))
        self.num_envs = self.core.batch_size
        self.single_action_space = spaces.Discrete(N_ACTIONS)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = _observation_space(self.config, self.obs_kind)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        # Episodes that ended on the last step: restarted by the next step (NEXT_STEP), or
        # refused by it until reset (DISABLED).
        self._ended = np.zeros(self.num_envs, bool)

    def _obs(self) -> np.ndarray:
        return _encode(self.core.state()[:, 0], self.config, self.obs_kind)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Restart every episode, or those of ``options["reset_mask"]`` ((num_envs,) bool).

        ``options`` may also hold an explicit task (``starts``, ``packets``, ``destinations``:
        one (x, y) cell each for every restarted episode, or shape (k, 2) for the k restarted
        ones). Returns ``(obs (num_envs, D), {"action_mask": (num_envs, 5) int8})``.
        """
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
            raise ValueError(
                f"seed must be one int (one generator drives every episode), got {seed!r}"
            )
        super().reset(seed=seed)
        task = _task_options(options, type(self).__name__, single=True, extra=("reset_mask",))
        mask = None if options is None else options.get("reset_mask")
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), "
                    f"got {mask.dtype} {mask.shape}"
                )
        self.core.rng = self.np_random
        self.core.reset(mask=mask, **task)
        if mask is None:
            self._ended[:] = False
        else:
            self._ended[mask] = False
        return self._obs(), {"action_mask": _mask_int8(self.core)[:, 0]}

    def step(self, actions):
        """Step every episode; see the class docstring. Raises ValueError on a bad action."""
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            raise ValueError(f"actions must have shape ({self.num_envs},), got {a.shape}")
        _check_action_values(a, "actions")
        ended = self._ended
        if self.autoreset_mode == AutoresetMode.DISABLED and ended.any():
            raise RuntimeError(
                f"episodes {np.flatnonzero(ended).tolist()} have ended: restart them with "
                "reset(options={'reset_mask': ...}) before stepping (autoreset is disabled)"
            )
        self.core.rng = self.np_random
        acts = a.astype(np.int64).reshape(self.num_envs, 1)
        restart = ended.any()
        if restart:
            # The action of an ended episode is ignored: give it any allowed one, whose result
            # the restart below overwrites.
            dummy = np.where(self.core.active()[:, 0], 1, NOOP)
            acts[ended, 0] = dummy[ended]
        acts, invalid = _legalize(self.core, acts, self.invalid_action, self.np_random)
        reward, terminated, truncated, info = self.core.step(acts)
        terms = {k: info[k][:, 0] for k in _TERM_KEYS}
        invalid = invalid[:, 0]
        if restart:
            self.core.reset(mask=ended)
            for v in (reward, terminated, truncated, invalid, *terms.values()):
                v[ended] = 0
        self._ended = terminated | truncated
        out = {"action_mask": _mask_int8(self.core)[:, 0], **terms, "invalid_action": invalid}
        return self._obs(), reward, terminated, truncated, out

    def action_masks(self) -> np.ndarray:
        """(num_envs, 5) bool: the actions allowed now in each episode."""
        return self.core.action_mask()[:, 0].copy()

    def render(self):
        """One text picture per episode (``render_mode="ansi"``); None without a render mode."""
        if self.render_mode != "ansi":
            return None
        return tuple(text_delivery(self.core, b) for b in range(self.num_envs))


# --------------------------------------------------------------------------- many drones
class DeliveryParallelEnv(ParallelEnv):
    """Multi-drone delivery as a ``pettingzoo.ParallelEnv`` (see the module docstring).

    Args:
        config: a ``DeliveryConfig`` (any ``n_agents``), or None for the defaults.
        obs, invalid_action, render_mode, **overrides: as ``DeliveryGymEnv`` (e.g.
            ``n_agents=3, map="delivery_5x5"``).

    ``infos[agent]``: ``action_mask`` (int8, 5), the drone's four ``reward_*`` terms and
    ``invalid_action``. ``step`` needs an action for every agent in ``agents`` and no other
    (ValueError otherwise). ``reset`` ignores option keys other than the explicit task, since
    PettingZoo's own API test passes an arbitrary one.
    """

    metadata = {"name": "dronelib_delivery_v0", "render_modes": ["ansi"], "render_fps": 4}

    def __init__(
        self,
        config: DeliveryConfig | None = None,
        *,
        obs: str = "raw",
        invalid_action: str = "random",
        render_mode: str | None = None,
        **overrides,
    ):
        self.config = _config(config, overrides)
        self.obs_kind = check_choice("obs", obs, OBS_KINDS)
        self.invalid_action = check_choice("invalid_action", invalid_action, INVALID_ACTION_MODES)
        self.render_mode = check_choice("render_mode", render_mode, (None, "ansi"))
        self.core = DeliveryEnv(self.config, batch_size=1)
        n = self.config.n_agents
        self.possible_agents = [f"drone_{i}" for i in range(n)]
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        # One space object per agent, created once: PettingZoo requires the same object on
        # every call (so that seeding a space sticks).
        self.observation_spaces = {
            a: _observation_space(self.config, self.obs_kind) for a in self.possible_agents
        }
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        raw = _observation_space(self.config, "raw")
        self.state_space = spaces.Box(np.tile(raw.low, n), np.tile(raw.high, n), dtype=np.int64)

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    def _observations(self, agents) -> dict:
        obs = _encode(self.core.state()[0], self.config, self.obs_kind)
        return {a: obs[self._index[a]] for a in agents}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode (seeded with ``seed``); returns ``(observations, infos)``.

        ``options`` may hold an explicit task: ``starts``, ``packets``, ``destinations``, each
        (n, 2) (x, y) cells. A key that looks like a misspelling of one of them (``start``) is
        refused, naming the allowed ones; any other key is left alone, as PettingZoo's API
        test expects of ``reset`` (it passes ``{"options": 1}``).
        """
        options = {} if options is None else dict(options)
        for key in options:
            if key not in TASK_KEYS and difflib.get_close_matches(str(key), TASK_KEYS, 1, 0.7):
                raise ValueError(
                    f"{type(self).__name__}.reset options: {key!r} is not one of {TASK_KEYS}"
                )
        task = _task_options(
            {k: v for k, v in options.items() if k in TASK_KEYS}, type(self).__name__, False
        )
        self.core.reset(seed=seed, **task)
        self.agents = self.possible_agents[:]
        mask = _mask_int8(self.core)[0]
        infos = {a: {"action_mask": mask[i]} for i, a in enumerate(self.agents)}
        return self._observations(self.agents), infos

    def step(self, actions: dict):
        """Step every live agent; returns observations, rewards, terminations, truncations,
        infos, each keyed by the agents alive before the step."""
        if not self.agents:
            return {}, {}, {}, {}, {}
        live = self.agents
        extra, missing = set(actions) - set(live), set(live) - set(actions)
        if extra or missing:
            raise ValueError(
                f"actions must hold exactly the live agents {live}; "
                f"missing {sorted(missing)}, not live {sorted(extra, key=str)}"
            )
        # Drones that left the episode are done, so do-nothing is their one allowed action.
        acts = np.full((1, self.config.n_agents), NOOP, np.int64)
        for agent in live:
            a = np.asarray(actions[agent])
            if a.shape != ():
                raise ValueError(f"action of {agent} must be one integer, got shape {a.shape}")
            _check_action_values(a, f"action of {agent}")
            acts[0, self._index[agent]] = a
        acts, invalid = _legalize(self.core, acts, self.invalid_action, self.core.rng)
        _, _, truncated, info = self.core.step(acts)
        terms = {k: info[k][0] for k in _TERM_KEYS}
        per_drone = sum(terms.values())
        done = info["agent_done"][0]
        mask = _mask_int8(self.core)[0]
        rewards, terminations, truncations, infos = {}, {}, {}, {}
        for agent in live:
            i = self._index[agent]
            rewards[agent] = float(per_drone[i])
            terminations[agent] = bool(done[i])
            # A drone finishing on the horizon step counts as terminated, not truncated.
            truncations[agent] = bool(truncated[0]) and not bool(done[i])
            infos[agent] = {
                "action_mask": mask[i],
                **{k: float(v[i]) for k, v in terms.items()},
                "invalid_action": bool(invalid[0, i]),
            }
        observations = self._observations(live)
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """(n * 7,) int64: every drone's eq. 16 vector, drone 0 first (the global state)."""
        return self.core.state()[0].reshape(-1)

    def render(self):
        """The episode as text (``render_mode="ansi"``); None without a render mode."""
        if self.render_mode != "ansi":
            return None
        return text_delivery(self.core, 0)


# ----------------------------------------------------------------------------- grid world
class GridWorldGymEnv(gymnasium.Env):
    """The Fig. 3a grid world as a ``gymnasium.Env`` (see the module docstring).

    Args:
        world: a ``GridWorld``, or None to build one from ``**kwargs`` (``map``, ``p_act``,
            ``gamma``, ``step_reward``, ``start``; default the AIMA 4x3 world).
        max_episode_steps: truncation horizon; None for none.
        render_mode: None or ``"ansi"``.

    ``reset(options={"start": (x, y)})`` starts on another free cell. ``info``: ``action_mask``
    (all ones) and, after a step, ``prob``, the probability of the sampled outcome.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(
        self,
        world: GridWorld | None = None,
        *,
        max_episode_steps: int | None = 100,
        render_mode: str | None = None,
        **kwargs,
    ):
        if world is not None and kwargs:
            raise ValueError("give a GridWorld or its keyword arguments, not both")
        self.world = world if world is not None else GridWorld(**kwargs)
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool)
            or not isinstance(max_episode_steps, int | np.integer)
            or max_episode_steps < 1
        ):
            raise ValueError(
                f"max_episode_steps must be an int >= 1 or None, got {max_episode_steps!r}"
            )
        self.max_episode_steps = max_episode_steps
        self.render_mode = check_choice("render_mode", render_mode, (None, "ansi"))
        self.mdp = self.world.table()
        self._cum = np.cumsum(self.mdp.prob, axis=2)
        self.observation_space = spaces.Discrete(self.world.n_states)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.state = self.world.start_state
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start on the world's start cell or ``options["start"]``; returns ``(state, info)``."""
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"start"}
        if unknown:
            raise ValueError(f"GridWorldGymEnv.reset options may only hold 'start', got {unknown}")
        state = self.world.start_state
        if options.get("start") is not None:
            x, y = (int(v) for v in options["start"])
            g = self.world.grid
            if not (0 <= x < g.width and 0 <= y < g.height) or g.blocked[y, x]:
                raise ValueError(f"start must be a free (x, y) cell, got {options['start']!r}")
            state = int(np.flatnonzero((g.free_cells == (x, y)).all(axis=1))[0])
        self.state, self.t = state, 0
        return self.state, {"action_mask": np.ones(N_ACTIONS, np.int8)}

    def step(self, action):
        """One sampled transition; returns ``(state, reward, terminated, truncated, info)``."""
        a = np.asarray(action)
        if a.shape != ():
            raise ValueError(f"action must be one integer in 0..4, got shape {a.shape}")
        _check_action_values(a, "action")
        s, a = self.state, int(a)
        cum = self._cum[s, a]
        # Clipped: the cumulative sum may end a rounding error below 1.
        k = min(int(np.searchsorted(cum, self.np_random.random(), side="right")), cum.size - 1)
        self.state = int(self.mdp.next_state[s, a, k])
        reward = float(self.mdp.reward[s, a, k])
        self.t += 1
        terminated = bool(self.mdp.terminal[self.state])
        truncated = (
            not terminated
            and self.max_episode_steps is not None
            and self.t >= self.max_episode_steps
        )
        info = {"action_mask": np.ones(N_ACTIONS, np.int8), "prob": float(self.mdp.prob[s, a, k])}
        return self.state, reward, terminated, bool(truncated), info

    def action_masks(self) -> np.ndarray:
        """(5,) bool: every action is allowed."""
        return np.ones(N_ACTIONS, bool)

    def render(self):
        """The grid as text with the agent as ``A`` (``render_mode="ansi"``)."""
        if self.render_mode != "ansi":
            return None
        rows = [list(r) for r in self.world.grid.text().split("\n")]
        x, y = self.world.cell_of(self.state)
        rows[y][x] = "A"
        return f"t = {self.t}\n" + "\n".join("".join(r) for r in rows)


# --------------------------------------------------------------------------- registration
_SPECS = {
    "dronelib/Delivery-v0": {
        "entry_point": "dronelib.env.adapters:DeliveryGymEnv",
        "vector_entry_point": "dronelib.env.adapters:DeliveryVectorEnv",
    },
    "dronelib/Delivery5x5-v0": {
        "entry_point": "dronelib.env.adapters:DeliveryGymEnv",
        "vector_entry_point": "dronelib.env.adapters:DeliveryVectorEnv",
        "kwargs": {"map": "delivery_5x5"},
    },
    "dronelib/GridWorld-v0": {"entry_point": "dronelib.env.adapters:GridWorldGymEnv"},
    "dronelib/Rendezvous-v0": {"entry_point": "dronelib.env.adapters:RendezvousGymEnv"},
}


class RendezvousGymEnv(gymnasium.Env):
    """The n-agent rendezvous as a ``gymnasium.Env`` (see the module docstring).

    Args:
        problem: a ``Rendezvous``, or None to build one from ``**kwargs`` (``n_agents``,
            ``map``, ``p_act``, ``gamma``, ``step_reward``, ``goal_reward``, ``horizon``;
            default the two-agent 5x5 rendezvous).
    """

    metadata = {"render_modes": []}

    def __init__(self, problem: Rendezvous | None = None, **kwargs):
        if problem is not None and kwargs:
            raise ValueError("give a Rendezvous or its keyword arguments, not both")
        if problem is not None and not isinstance(problem, Rendezvous):
            raise ValueError(f"problem must be a Rendezvous, got {type(problem).__name__}")
        self.problem = problem if problem is not None else Rendezvous(**kwargs)
        self.core = RendezvousEnv(self.problem, batch_size=1)
        n, cells = self.problem.n_agents, self.problem.n_cells
        self._offsets = np.arange(n) * cells
        self.observation_space = spaces.Box(0.0, 1.0, (n * cells,), np.float32)
        self.action_space = spaces.Discrete(self.problem.n_joint_actions)

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.observation_space.shape, np.float32)
        obs[self._offsets + self.core.cells[0]] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start from a uniformly random non-terminal joint state; returns ``(obs, {})``.
        Takes no options."""
        super().reset(seed=seed)
        if options:
            raise ValueError(f"RendezvousGymEnv.reset takes no options, got {sorted(options)}")
        self.core.rng = self.np_random
        self.core.reset()
        return self._obs(), {}

    def step(self, action):
        """One joint step; returns ``(obs, reward, terminated, truncated, {})``."""
        a = np.asarray(action)
        if (
            a.shape != ()
            or not np.issubdtype(a.dtype, np.integer)
            or not 0 <= int(a) < self.problem.n_joint_actions
        ):
            raise ValueError(
                f"action must be one integer in 0..{self.problem.n_joint_actions - 1}, "
                f"got {action!r}"
            )
        self.core.rng = self.np_random
        joint = self.problem.decode_action(a.reshape(1))
        reward, terminated, truncated, _ = self.core.step(joint)
        return self._obs(), float(reward[0]), bool(terminated[0]), bool(truncated[0]), {}


def register_envs() -> None:
    """Register the Gymnasium ids of ``_SPECS``; ids already registered are left alone, so a
    second import (or a module reload) neither fails nor warns."""
    for env_id, spec in _SPECS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, **spec)


register_envs()
