"""Deep Q-learning (STUDY.md 5.1) with optional prioritized replay (5.2), in CleanRL style.

Read top to bottom: the config, the network, the two pure pieces the tests pin down (masked
action selection and the TD target), n-step assembly, the training loop, checkpoints.

The learner trains on any task of ``dronelib.learn.tasks`` (batched episodes, joint actions, action
masks). Each loop iteration steps ``num_envs`` episodes at once with one network forward; an
"env step" is one transition, so a loop iteration adds ``num_envs`` of them.

Determinism: the seed fixes the network init (torch's generator is used for nothing else), the
task, replay sampling and exploration (numpy generators); on CPU torch runs with deterministic
algorithms, so a seeded run repeats bit for bit at a given thread count.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import io
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from dronelib.common.checks import (
    check_bool,
    check_float,
    check_hidden,
    check_int,
    check_positive,
)
from dronelib.common.io import CorruptFileError, atomic_write, load_torch
from dronelib.env.rollout import rollout
from dronelib.learn.replay import PrioritizedReplayBuffer, ReplayBuffer

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_FILE = "DQN checkpoint (train's checkpoint.pt)"
CHECKPOINT_HINT = (
    "it was left as it is; to train from scratch, delete it or move it away, or pass "
    "resume=False (which overwrites it)"
)
_CHECKPOINT_KEYS = (
    "config",
    "q",
    "target",
    "optimizer",
    "replay",
    "task",
    "nstep",
    "rng",
    "counters",
    "episode_return",
    "log",
    "wall_s",
)


# ----------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class DQNConfig:
    """Every knob of a DQN run; the defaults are a small, sane starting point."""

    seed: int = 0
    """Seeds the network init, the training task, replay sampling and exploration."""
    total_env_steps: int = 100_000
    """Transitions to collect (rounded up to a multiple of num_envs)."""
    num_envs: int = 16
    """Episodes stepped together per loop iteration (the task's batch size)."""
    hidden: tuple[int, ...] = (64, 64)
    """Widths of the MLP's hidden layers (ReLU)."""
    lr: float = 1e-3
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount factor of the TD target and of the evaluation return."""
    batch_size: int = 32
    """Transitions per gradient step."""
    buffer_size: int = 100_000
    """Replay capacity in transitions."""
    learning_starts: int = 1_000
    """Env steps collected before the first gradient step."""
    train_every: int = 1
    """Env steps between training rounds."""
    gradient_steps: int = 1
    """Gradient steps per training round (the paper's "epochs" when train_every=1)."""
    target_update_every: int = 500
    """Gradient steps between target updates."""
    tau: float = 1.0
    """Target update ``target <- tau * online + (1 - tau) * target``; 1.0 is a hard copy."""
    double_dqn: bool = False
    """Pick the bootstrap action with the online network, value it with the target."""
    huber_delta: float = 1.0
    """Huber loss threshold between its quadratic and linear parts."""
    max_grad_norm: float = 10.0
    """Clip the gradient's global L2 norm to this."""
    eps_start: float = 1.0
    """Exploration rate at env step 0."""
    eps_end: float = 0.05
    """Exploration rate after the decay."""
    eps_decay_fraction: float = 0.5
    """Fraction of total_env_steps over which epsilon falls linearly to eps_end."""
    n_step: int = 1
    """Steps of reward summed before bootstrapping (1: plain one-step DQN)."""
    prioritized: bool = False
    """Proportional prioritized replay instead of uniform."""
    per_alpha: float = 0.6
    """PER priority exponent in [0, 1] (0: uniform, 1: fully proportional)."""
    per_beta0: float = 0.4
    """PER importance-weight exponent at the start, annealed to 1 over the run."""
    per_eps: float = 1e-6
    """PER constant added to |TD| so that no transition gets probability 0."""
    eval_every: int = 10_000
    """Env steps between log rows (each row runs the evaluation)."""
    eval_episodes: int = 100
    """Greedy episodes of the default evaluation (0: skip it)."""
    checkpoint_every: int = 0
    """Env steps between checkpoints in log_dir (0: only at the end)."""
    device: str = "cpu"
    """Torch device of the networks."""

    def __post_init__(self):
        for name in (
            "seed total_env_steps num_envs batch_size buffer_size train_every gradient_steps "
            "target_update_every n_step eval_every"
        ).split():
            check_int(name, getattr(self, name), 0 if name == "seed" else 1)
        for name in ("learning_starts", "eval_episodes", "checkpoint_every"):
            check_int(name, getattr(self, name), 0)
        object.__setattr__(self, "hidden", check_hidden("hidden", self.hidden))
        if self.buffer_size < self.batch_size:
            raise ValueError(
                f"buffer_size must be >= batch_size ({self.batch_size}), got {self.buffer_size}"
            )
        for name in ("gamma", "tau", "eps_start", "eps_end", "eps_decay_fraction", "per_beta0"):
            check_float(name, getattr(self, name), 0.0, 1.0)
        for name in ("lr", "huber_delta", "max_grad_norm", "per_eps"):
            check_positive(name, getattr(self, name))
        check_float("per_alpha", self.per_alpha, 0.0, 1.0)
        for name in ("double_dqn", "prioritized"):
            check_bool(name, getattr(self, name))
        if not isinstance(self.device, str):
            raise ValueError(
                f"device must be a torch device name such as 'cpu', got {self.device!r}"
            )


# ---------------------------------------------------------------------------------- network
class QNetwork(nn.Module):
    """MLP from an observation to one Q-value per (joint) action."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...]):
        super().__init__()
        layers, width = [], obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, n_actions))
        self.net = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)

    def forward_slots(self, slots: torch.Tensor) -> torch.Tensor:
        """``forward`` of the 0/1 code whose ones are at ``slots`` (K, m) int64
        (``encoders.hot_slots``): the first layer sums m weight columns (``embedding_bag``)
        instead of multiplying by a mostly-zero matrix. The same values up to float rounding
        (the sum runs over m terms instead of every input); several times cheaper at big K."""
        first = self.net[0]
        hidden = F.embedding_bag(slots, first.weight.T.contiguous(), mode="sum")
        hidden += first.bias
        for layer in self.net[1:]:
            # In place where it can be: at 10,000 drones a fresh (K, 256) buffer per activation
            # costs more in page faults than the ReLU itself.
            hidden = hidden.relu_() if isinstance(layer, nn.ReLU) else layer(hidden)
        return hidden


# ----------------------------------------------------------------------------- pure pieces
def select_actions(
    q: np.ndarray, mask: np.ndarray, epsilon: float, rng: np.random.Generator
) -> np.ndarray:
    """Epsilon-greedy over VALID actions: greedy = argmax of ``q`` where ``mask``; with
    probability ``epsilon`` an action drawn uniformly among the valid ones instead."""
    if not mask.any(axis=1).all():
        raise ValueError("every row of the action mask needs at least one valid action")
    actions = np.where(mask, q, -np.inf).argmax(axis=1)
    explore = rng.random(len(actions)) < epsilon
    if explore.any():
        # The argmax of iid uniform keys over the valid slots is a uniform valid action.
        keys = np.where(mask[explore], rng.random((int(explore.sum()), mask.shape[1])), -1.0)
        actions[explore] = keys.argmax(axis=1)
    return actions


def td_target(
    reward: torch.Tensor,
    discount: torch.Tensor,
    terminated: torch.Tensor,
    next_mask: torch.Tensor,
    next_q_target: torch.Tensor,
    next_q_online: torch.Tensor | None = None,
) -> torch.Tensor:
    """``r + discount * max_{a valid} Q_target(s', a)``, 0 bootstrap where terminated.

    With ``next_q_online`` (double DQN) the action is the online argmax over valid actions,
    valued by the target network.
    """
    # torch.where and amax: masked_fill(~mask) and max().values, without the inverted mask
    # and the argmax (the same values; about 20% less time on a stacked batch).
    if next_q_online is None:
        next_v = torch.where(next_mask, next_q_target, -math.inf).amax(dim=1)
    else:
        best = torch.where(next_mask, next_q_online, -math.inf).argmax(dim=1, keepdim=True)
        next_v = next_q_target.gather(1, best)[:, 0]
    # Only termination cuts the bootstrap: a time-limit truncation still bootstraps from s'.
    # (A row with no valid action would give -inf; treat it as terminal, never as NaN.)
    return bootstrapped(reward, discount, ~terminated & next_mask.any(dim=1), next_v)


def bootstrapped(
    reward: torch.Tensor, discount: torch.Tensor, bootstrap: torch.Tensor, next_v: torch.Tensor
) -> torch.Tensor:
    """``r + discount * next_v`` where ``bootstrap``, else ``r``: td_target's last step."""
    return reward + discount * torch.where(bootstrap, next_v, 0.0)


class GreedyQ:
    """The greedy policy of a Q-network over a training task's observations and joint mask."""

    def __init__(self, q_network: nn.Module):
        self.q_network = q_network
        self.device = next(q_network.parameters()).device

    def act(self, task) -> np.ndarray:
        with torch.no_grad():
            q = self.q_network(torch.from_numpy(task.observe()).to(self.device)).cpu().numpy()
        return np.where(task.action_mask(), q, -np.inf).argmax(axis=1)


def greedy_returns(q_network: nn.Module, task, gamma: float | None = None) -> np.ndarray:
    """(B,) discounted returns of greedy rollouts of every episode of ``task`` from its
    current state to its end (``dronelib.env.rollout``)."""
    return rollout(task, GreedyQ(q_network), gamma).returns


# --------------------------------------------------------------------------------- n-step
class NStep:
    """Turns the batched one-step stream into n-step transitions, vectorized over episodes.

    A ring of n slots x num_envs: slot ``t % n`` holds the transition starting at step t (its
    obs, action and discounted reward sum so far). Each step adds ``gamma**lag * r`` to every
    open slot; a slot is emitted when it spans n steps, or earlier when its episode ends (then
    with the shorter return). The bootstrap discount is ``gamma**length``.
    """

    def __init__(self, n: int, gamma: float, num_envs: int, obs_dim: int):
        self.n = n
        self.powers = gamma ** np.arange(n + 1)
        self.obs = np.zeros((n, num_envs, obs_dim), np.float32)
        self.action = np.zeros((n, num_envs), np.int64)
        self.ret = np.zeros((n, num_envs))
        self.open = np.zeros((n, num_envs), bool)
        self.t = 0

    def push(self, obs, action, reward, next_obs, next_mask, terminated, done) -> dict:
        """Add one batched step; returns the transitions completed by it (replay fields)."""
        s = self.t % self.n
        self.obs[s], self.action[s], self.ret[s], self.open[s] = obs, action, 0.0, True
        lag = (self.t - np.arange(self.n)) % self.n  # steps since each slot started
        self.ret += np.where(self.open, self.powers[lag][:, None] * reward, 0.0)
        emit = self.open & ((lag == self.n - 1)[:, None] | done)
        slot, env = np.nonzero(emit)
        self.open &= ~emit
        self.t += 1
        return {
            "obs": self.obs[slot, env],
            "action": self.action[slot, env],
            "reward": self.ret[slot, env],
            "next_obs": next_obs[env],
            "terminated": terminated[env],
            "next_mask": next_mask[env],
            "discount": self.powers[lag[slot] + 1],
        }

    def state_dict(self) -> dict:
        return {k: np.copy(getattr(self, k)) for k in ("obs", "action", "ret", "open", "t")}

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            setattr(self, k, np.array(v, copy=True) if k != "t" else int(v))


# ---------------------------------------------------------------------------------- result
@dataclass
class TrainResult:
    """A finished (or stopped) run: its config, log rows and trained network (eval mode)."""

    config: DQNConfig
    log: list[dict]
    q_network: nn.Module
    wall_s: float
    optimizer_state: dict | None = None
    """The Adam state at the end (``init_state["optimizer"]`` of a follow-up run)."""

    def q_values(self, obs, mask=None) -> np.ndarray:
        """(B, A) Q-values of observations; -inf where ``mask`` is False."""
        device = next(self.q_network.parameters()).device
        with torch.no_grad():
            obs = torch.as_tensor(np.asarray(obs, np.float32), device=device)
            q = self.q_network(obs).cpu().numpy()
        return q if mask is None else np.where(mask, q, -np.inf)

    def greedy_policy(self, obs, mask=None) -> np.ndarray:
        """(B,) greedy actions, over valid actions only when ``mask`` is given."""
        return self.q_values(obs, mask).argmax(axis=1)


# ------------------------------------------------------------------------------- training
def _seeds(seed: int) -> list[int]:
    """Independent seeds for the task, replay, exploration and evaluation."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(4)]


class RunData:
    """Everything of one DQN run but its networks and optimizer: the training task, replay,
    n-step window, exploration, counters and log. ``train`` (one run, ``_Run``) and
    ``learn.stacked`` (many runs in lockstep) build on it, so both draw the same streams from
    the same seed and write the same log rows."""

    def __init__(self, config: DQNConfig, make_task, eval_fn):
        cfg = self.config = config
        self.make_task, self.eval_fn = make_task, eval_fn
        task_seed, replay_seed, explore_seed, self.eval_seed = _seeds(cfg.seed)
        self.task = make_task(seed=task_seed, batch_size=cfg.num_envs)
        if self.task.batch_size != cfg.num_envs:
            raise ValueError(f"make_task gave batch_size {self.task.batch_size}, not num_envs")
        self.obs_dim, self.n_actions = int(self.task.obs_dim), int(self.task.n_actions)
        self.device = torch.device(cfg.device)
        # A task that relabels (DeliveryTask(relabel > 0)) has the replay keep its raw states
        # and turns each sampled batch into network inputs itself.
        self.relabels = float(getattr(self.task, "relabel", 0.0)) > 0
        if self.relabels and cfg.n_step != 1:
            raise ValueError(f"a relabeling task needs n_step=1, got n_step={cfg.n_step}")
        store_dim = int(self.task.state_dim) if self.relabels else self.obs_dim
        self.relabel_rng = np.random.default_rng([cfg.seed, 7])
        kw = dict(n_actions=self.n_actions, store_discount=True, seed=replay_seed)
        if cfg.prioritized:
            expected = cfg.gradient_steps * max(cfg.total_env_steps - cfg.learning_starts, 1)
            self.replay = PrioritizedReplayBuffer(
                cfg.buffer_size,
                (store_dim,),
                alpha=cfg.per_alpha,
                beta0=cfg.per_beta0,
                eps=cfg.per_eps,
                beta_steps=max(expected // cfg.train_every, 1),
                **kw,
            )
        else:
            self.replay = ReplayBuffer(cfg.buffer_size, (store_dim,), **kw)
        self.nstep = NStep(cfg.n_step, cfg.gamma, cfg.num_envs, store_dim)
        self.rng = np.random.default_rng(explore_seed)
        self.obs, self.mask = self.task.observe(), self.task.action_mask()
        self.counters = dict(
            env_steps=0, gradient_steps=0, ticks=0, loss_sum=0.0, loss_count=0,
            return_sum=0.0, return_count=0, episodes=0, next_eval=0,
        )  # fmt: skip
        self.episode_return = np.zeros(cfg.num_envs)
        self.log: list[dict] = []

    def new_network(self, network_fn=None) -> nn.Module:
        """The run's seeded initial network (the global torch generator is left alone):
        ``QNetwork(obs_dim, n_actions, hidden)``, or ``network_fn(obs_dim, n_actions)``."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.config.seed)
            if network_fn is None:
                network = QNetwork(self.obs_dim, self.n_actions, self.config.hidden)
            else:
                network = network_fn(self.obs_dim, self.n_actions)
                if not isinstance(network, nn.Module):
                    raise TypeError(
                        f"network_fn must return a torch.nn.Module, got {type(network).__name__}"
                    )
            return network.to(self.device)

    def epsilon(self) -> float:
        cfg = self.config
        decay = cfg.eps_decay_fraction * cfg.total_env_steps
        frac = 1.0 if decay == 0 else min(1.0, self.counters["env_steps"] / decay)
        return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)

    def step(self, q: np.ndarray) -> None:
        """One batched env step acting on ``q`` (num_envs, n_actions): act, store the completed
        transitions, restart ended episodes."""
        c = self.counters
        actions = select_actions(q, self.mask, self.epsilon(), self.rng)
        stored = self.task.replay_state() if self.relabels else self.obs
        reward, terminated, truncated = self.task.step(actions)
        next_obs, next_mask = self.task.observe(), self.task.action_mask()
        next_stored = self.task.replay_state() if self.relabels else next_obs
        done = terminated | truncated
        batch = self.nstep.push(stored, actions, reward, next_stored, next_mask, terminated, done)
        self.replay.add_batch(**batch)
        self.episode_return += reward
        if done.any():
            c["return_sum"] += float(self.episode_return[done].sum())
            c["return_count"] += int(done.sum())
            c["episodes"] += int(done.sum())
            self.episode_return[done] = 0.0
            self.task.reset(mask=done)
            next_obs, next_mask = self.task.observe(), self.task.action_mask()
        self.obs, self.mask = next_obs, next_mask
        c["env_steps"] += self.config.num_envs

    def due(self) -> int:
        """The gradient steps that the env steps collected since the last call are due."""
        cfg, c = self.config, self.counters
        ticks = c["env_steps"] // cfg.train_every
        due = (ticks - c["ticks"]) * cfg.gradient_steps
        c["ticks"] = ticks
        if c["env_steps"] < cfg.learning_starts or len(self.replay) == 0:
            return 0
        return due

    def sample(self) -> dict:
        """A training batch from the replay (relabeled first, for a relabeling task)."""
        sample = self.replay.sample(self.config.batch_size)
        if self.relabels:
            sample = self.task.prepare_batch(sample, self.relabel_rng)
        return sample

    def log_row(self, q_network: nn.Module, wall_s: float) -> dict:
        """Score ``q_network`` and append the log row (counters since the last row reset)."""
        cfg, c = self.config, self.counters
        q_network.eval()
        eval_return = math.nan
        if cfg.eval_episodes:
            # A fresh task with the same seed: every row is scored on the same starts.
            task = self.make_task(seed=self.eval_seed, batch_size=cfg.eval_episodes)
            eval_return = float(greedy_returns(q_network, task, cfg.gamma).mean())
        extra = {}
        if self.eval_fn is not None:
            with torch.no_grad():
                extra = {k: float(v) for k, v in self.eval_fn(q_network).items()}
        q_network.train()

        def mean(total, count):
            return total / count if count else math.nan

        row = {
            "env_steps": c["env_steps"],
            "gradient_steps": c["gradient_steps"],
            "bellman_updates": c["gradient_steps"] * cfg.batch_size,
            "loss": mean(c["loss_sum"], c["loss_count"]),
            "epsilon": self.epsilon(),
            "eval_return": eval_return,
            "train_return": mean(c["return_sum"], c["return_count"]),
            "episodes": c["episodes"],
            "wall_s": wall_s,
            **extra,
        }
        c["loss_sum"], c["loss_count"], c["return_sum"], c["return_count"] = 0.0, 0, 0.0, 0
        self.log.append(row)
        return row


class _Run(RunData):
    """One training run: ``RunData`` plus its online and target networks and Adam; ``train``
    drives it."""

    def __init__(self, config: DQNConfig, make_task, eval_fn, init_state=None, network_fn=None):
        super().__init__(config, make_task, eval_fn)
        cfg = config
        self.q = self.new_network(network_fn)
        if init_state is not None:  # start from given weights (a curriculum's next level)
            self.q.load_state_dict(init_state["q"])
        self.target = copy.deepcopy(self.q)
        self.target.requires_grad_(False)
        # Only what requires a gradient learns: a network_fn may hold frozen parts (the
        # decomposition under a deep correction).
        self.learned = [p for p in self.q.parameters() if p.requires_grad]
        # A network may add a regularizer of its own outputs to the loss (deep correction's
        # L2 on delta): ``q_and_penalty(obs) -> (Q, penalty or None)``.
        self.q_and_penalty = getattr(self.q, "q_and_penalty", None) or self._unpenalized
        if not self.learned:
            raise ValueError("the Q-network has no parameter that requires a gradient")
        # The fused kernel: about twice as fast as the per-tensor loop for small MLPs.
        self.optimizer = torch.optim.Adam(self.learned, lr=cfg.lr, fused=True)
        if init_state is not None and init_state.get("optimizer") is not None:
            self.optimizer.load_state_dict(init_state["optimizer"])
            for group in self.optimizer.param_groups:
                group["lr"] = cfg.lr  # this run's learning rate, not the saved one
        self.counters["next_checkpoint"] = cfg.checkpoint_every
        self.wall_before = 0.0  # seconds spent before a resume
        self.started = time.perf_counter()

    def _unpenalized(self, obs: torch.Tensor) -> tuple[torch.Tensor, None]:
        return self.q(obs), None

    def collect(self) -> None:
        """One batched env step with the online network's Q-values."""
        with torch.inference_mode():
            q = self.q(torch.from_numpy(self.obs).to(self.device)).cpu().numpy()
        self.step(q)

    def learn(self) -> None:
        """The gradient steps that the env steps collected so far are due."""
        for _ in range(self.due()):
            self.gradient_step()

    def gradient_step(self) -> None:
        cfg, c = self.config, self.counters
        sample = self.sample()
        b = {
            k: torch.from_numpy(np.ascontiguousarray(v)).to(self.device) for k, v in sample.items()
        }
        q_all, penalty = self.q_and_penalty(b["obs"])
        q = q_all.gather(1, b["action"][:, None])[:, 0]
        with torch.no_grad():
            online_next = self.q(b["next_obs"]) if cfg.double_dqn else None
            y = td_target(
                b["reward"],
                b["discount"],
                b["terminated"],
                b["next_mask"],
                self.target(b["next_obs"]),
                online_next,
            )
        # PER importance weights scale each transition's loss (all ones for uniform replay).
        loss = (b["weights"] * F.huber_loss(q, y, reduction="none", delta=cfg.huber_delta)).mean()
        if penalty is not None:
            loss = loss + penalty
        value = loss.item()
        if not math.isfinite(value):
            raise FloatingPointError(
                f"loss is {value} at gradient step {c['gradient_steps'] + 1} "
                f"(env step {c['env_steps']}); lower lr or check the rewards"
            )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.learned, cfg.max_grad_norm)
        self.optimizer.step()
        if cfg.prioritized:
            td = (y - q).detach().abs().cpu().numpy()
            self.replay.update_priorities(b["indices"].cpu().numpy(), td)
        c["gradient_steps"] += 1
        c["loss_sum"] += value
        c["loss_count"] += 1
        if c["gradient_steps"] % cfg.target_update_every == 0:
            with torch.no_grad():
                for t, p in zip(self.target.parameters(), self.q.parameters(), strict=True):
                    t.lerp_(p, cfg.tau)

    # --------------------------------------------------------------------- log rows
    def wall_s(self) -> float:
        return self.wall_before + time.perf_counter() - self.started

    def evaluate(self) -> dict:
        before = time.perf_counter()
        row = self.log_row(self.q, self.wall_s())
        self.started += time.perf_counter() - before  # the clock is training time only
        return row

    # --------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {
            "config": asdict(self.config),
            "q": self.q.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.replay.state_dict(),
            "task": self.task.state_dict(),
            "nstep": self.nstep.state_dict(),
            "rng": self.rng.bit_generator.state,
            "relabel_rng": self.relabel_rng.bit_generator.state,
            "counters": dict(self.counters),
            "episode_return": self.episode_return.copy(),
            "log": [dict(r) for r in self.log],
            "wall_s": self.wall_s(),
        }

    def load_state_dict(self, state: dict) -> None:
        if state["config"] != asdict(self.config):
            raise ValueError("the checkpoint was written by a run with a different DQNConfig")
        self.q.load_state_dict(state["q"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.replay.load_state_dict(state["replay"])
        self.task.load_state_dict(state["task"])
        self.nstep.load_state_dict(state["nstep"])
        self.rng.bit_generator.state = state["rng"]
        if "relabel_rng" in state:  # checkpoints from before relabeling lack it
            self.relabel_rng.bit_generator.state = state["relabel_rng"]
        self.counters = dict(state["counters"])
        self.episode_return = np.array(state["episode_return"], copy=True)
        self.log = [dict(r) for r in state["log"]]
        self.wall_before, self.started = float(state["wall_s"]), time.perf_counter()
        self.obs, self.mask = self.task.observe(), self.task.action_mask()


def _write_log(log_dir: Path, log: list[dict]) -> None:
    """Rows as log.json (NaN as null, strict JSON) and log.csv."""

    def finite(v):
        return None if isinstance(v, float) and not math.isfinite(v) else v

    clean = [{k: finite(v) for k, v in row.items()} for row in log]
    atomic_write(
        log_dir / "log.json", lambda f: f.write(json.dumps(clean, indent=1).encode()), True
    )
    keys = list(dict.fromkeys(k for row in log for k in row))

    def write_csv(f):
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=keys)
        writer.writeheader()
        writer.writerows(log)
        f.write(text.getvalue().encode())

    atomic_write(log_dir / "log.csv", write_csv, binary=True)


FILL_NEW_TENSORS = False
"""``torch.utils.deterministic.fill_uninitialized_memory`` while training (``deterministic``)."""


@contextlib.contextmanager
def deterministic(device: torch.device):
    """While training on CPU (both DQN trainers use it): deterministic torch algorithms
    without their filling of new tensors, and subnormal floats flushed to zero on the calling
    thread (``torch.set_flush_denormal``; off again on exit, torch's default, as torch has no
    way to read the previous setting)."""
    # On CUDA cuBLAS would also need CUBLAS_WORKSPACE_CONFIG set before start-up, so GPU runs
    # are left to the defaults.
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(previous or device.type == "cpu")
    # Deterministic mode also writes NaN into every new tensor (torch.empty and what it
    # allocates for an op's output), so that a read of memory no op wrote shows. No op here
    # reads such memory (the weights and logs are the same bit for bit either way,
    # tests/test_dqn.py), and the fill costs a measurable share of a small network's step.
    fill = torch.utils.deterministic.fill_uninitialized_memory
    torch.utils.deterministic.fill_uninitialized_memory = FILL_NEW_TENSORS
    # Adam's moments of a weight whose gradient stays zero (an input weight of a one-hot
    # feature absent from the batches) decay geometrically into subnormals, which x86 cores
    # compute many times slower (docs/performance.md). A subnormal moment moves no weight (its
    # update is below a float's resolution), so flushing it leaves the runs' weights and logs
    # unchanged; checked bit for bit in tests/test_dqn.py and benchmarks/flush_denormal.py.
    flush = device.type == "cpu" and torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous)
        torch.utils.deterministic.fill_uninitialized_memory = fill
        if flush:
            torch.set_flush_denormal(False)


def train(
    config: DQNConfig,
    make_task,
    eval_fn=None,
    log_dir=None,
    resume: bool = True,
    progress: bool = True,
    stop_after_env_steps: int | None = None,
    init_state: dict | None = None,
    stop_when=None,
    network_fn=None,
) -> TrainResult:
    """Train a DQN on the task that ``make_task(seed=..., batch_size=...)`` builds.

    ``make_task`` is called with keywords, so ``functools.partial(DeliveryTask, config)`` works;
    it builds the training task (``batch_size=num_envs``) and, with the evaluation seed, the
    default evaluation task (``batch_size=eval_episodes``, greedy, mean discounted return).
    Every ``eval_every`` env steps (and at steps 0 and the end) a log row is appended:
    env_steps, gradient_steps, bellman_updates, loss (mean since the last row), epsilon,
    eval_return, train_return (mean undiscounted return of episodes ended since the last row),
    episodes, wall_s (training time: the evaluations are not counted), plus the numbers
    ``eval_fn(q_network)`` returns.

    With ``log_dir``, rows go to ``log.json`` / ``log.csv`` and a checkpoint of the whole run
    to ``checkpoint.pt`` every ``checkpoint_every`` env steps and at the end; ``resume`` picks
    it up and ends bit-identical to an uninterrupted run (only ``wall_s`` differs).
    ``stop_after_env_steps`` simulates a kill: the loop stops there without a checkpoint.
    ``init_state`` starts the network (key ``"q"``: a state_dict) and optionally Adam
    (``"optimizer"``: ``TrainResult.optimizer_state``) from given states instead of the seeded
    init. ``stop_when(row)``, called on every log row, ends the run early when it is true
    (a curriculum's promotion); the final checkpoint is still written. ``network_fn(obs_dim,
    n_actions)`` builds the Q-network instead of ``QNetwork(obs_dim, n_actions, hidden)``
    (under the run's seed); only its parameters that require a gradient are trained, and the
    target is a copy of it (``dronelib.learn.correction`` passes a frozen decomposition plus
    a learned correction).
    Raises FloatingPointError, naming the gradient and env step, on a NaN or infinite loss.
    A checkpoint that does not load (truncated, empty, garbage, or missing part of the run)
    raises ``CorruptFileError`` naming it, and one of another DQNConfig ValueError; both leave
    the file as it is.
    """
    with deterministic(torch.device(config.device)):
        run = _Run(config, make_task, eval_fn, init_state, network_fn)
        path = None
        if log_dir is not None:
            log_dir = Path(log_dir)
            log_dir.mkdir(parents=True, exist_ok=True)
            path = log_dir / CHECKPOINT
            if resume and path.exists():
                _resume(run, path)
        _loop(run, log_dir, path, progress, stop_after_env_steps, stop_when)
    run.q.eval()
    return TrainResult(config, run.log, run.q, run.wall_s(), run.optimizer.state_dict())


def _resume(run: _Run, path: Path) -> None:
    """Load the checkpoint ``path`` into ``run``; the file is only read.

    Raises ``CorruptFileError`` (naming the path) for a file that does not load or does not
    fit the run, and ValueError for a checkpoint of another DQNConfig.
    """
    state = load_torch(path, CHECKPOINT_FILE, keys=_CHECKPOINT_KEYS, hint=CHECKPOINT_HINT)
    if not isinstance(state["config"], dict):
        raise CorruptFileError(path, CHECKPOINT_FILE, "its config is not a dict", CHECKPOINT_HINT)
    if state["config"] != asdict(run.config):
        raise ValueError(
            f"{path} was written by a run with a different DQNConfig; use another log_dir, "
            "or pass resume=False to overwrite it"
        )
    try:
        run.load_state_dict(state)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError) as error:
        reason = f"its state does not fit this run ({type(error).__name__}: {error})"
        raise CorruptFileError(path, CHECKPOINT_FILE, reason, CHECKPOINT_HINT) from error


def _loop(run: _Run, log_dir, path, progress: bool, stop_after, stop_when=None) -> None:
    cfg, c = run.config, run.counters
    bar = tqdm(total=cfg.total_env_steps, initial=c["env_steps"], disable=not progress, unit="step")

    def log_row():
        row = run.evaluate()
        c["next_eval"] = (c["env_steps"] // cfg.eval_every + 1) * cfg.eval_every
        bar.set_postfix(eval_return=f"{row['eval_return']:.3f}", eps=f"{row['epsilon']:.2f}")
        if log_dir is not None:
            _write_log(log_dir, run.log)

    def save():
        atomic_write(path, lambda f: torch.save(run.state_dict(), f), binary=True)

    def stop() -> bool:
        return stop_when is not None and bool(stop_when(run.log[-1]))

    with bar:
        if not run.log:
            log_row()
        stopped = stop()
        while not stopped and c["env_steps"] < cfg.total_env_steps:
            run.collect()
            run.learn()
            bar.update(cfg.num_envs)
            if c["env_steps"] >= c["next_eval"] or c["env_steps"] >= cfg.total_env_steps:
                log_row()
                stopped = stop()
            finished = c["env_steps"] >= cfg.total_env_steps
            if path and cfg.checkpoint_every and c["env_steps"] >= c["next_checkpoint"]:
                every = cfg.checkpoint_every
                c["next_checkpoint"] = (c["env_steps"] // every + 1) * every
                if not finished:  # the final checkpoint follows the loop
                    save()
            if stop_after is not None and c["env_steps"] >= stop_after:
                return
    if path is not None:
        save()
