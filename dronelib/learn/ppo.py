"""PPO with action masks for the single drone, on the batched delivery env (beyond the paper).

CleanRL's ``ppo.py`` is the model, read top to bottom: collect ``num_steps`` steps of
``num_envs`` episodes, compute GAE advantages, then ``epochs`` passes of clipped policy-gradient
minibatches. What is particular here:

- **Masks.** Forbidden actions get a logit of ``-1e9`` before the softmax, when acting and in
  the update, so the policy never puts mass on them (a flying drone may not do nothing).
- **Truncation bootstraps, termination does not.** At the horizon the episode is cut, not
  over: the last reward gets ``gamma * V(s_T)`` added (the value of the state it was cut in),
  whereas a delivered or stranded drone's episode ends with value 0.
- **The actor is a ``QNetwork``** (observation -> 5 logits), so its greedy policy (the argmax
  of the allowed logits) is flown, tabulated and evaluated *exactly* by the same code as a DQN's
  (``dronelib.learn.policy``); the critic is a separate MLP.
- **Observation normalisation** (``obs_norm``, off by default): both networks see each input
  slot shifted by its running mean and scaled by its running std (SB3's ``VecNormalize``), with
  the std floored at ``OBS_NORM_MIN_STD`` instead of a clip, so that the map stays affine and is
  folded into the first layer of the networks handed out (``fold_normalisation``): the saved
  actor reads the raw code like any other.
- **A curriculum** (``curriculum``, off by default): the first shares of the run train on the
  easier levels of ``learn.curriculum.level_configs`` (navigate, then deliver without fuel),
  the rest on the problem itself, with the networks, Adam and the schedules carried through.
- **Schedules.** The learning rate and the entropy coefficient fall linearly from their start
  to their end value over the run: a high entropy early keeps exploring the fuel-critical
  detours; a low one late lets the policy commit.

The reward signal is the env's (eq. 19); exact values never enter training. ``eval_fn(actor)``
is called every ``eval_every`` env steps for the log (the study scores the greedy actor exactly
against the optimum there).
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from dronelib.common.checks import (
    check_bool,
    check_float,
    check_hidden,
    check_int,
    check_positive,
    check_tuple,
)
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import SPARSE_KINDS, check_obs, encode, hot_slots, obs_size
from dronelib.env.moves import N_ACTIONS
from dronelib.learn.curriculum import level_configs
from dronelib.learn.dqn import QNetwork

MASKED_LOGIT = -1e9
OBS_NORM_MIN_STD = 0.1
"""Floor of the running std ``obs_norm`` divides by: a slot seen rarely (a one-hot bit that is
almost always 0) is scaled at most 10x, the bound SB3's observation clip puts on it."""


@dataclass(frozen=True)
class PPOConfig:
    """Every knob of a PPO run. The defaults are the study's drone learner: the rollout's
    shape, the epochs, the critic's widths and the learning rate were chosen by
    ``benchmarks/ppo_levers.py`` (the most learnt in a fixed training time, on a tuning seed and
    tuning tasks; ``results/ppo_levers.json``)."""

    seed: int = 0
    """Seeds the networks' init, the env and the action sampling."""
    total_env_steps: int = 80_000_000
    """Env steps to collect (rounded up to whole rollouts of num_envs x num_steps)."""
    num_envs: int = 4096
    """Episodes stepped together."""
    num_steps: int = 8
    """Steps per episode slot in each rollout (the rollout holds num_envs x num_steps)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the actor (and of the critic, unless ``critic_hidden``)."""
    critic_hidden: tuple[int, ...] | None = (64, 64)
    """Hidden widths of the critic; None: ``hidden``. The critic only baselines the advantages
    (the assignment reads a critic fitted to the greedy actor, ``learn.critic``), so a smaller
    one buys update speed."""
    obs: str = "relative"
    """Observation encoding (``dronelib.env.encoders.OBS_KINDS``)."""
    lr: float = 8e-3
    """Adam learning rate at the start."""
    lr_end: float = 1e-4
    """Learning rate at the end (linear decay)."""
    gamma: float = 0.99
    """Discount of returns and advantages."""
    gae_lambda: float = 0.95
    """GAE's lambda."""
    clip: float = 0.2
    """PPO's ratio clip."""
    epochs: int = 2
    """Passes over each rollout."""
    minibatch_size: int = 8192
    """Transitions per gradient step."""
    ent_coef: float = 0.02
    """Entropy bonus at the start."""
    ent_coef_end: float = 0.002
    """Entropy bonus at the end (linear decay)."""
    vf_coef: float = 0.5
    """Weight of the critic's squared error."""
    value_clip: float | None = None
    """Clip each new value to within this of the value it had in the rollout, and take the
    larger of the clipped and unclipped squared errors (the PPO paper's code, CleanRL's
    ``clip_vloss``): the critic cannot jump far from the values that made the advantages. None:
    no clip."""
    max_grad_norm: float = 0.5
    """Clip the gradient's global norm to this."""
    eval_every: int = 1_000_000
    """Env steps between log rows (each row calls eval_fn)."""
    threads: int = 2
    """Torch threads for the run (both cores of the study's machine)."""
    bf16: bool = True
    """Run the networks' matrix products in bfloat16 (``torch.autocast``; weights, Adam and
    the losses stay float32): about 2.5x faster updates on CPUs with AMX or AVX512-BF16."""
    curriculum: tuple[float, ...] | None = None
    """Shares of the run's rollouts spent on the easier levels of
    ``learn.curriculum.level_configs`` (navigate, deliver without fuel), in that order (one or
    two shares, summing below 1), before the rest on the problem itself; None: the problem
    only."""
    obs_norm: bool = False
    """Normalise each input slot by its running mean and std over the observations collected
    so far (module docstring); the networks returned have it folded into their first layer."""
    sparse_input: bool = False
    """Feed both networks the hot slots of their one-hot observation
    (``encoders.hot_slots``, ``QNetwork.forward_slots``): the first layer sums a few weight
    columns instead of a dense product with a mostly-zero code. The same function up to float
    rounding, so a run differs from the dense one in its last bits and then its samples; only
    for ``obs`` in ``encoders.SPARSE_KINDS``."""

    def saved_fields(self) -> dict:
        """The fields a saved run records, and its hash covers (``learn.policy.network_hash``):
        every field, but ``sparse_input`` and ``obs_norm`` only when on, and ``critic_hidden``,
        ``value_clip`` and ``curriculum`` only when not None. Files saved before those fields
        existed are dense, unnormalised, with a critic as wide as the actor, no value clip and no
        curriculum, so a config that asks for that hashes as they do."""
        fields = asdict(self)
        for name in ("sparse_input", "obs_norm"):
            if not fields[name]:
                del fields[name]
        for name in ("critic_hidden", "value_clip", "curriculum"):
            if fields[name] is None:
                del fields[name]
        return fields

    @property
    def critic_widths(self) -> tuple[int, ...]:
        """The critic's hidden widths."""
        return self.hidden if self.critic_hidden is None else self.critic_hidden

    def __post_init__(self):
        for name in "total_env_steps num_envs num_steps epochs eval_every".split():
            check_int(name, getattr(self, name), 1)
        check_int("minibatch_size", self.minibatch_size, 2)  # advantages are normalized
        check_int("seed", self.seed, 0)
        check_int("threads", self.threads, 1)
        check_bool("bf16", self.bf16)
        check_bool("sparse_input", self.sparse_input)
        check_bool("obs_norm", self.obs_norm)
        if self.obs_norm and self.sparse_input:
            raise ValueError("obs_norm needs the dense code: set sparse_input=False")
        if self.curriculum is not None:
            if not isinstance(self.curriculum, (tuple, list)) or len(self.curriculum) not in (1, 2):
                raise ValueError(
                    "curriculum must be None or one or two shares (navigate[, deliver]), "
                    f"got {self.curriculum!r}"
                )
            shares = check_tuple(
                "curriculum", self.curriculum, len(self.curriculum), check_float, 0.0, 1.0
            )
            if sum(shares) >= 1.0:
                raise ValueError(f"curriculum shares must sum below 1, got {shares}")
            object.__setattr__(self, "curriculum", shares)
        object.__setattr__(self, "hidden", check_hidden("hidden", self.hidden))
        if self.critic_hidden is not None:
            widths = check_hidden("critic_hidden", self.critic_hidden)
            object.__setattr__(self, "critic_hidden", widths)
        check_obs(self.obs)
        if self.sparse_input and self.obs not in SPARSE_KINDS:
            raise ValueError(
                f"sparse_input needs obs in {SPARSE_KINDS} (a one-hot code), got {self.obs!r}"
            )
        for name in ("lr", "lr_end", "clip", "max_grad_norm"):
            check_positive(name, getattr(self, name))
        if self.value_clip is not None:
            check_positive("value_clip", self.value_clip)
        for name in ("gamma", "gae_lambda"):
            check_float(name, getattr(self, name), 0.0, 1.0)
        for name in ("ent_coef", "ent_coef_end", "vf_coef"):
            check_float(name, getattr(self, name), 0.0, float("inf"))
        if self.minibatch_size > self.num_envs * self.num_steps:
            raise ValueError(
                f"minibatch_size must be <= num_envs * num_steps "
                f"({self.num_envs * self.num_steps}), got {self.minibatch_size}"
            )


@dataclass
class PPOResult:
    """A finished run: the greedy actor (eval mode), the critic, the log and the wall time."""

    config: PPOConfig
    actor: nn.Module
    critic: nn.Module
    log: list[dict]
    wall_s: float


def _critic(obs_dim: int, hidden: tuple[int, ...]) -> nn.Module:
    return QNetwork(obs_dim, 1, hidden)


def masked_logits(
    actor: nn.Module, obs: torch.Tensor, mask: torch.Tensor, sparse: bool = False
) -> torch.Tensor:
    """The actor's float32 logits with forbidden actions pushed to ``MASKED_LOGIT``
    (``sparse``: ``obs`` holds hot slots, read by ``QNetwork.forward_slots``)."""
    return _forward(actor, obs, sparse).float().masked_fill(~mask, MASKED_LOGIT)


def _forward(net: nn.Module, obs: torch.Tensor, sparse: bool) -> torch.Tensor:
    return net.forward_slots(obs) if sparse else net(obs)


def fold_normalisation(net: QNetwork, mean: torch.Tensor, std: torch.Tensor) -> QNetwork:
    """A copy of ``net`` that reads the raw code ``x`` as ``net`` reads ``(x - mean) / std``:
    the first layer's weight scaled by ``1 / std`` per input, its bias shifted by the scaled
    weight times ``mean``. Exact up to float rounding, since the normalisation is affine."""
    folded = copy.deepcopy(net)
    first = folded.net[0]
    with torch.no_grad():
        first.weight.div_(std.to(first.weight.dtype)[None])
        first.bias.sub_(first.weight @ mean.to(first.weight.dtype))
    return folded


class _RunningNorm:
    """Running mean and std of each input slot over every observation seen (float64 sums)."""

    def __init__(self, width: int):
        self.count = 0
        self.total = torch.zeros(width, dtype=torch.float64)
        self.squares = torch.zeros(width, dtype=torch.float64)
        self.mean, self.std = torch.zeros(width), torch.ones(width)

    def add(self, obs: torch.Tensor) -> None:
        """Count a batch of raw observations; the mean and std used change only at
        ``refresh``, so a rollout and its update see one normalisation."""
        x = obs.reshape(-1, obs.shape[-1]).double()
        self.count += x.shape[0]
        self.total += x.sum(0)
        self.squares += x.square().sum(0)

    def refresh(self) -> None:
        mean = self.total / self.count
        var = (self.squares / self.count - mean.square()).clamp_min(0.0)
        self.mean = mean.float()
        self.std = var.sqrt().clamp_min(OBS_NORM_MIN_STD).float()

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.mean) / self.std


def _levels(cfg: PPOConfig, delivery: DeliveryConfig) -> list[tuple[DeliveryConfig, float]]:
    """(problem, share of the rollouts done when it starts) of each level, the problem last."""
    if cfg.curriculum is None:
        return [(delivery, 0.0)]
    easy = level_configs(delivery)[: len(cfg.curriculum)]
    starts = np.concatenate([[0.0], np.cumsum(cfg.curriculum)])
    return [*zip(easy, starts[:-1], strict=True), (delivery, float(starts[-1]))]


class _Rollout:
    """The batched env with auto-reset, its observations and masks, seen as PPO needs them."""

    def __init__(self, delivery: DeliveryConfig, config: PPOConfig, seed: int):
        self.env = DeliveryEnv(delivery.with_(n_agents=1), config.num_envs, seed)
        g = delivery.grid
        self.shape = (g.width, g.height, delivery.f_max)
        self.obs_kind = config.obs
        self.sparse = config.sparse_input

    def encode(self, state: np.ndarray) -> np.ndarray:
        """The networks' input: the observation code, or its hot slots."""
        if self.sparse:
            return hot_slots(state, self.obs_kind, *self.shape)
        return encode(state, self.obs_kind, *self.shape)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        return self.encode(self.env.state()[:, 0]), self.env.action_mask()[:, 0]

    def step(self, actions: np.ndarray):
        """Step every episode; ended ones restart. Returns reward, terminated, truncated and
        the observations of the states the truncated episodes were cut in (before restart)."""
        reward, terminated, truncated, _ = self.env.step(actions[:, None])
        cut_obs = None
        if truncated.any():
            cut_obs = self.encode(self.env.state()[truncated, 0])
        ended = terminated | truncated
        if ended.any():
            self.env.reset(mask=ended, observe=False)
        return reward, terminated, truncated, cut_obs


def train_ppo(
    config: PPOConfig, delivery: DeliveryConfig | None = None, eval_fn=None, progress=True
) -> PPOResult:
    """Train the drone policy with masked PPO on ``delivery`` (one drone; default 10x10).

    Log rows (at step 0, every ``eval_every`` env steps and at the end): ``env_steps``,
    ``updates`` (gradient steps), ``samples`` (gradient steps x minibatch), ``lr``,
    ``ent_coef``, ``entropy``, ``approx_kl``, ``value_loss``, ``train_return`` (mean
    undiscounted return of the episodes ended since the last row), ``wall_s`` (training only,
    evaluation excluded), and whatever ``eval_fn(actor)`` returns.
    """
    cfg = config
    delivery = DeliveryConfig() if delivery is None else delivery
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg, delivery, eval_fn, progress)
    finally:
        torch.set_num_threads(previous_threads)


def _train(cfg: PPOConfig, delivery: DeliveryConfig, eval_fn, progress) -> PPOResult:
    levels = _levels(cfg, delivery)
    # Children 0 and 1 are the same however many are spawned: runs without a curriculum keep
    # their seeds, and each easier level steps its own env stream.
    seeds = np.random.SeedSequence(cfg.seed).spawn(2 + len(levels) - 1)
    env_seed = int(seeds[0].generate_state(1)[0])
    level_seeds = [*(int(s.generate_state(1)[0]) for s in seeds[2:]), env_seed]
    torch_gen = torch.Generator().manual_seed(int(seeds[1].generate_state(1)[0]))
    g = delivery.grid
    obs_dim = obs_size(cfg.obs, g.width, g.height, delivery.f_max)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        actor = QNetwork(obs_dim, N_ACTIONS, cfg.hidden)
        critic = _critic(obs_dim, cfg.critic_widths)
    params = [*actor.parameters(), *critic.parameters()]
    optimizer = torch.optim.Adam(params, lr=cfg.lr, eps=1e-5)
    level = 0
    rollout = _Rollout(levels[0][0], cfg, level_seeds[0])
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16)

    n, t_len = cfg.num_envs, cfg.num_steps
    batch = n * t_len
    iterations = -(-cfg.total_env_steps // batch)
    total = iterations * batch
    sparse = cfg.sparse_input
    width = rollout.encode(np.zeros((1, 7), np.int64)).shape[1]  # obs_dim, or the hot slots
    obs_buf = torch.zeros((t_len, n, width), dtype=torch.long if sparse else torch.float32)
    mask_buf = torch.zeros((t_len, n, N_ACTIONS), dtype=torch.bool)
    act_buf = torch.zeros((t_len, n), dtype=torch.long)
    logp_buf = torch.zeros((t_len, n))
    val_buf = torch.zeros((t_len, n))
    rew_buf = torch.zeros((t_len, n))
    end_buf = torch.zeros((t_len, n))  # 1 where the episode ended (either way) after step t

    log: list[dict] = []
    counters = {"env_steps": 0, "updates": 0}
    episode_return = np.zeros(n)
    finished: list[float] = []
    stats = {"entropy": float("nan"), "approx_kl": float("nan"), "value_loss": float("nan")}
    train_s, started = 0.0, time.perf_counter()
    norm = _RunningNorm(width) if cfg.obs_norm else None

    def seen(obs: torch.Tensor) -> torch.Tensor:
        """What the networks read: the code, normalised under ``obs_norm``."""
        return obs if norm is None else norm(obs)

    def handed_out(net: QNetwork) -> QNetwork:
        """``net`` as others use it, on the raw code (the normalisation folded in)."""
        return net if norm is None else fold_normalisation(net, norm.mean, norm.std)

    def log_row(lr: float, ent: float):
        row = {
            **counters,
            "samples": counters["updates"] * cfg.minibatch_size,
            "lr": lr,
            "ent_coef": ent,
            **stats,
            "train_return": float(np.mean(finished)) if finished else float("nan"),
            "wall_s": train_s,
            **({"level": level} if cfg.curriculum is not None else {}),
        }
        finished.clear()
        if eval_fn is not None:
            actor.eval()
            row.update(eval_fn(handed_out(actor)))
            actor.train()
        log.append(row)
        return row

    next_eval = 0
    obs_np, mask_np = rollout.observe()
    bar = tqdm(total=total, disable=not progress, unit="step", desc="PPO")
    for it in range(iterations):
        frac = it / iterations
        lr = cfg.lr + frac * (cfg.lr_end - cfg.lr)
        ent = cfg.ent_coef + frac * (cfg.ent_coef_end - cfg.ent_coef)
        if counters["env_steps"] >= next_eval:
            train_s += time.perf_counter() - started
            log_row(lr, ent)
            started = time.perf_counter()
            next_eval += cfg.eval_every
        if level + 1 < len(levels) and it >= levels[level + 1][1] * iterations:
            # The next level, after the last row of the one before: a fresh batch of its
            # episodes; the networks, Adam and the schedules carry on.
            level += 1
            rollout = _Rollout(levels[level][0], cfg, level_seeds[level])
            obs_np, mask_np = rollout.observe()
            episode_return[:] = 0.0
        for group in optimizer.param_groups:
            group["lr"] = lr

        # ---------------------------------------------------------------- collect a rollout
        with torch.no_grad(), autocast:
            for t in range(t_len):
                obs = torch.from_numpy(obs_np)
                if norm is not None:
                    norm.add(obs)
                obs = seen(obs)
                mask = torch.from_numpy(mask_np)
                logits = masked_logits(actor, obs, mask, sparse)
                # Sampling from the softmax with the run's own generator (reproducible).
                action = torch.multinomial(torch.softmax(logits, 1), 1, generator=torch_gen)[:, 0]
                obs_buf[t], mask_buf[t], act_buf[t] = obs, mask, action
                logp_buf[t] = torch.log_softmax(logits, 1).gather(1, action[:, None])[:, 0]
                val_buf[t] = _forward(critic, obs, sparse)[:, 0].float()
                reward, terminated, truncated, cut_obs = rollout.step(action.numpy())
                reward = torch.from_numpy(reward).float()
                if cut_obs is not None:
                    # Cut at the horizon, not over: bootstrap from the state it was cut in.
                    cut = seen(torch.from_numpy(cut_obs))
                    cut_value = _forward(critic, cut, sparse)[:, 0].float()
                    reward[torch.from_numpy(truncated)] += cfg.gamma * cut_value
                rew_buf[t] = reward
                ended = terminated | truncated
                end_buf[t] = torch.from_numpy(ended).float()
                episode_return += reward.numpy()
                finished.extend(episode_return[ended].tolist())
                episode_return[ended] = 0.0
                obs_np, mask_np = rollout.observe()
            next_value = _forward(critic, seen(torch.from_numpy(obs_np)), sparse)[:, 0].float()
            # GAE: the value after an ended episode is the new episode's, so it is cut.
            adv = torch.zeros((t_len, n))
            last = torch.zeros(n)
            for t in reversed(range(t_len)):
                nxt = next_value if t == t_len - 1 else val_buf[t + 1]
                live = 1.0 - end_buf[t]
                delta = rew_buf[t] + cfg.gamma * nxt * live - val_buf[t]
                last = delta + cfg.gamma * cfg.gae_lambda * live * last
                adv[t] = last
            ret = adv + val_buf
        counters["env_steps"] += batch

        # ------------------------------------------------------------------------- update
        b_obs, b_mask = obs_buf.reshape(batch, -1), mask_buf.reshape(batch, -1)
        b_act, b_logp = act_buf.reshape(-1), logp_buf.reshape(-1)
        b_adv, b_ret, b_val = adv.reshape(-1), ret.reshape(-1), val_buf.reshape(-1)
        kls, ents, vls = [], [], []
        for _ in range(cfg.epochs):
            order = torch.randperm(batch, generator=torch_gen)
            for lo in range(0, batch - cfg.minibatch_size + 1, cfg.minibatch_size):
                idx = order[lo : lo + cfg.minibatch_size]
                with autocast:
                    logits = masked_logits(actor, b_obs[idx], b_mask[idx], sparse)
                    values = _forward(critic, b_obs[idx], sparse)[:, 0].float()
                logp_all = torch.log_softmax(logits, 1)
                logp = logp_all.gather(1, b_act[idx, None])[:, 0]
                ratio = torch.exp(logp - b_logp[idx])
                a = b_adv[idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - cfg.clip, 1 + cfg.clip))
                probs = logp_all.exp()
                # Masked actions have probability 0: their -1e9 logits add nothing here.
                entropy = -(probs * logp_all.clamp_min(-1e4)).sum(1)
                v_err = (values - b_ret[idx]).pow(2)
                if cfg.value_clip is not None:
                    old = b_val[idx]
                    clipped = old + (values - old).clamp(-cfg.value_clip, cfg.value_clip)
                    v_err = torch.max(v_err, (clipped - b_ret[idx]).pow(2))
                v_loss = v_err.mean()
                loss = pg_loss.mean() - ent * entropy.mean() + cfg.vf_coef * v_loss
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                optimizer.step()
                counters["updates"] += 1
                with torch.no_grad():
                    kls.append(float(((ratio - 1) - torch.log(ratio)).mean()))
                    ents.append(float(entropy.mean()))
                    vls.append(float(v_loss))
        stats = {
            "entropy": float(np.mean(ents)),
            "approx_kl": float(np.mean(kls)),
            "value_loss": float(np.mean(vls)),
        }
        if norm is not None:
            norm.refresh()  # the next rollout sees the statistics of every one so far
        if not np.isfinite(stats["value_loss"]):
            raise FloatingPointError(f"PPO loss is not finite at env step {counters['env_steps']}")
        bar.update(batch)
    bar.close()
    train_s += time.perf_counter() - started
    started = time.perf_counter()
    log_row(cfg.lr_end, cfg.ent_coef_end)
    actor.eval()
    critic.eval()
    return PPOResult(cfg, handed_out(actor), handed_out(critic), log, train_s)
