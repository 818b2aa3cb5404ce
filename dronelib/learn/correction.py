"""Utility decomposition with deep correction (paper Section 5.3, eqs. 23-34; Bouton et al.,
"Utility decomposition with deep corrections", AAMAS 2018).

The method, for n drones that each carry their own packet:

- **Decomposition** (``DecomposedQ``). The joint observation is the concatenation of the n
  single-drone observations (``learn.tasks.DeliveryTask``). A frozen single-drone network maps
  each to ``Q_i(s_i, .)`` (5 values); a drone that is done (delivered, or out of fuel) has
  ``Q_i = 0``, its exact value. The n x 5 table is broadcast to every joint action
  ``a = sum_i a_i 5**i`` at once (``joint_q``): ``Q_lo(s, a) = sum_i Q_i(s_i, a_i)`` (eq. 24) or
  ``min_i`` over the drones still flying (eq. 25).
- **Correction** (``CorrectedQ``). ``Q(s, a) = Q_lo(s, a) + weight * delta(s, a; theta)``
  (eq. 26). ``delta`` is an MLP over the joint observation with one output per joint action; its
  last layer starts at zero, so at step 0 the greedy policy is exactly the decomposed one.
- **Training** (``train_correction``): ``learn.dqn.train`` on the joint task, DQN with
  prioritized replay (eqs. 27-34). The target is ``r + gamma * Q(s', a')`` with the full
  ``Q = Q_lo + weight * delta`` of the target network (``a'`` its online argmax, double DQN), so
  what delta has to learn is the frozen decomposition's own Bellman residual. Only ``delta``'s
  parameters require a gradient; invalid joint actions (any drone's mask) are masked when acting
  and in the target's max (``learn.dqn``). ``method="joint"`` trains a plain ``QNetwork`` on the
  same joint task from scratch: the baseline of the paper's Fig. 12b. ``train_corrections``
  trains several such runs (seeds, bases) in lockstep (``learn.stacked``, ``delta`` as the
  stack's MLP beside ``Q_lo`` read from the observations): the same runs to float rounding.

Choices, against Bouton et al. (AAMAS 2018) and their DeepCorrections.jl
    - **Delta is regularised.** Their loss is DQN's plain Huber TD loss on
      ``q_lo + q_corr`` (their additive correction takes a weight but does not use it), with
      PER at beta 0.4; their perfect-``Q_lo`` test (value iteration's Q on a grid world) asserts
      only a mean return >= 0. Here the TD residual of the joint transitions
      (sd about 0.2 with an exact base, from the 20% drift outcomes) is far larger than the
      gaps between a drone's best and second-best move (median 0.035), so an unpenalised
      delta drifts and flips greedy joint actions even on an exact base. An L2 penalty on
      delta's outputs (``delta_l2``, ``CorrectedQ``) keeps delta at 0 unless the TD error asks
      for more; notebook 04 chooses its coefficient by an ablation on tuning seeds and shows
      the oracle (an exact base) beside every real base.
    - **A trust region on the greedy action** (``TrustRegionPolicy``,
      ``CorrectionConfig.margin``). Theirs acts by the plain argmax of ``q_lo + q_corr``. Here
      the scored policy keeps the decomposition's greedy joint action unless the corrected
      value of another beats it by more than a margin: a flip the correction is not sure of
      costs more than it gains when the gaps are this small. Notebook 04 chooses the margin
      with the L2 coefficient (0, the plain argmax, is one of the choices) and also logs the
      plain greedy policy of every run.
    - **PER with beta = 1 from the start.** With beta < 1 the largest TD errors, the drift
      outcomes, which are negative, are over-weighted: delta at the greedy actions drifts below
      0, and the rows of joint actions never tried (still 0) win the argmax. Full importance
      weights remove that bias and keep the paper's prioritized replay.
    - **Weight 1 and lr 1e-5.** With Adam, weight and lr are not interchangeable: Adam strips
      the gradient's scale, so the hidden layers move at about lr whatever the weight; a small
      weight with their lr 1e-4 collapses fastest here. Notebook 04 keeps an lr 1e-4 curve as
      an ablation.
    - **The kept network is chosen on validation tasks** (``CorrectionConfig.validation_tasks``).
      DeepCorrections.jl keeps the best-evaluated network, scored on the tasks it reports.
      Here every log row also scores fixed validation tasks of another seed, with the same
      draws at every row. Row 0 (``delta = 0``, the decomposition itself) is kept unless a later
      row beats it there with a paired gain (the same tasks, row minus row 0) whose whole 95%
      interval lies above 0; of such rows the best, and the first on a tie, is kept
      (``keep="paired"``; ``"best"`` keeps the best row however small its lead). A noisy row
      cannot then replace a base it does not improve, which is what guards an exact base.
      The evaluation tasks then score that network without having chosen it. The last network
      is logged beside it, and with ``validation_tasks=0`` the last network is kept.

Why it can only repair: the drones do not interact and rewards add up, so for fixed tasks the
exact joint ``Q*`` is exactly ``sum_i Q_i*``; the sum fusion is exact when each ``Q_i`` is. What
the correction can learn is the single-drone network's own error.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dronelib.common.checks import (
    check_choice,
    check_finite,
    check_float,
    check_int,
    check_type,
)
from dronelib.common.io import to_jsonable
from dronelib.common.stats import mean_ci95
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import check_obs, obs_size, onehot_sizes
from dronelib.env.moves import N_ACTIONS, NOOP
from dronelib.learn.dqn import DQNConfig, QNetwork, train
from dronelib.learn.exact_q import TabularQ
from dronelib.learn.policy import JointQPolicy, QPolicy, greedy_policy_values
from dronelib.learn.stacked import ResidualParts, train_stacked
from dronelib.learn.tasks import DeliveryTask
from dronelib.solve.taskset import TaskSet

FUSIONS = ("sum", "min")
"""Utility fusions: eq. 24 (sum over drones) and eq. 25 (min over drones)."""
METHODS = ("correction", "joint")
"""``train_correction``'s methods: deep correction on a frozen decomposition, or joint DQN from
scratch (the baseline)."""
KEEP_RULES = ("paired", "best")
"""How the validation tasks choose a run's kept network (``CorrectionConfig.keep``)."""
EVAL_SEED = 20_241_104
"""Seed of the fixed joint evaluation tasks."""
VALIDATION_SEED = 20_241_105
"""Seed of the fixed joint validation tasks, which choose the kept network."""


# -------------------------------------------------------------------------- pure pieces
def joint_q(per_drone: torch.Tensor, fusion: str = "sum") -> torch.Tensor:
    """(B, 5**n) joint Q-values from (B, n, 5) per-drone ones, every joint action at once.

    Joint action ``a = sum_i a_i 5**i`` (``learn.tasks.joint_action_digits``) is drone i doing
    ``a_i``. ``fusion`` "sum" adds over drones (eq. 24), "min" takes the smallest (eq. 25).
    The table grows one drone at a time by broadcasting, drone i's five values against the
    5**i of drones 0..i-1, so drone i's action becomes the index's digit i; the sum runs over
    the drones in order, ``((Q_0 + Q_1) + Q_2) + ...``. (A gather of the (B, 5**n, n) table and
    a reduction over its last axis would build the same numbers 7-80x slower.)
    """
    check_choice("fusion", fusion, FUSIONS)
    if per_drone.ndim != 3 or per_drone.shape[2] != N_ACTIONS:
        raise ValueError(f"per_drone must have shape (B, n, {N_ACTIONS}), got {per_drone.shape}")
    combine = torch.add if fusion == "sum" else torch.minimum
    b, n = per_drone.shape[:2]
    table = per_drone[:, 0]
    for i in range(1, n):  # n is a handful of drones; each step is one batched op
        table = combine(table[:, None, :], per_drone[:, i, :, None]).reshape(b, -1)
    return table


def done_drones(obs: np.ndarray | torch.Tensor, kind: str, width: int, height: int, f_max: int):
    """(..., n) bool: the drones whose (..., n, d) observation chunks say they are done
    (delivered, or out of fuel: fuel 0 only happens off a fuel station), read back from the
    encoding ``kind`` (``env.encoders``)."""
    check_obs(kind)
    if kind == "raw":
        return (obs[..., 2] == 0) | (obs[..., 5] < 0)
    sizes = onehot_sizes(width, height, f_max)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    fuel_zero = obs[..., int(starts[2])] > 0.5  # slot 0 of the fuel block
    delivered = obs[..., int(starts[5] + sizes[5] - 1)] > 0.5  # the dx block's sentinel slot
    return fuel_zero | delivered


# ------------------------------------------------------------------------------ networks
class DecomposedQ(nn.Module):
    """``Q_lo`` of n drones from one frozen single-drone network (see the module docstring).

    ``single`` maps one drone's observation (``obs_size(obs, W, H, F)`` floats) to 5 Q-values.
    It is frozen here (``requires_grad=False``, kept in eval mode).

    Being frozen, it is never copied: ``copy.deepcopy`` of a network holding it (DQN's target
    network) shares it. In training its values come with the observations
    (``BaseValuedTask``, read by ``split``), so it runs once per observed state.
    """

    def __init__(self, single: nn.Module, config: DeliveryConfig, obs: str, fusion: str = "sum"):
        super().__init__()
        check_type("single", single, nn.Module)
        check_type("config", config, DeliveryConfig)
        self.obs = check_obs(obs)
        self.fusion = check_choice("fusion", fusion, FUSIONS)
        g = config.grid
        self.shape = (g.width, g.height, config.f_max)
        self.n_agents = config.n_agents
        self.per_drone_dim = obs_size(obs, *self.shape)
        self.single = single
        self.single.requires_grad_(False)
        self.single.eval()

    def __deepcopy__(self, memo):
        return self

    def train(self, mode: bool = True):
        super().train(mode)
        self.single.eval()  # frozen: never back in training mode
        return self

    def per_drone_q(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, n, 5) ``Q_i(s_i, .)`` (0 for drones that are done) and the (B, n) done flags."""
        b = obs.shape[0]
        chunks = obs.reshape(b, self.n_agents, self.per_drone_dim)
        q = self.single(chunks.reshape(-1, self.per_drone_dim)).reshape(b, self.n_agents, -1)
        done = done_drones(chunks, self.obs, *self.shape)
        return q.masked_fill(done[..., None], 0.0), done

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, 5**n) ``Q_lo`` of (B, n * d) joint observations."""
        return self.fuse(*self.per_drone_q(obs))

    def fuse(self, q: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        """(B, 5**n) ``Q_lo`` from the (B, n, 5) per-drone values and the (B, n) done flags."""
        if self.fusion == "sum":
            return joint_q(q, "sum")
        # A drone that is done takes no part in the min (it cannot limit the joint value);
        # when all are done the joint value is 0.
        joint = joint_q(q.masked_fill(done[..., None], torch.inf), "min")
        return joint.masked_fill(done.all(dim=1, keepdim=True), 0.0)

    @property
    def raw_dim(self) -> int:
        """Floats of a joint observation: n drones' encodings."""
        return self.n_agents * self.per_drone_dim

    def split(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Q_lo, joint observation)`` of a batch of joint observations, or of observations
        that carry the base's per-drone values (``BaseValuedTask``): those are read, not
        recomputed."""
        if obs.shape[-1] == self.raw_dim:
            return self(obs), obs
        return self.split_carried(obs)

    @property
    def carried_key(self) -> tuple:
        """What ``split_carried`` depends on: two bases with equal keys split alike."""
        return (self.fusion, self.obs, self.shape, self.n_agents)

    def split_carried(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``split`` of observations that carry the base's values (``BaseValuedTask``): a
        function of the observation alone, the base network never runs (so the runs of a
        stack on different bases of one ``carried_key`` share one call)."""
        if obs.shape[-1] != self.raw_dim + self.n_agents * N_ACTIONS:
            raise ValueError(
                f"a joint observation has {self.raw_dim} floats ({self.n_agents} drones), or "
                f"{self.raw_dim + self.n_agents * N_ACTIONS} with the base's values; got "
                f"{obs.shape[-1]}"
            )
        raw = obs[:, : self.raw_dim]
        q = obs[:, self.raw_dim :].reshape(len(obs), self.n_agents, N_ACTIONS)
        chunks = raw.reshape(len(obs), self.n_agents, self.per_drone_dim)
        return self.fuse(q, done_drones(chunks, self.obs, *self.shape)), raw


class BaseValuedTask(DeliveryTask):
    """The joint delivery task (``learn.tasks.DeliveryTask``) whose observations also carry the
    frozen base's per-drone values: ``[joint observation, Q_1(s_1, .), ..., Q_n(s_n, .)]``
    (0 for a drone that is done), ``n * d + 5n`` floats.

    Why: the base never changes, so its values of a state are computed once, when the state is
    observed, and the replay keeps them beside it. A gradient step then reads ``Q_lo`` of its
    batch's states and next states (``DecomposedQ.split``) instead of running the base on them
    again; with replay ratio r each stored state is read about r times (about 30 in notebook
    04). The numbers are the same base outputs, computed in other batches.
    """

    def __init__(self, config, batch_size: int, seed, obs: str, decomposed: DecomposedQ):
        super().__init__(config, batch_size, seed, obs=obs)
        check_type("decomposed", decomposed, DecomposedQ)
        if decomposed.raw_dim != self.obs_dim:
            raise ValueError(
                f"decomposed reads {decomposed.raw_dim}-float joint observations; this task "
                f"gives {self.obs_dim}"
            )
        self.decomposed = decomposed
        self.obs_dim = self.obs_dim + config.n_agents * N_ACTIONS

    def observe(self) -> np.ndarray:
        joint = super().observe()
        with torch.inference_mode():
            q, _ = self.decomposed.per_drone_q(torch.from_numpy(joint))
        values = q.reshape(len(joint), -1).numpy().astype(joint.dtype, copy=False)
        return np.concatenate([joint, values], axis=1)


def correction_network(obs_dim: int, n_actions: int, hidden: tuple[int, ...]) -> QNetwork:
    """The correction ``delta``: an MLP whose last layer is zero, so ``delta = 0`` at init."""
    net = QNetwork(obs_dim, n_actions, hidden)
    last = net.net[-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return net


class CorrectedQ(nn.Module):
    """``Q(s, a) = Q_lo(s, a) + weight * delta(s, a)`` (eq. 26); only ``delta`` learns.

    ``delta_l2`` > 0 adds ``delta_l2 * sum_a delta(s, a)**2``, averaged over the batch's
    states, to the TD loss (``q_and_penalty``, which ``learn.dqn`` calls when a network has
    it): delta stays at 0 wherever the data does not ask for more, so the decomposition is kept
    unless the TD error says otherwise. The sum over the 5**n joint actions gives every joint
    action the same pull towards 0 whatever the number of drones; a mean over them would weaken
    the penalty 5**n-fold (125-fold with 3 drones, 3125-fold with 5), while each state's TD
    error still lands on one action.
    """

    def __init__(
        self, decomposed: DecomposedQ, delta: nn.Module, weight: float = 1.0, delta_l2=0.0
    ):
        super().__init__()
        check_type("decomposed", decomposed, DecomposedQ)
        check_type("delta", delta, nn.Module)
        self.decomposed = decomposed
        self.delta = delta
        self.weight = check_finite("weight", weight)
        self.delta_l2 = check_finite("delta_l2", check_float("delta_l2", delta_l2, 0, math.inf))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``Q`` of joint observations, or of ``BaseValuedTask`` observations (which carry
        ``Q_lo``'s per-drone values; delta reads the joint observation either way)."""
        with torch.no_grad():
            low, joint = self.decomposed.split(obs)
        return low + self.weight * self.delta(joint)

    def delta_is_zero(self) -> bool:
        """Whether delta's output is exactly 0 for every input, as at init (``delta`` a
        ``QNetwork`` whose last layer is zero): ``Q`` is then the decomposition itself, the
        same network whatever delta's hidden layers, so its scores are the decomposition's."""
        if not isinstance(self.delta, QNetwork):
            return False
        last = self.delta.net[-1]
        return not (bool(last.weight.any()) or bool(last.bias.any()))

    def residual_parts(self) -> ResidualParts:
        """The parts ``learn.stacked`` trains: ``delta`` as the MLP, beside ``Q_lo`` read from
        the observations of a ``BaseValuedTask``."""
        return ResidualParts(
            mlp=self.delta,
            split=self.decomposed.split_carried,
            split_key=self.decomposed.carried_key,
            weight=self.weight,
            output_l2=self.delta_l2,
        )

    def q_and_penalty(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``forward(obs)`` and the L2 penalty on delta's outputs (None when ``delta_l2`` is 0),
        from one pass through delta."""
        with torch.no_grad():
            low, joint = self.decomposed.split(obs)
        delta = self.delta(joint)
        penalty = self.delta_l2 * delta.square().sum(dim=1).mean() if self.delta_l2 > 0 else None
        return low + self.weight * delta, penalty


class TrustRegionPolicy(JointQPolicy):
    """The corrected network's greedy policy held to a trust region around the decomposition:
    it leaves the decomposition's own greedy joint action ``a_lo = argmax Q_lo`` only for an
    action whose corrected value beats ``Q(s, a_lo)`` by more than ``margin``.

    Why: the correction's errors (the TD noise it is fitted on is several times the gap
    between a drone's best and second-best move) flip greedy joint actions wherever ``delta``
    moves by more than the gap; a flip the correction is not sure of is worth less than the
    decomposition's action. ``margin = 0`` is the plain greedy policy of ``Q`` (ties to
    ``a_lo``). Only allowed joint actions are taken.
    """

    def __init__(self, q_network: CorrectedQ, config: DeliveryConfig, obs: str, margin: float):
        check_type("q_network", q_network, CorrectedQ)
        super().__init__(q_network, config, obs)
        self.margin = check_finite("margin", check_float("margin", margin, 0, math.inf))
        self.decomposition = JointQPolicy(q_network.decomposed, config, obs)

    def act(self, env) -> np.ndarray:
        live = np.flatnonzero(env.active().any(axis=1))  # as JointQPolicy.act: the rest wait
        actions = np.full((env.batch_size, env.n_agents), NOOP, np.int64)
        if live.size:
            full = self.q_values(env, live)  # masked: -inf where not allowed
            a_lo = self.decomposition.q_values(env, live).argmax(axis=1)
            a_hi = full.argmax(axis=1)
            rows = np.arange(len(live))
            leave = full[rows, a_hi] - full[rows, a_lo] > self.margin
            actions[live] = self.digits[np.where(leave, a_hi, a_lo)]
        return actions


def corrected_policy(q_network: nn.Module, config: DeliveryConfig, obs: str, margin: float = 0.0):
    """The policy a correction run is scored by: ``TrustRegionPolicy`` for ``margin > 0``, the
    plain greedy ``JointQPolicy`` otherwise (and for the joint baseline, which has no base)."""
    if margin > 0:
        return TrustRegionPolicy(q_network, config, obs, margin)
    return JointQPolicy(q_network, config, obs)


def margin_key(margin: float) -> str:
    """The log key of the ratio scored under trust-region ``margin`` (``CorrectionConfig``)."""
    return f"ratio_to_optimum_margin_{margin:g}"


# ------------------------------------------------------------------------------ training
CORRECTION_DQN = DQNConfig(
    total_env_steps=200_000,
    num_envs=64,
    hidden=(256, 256),
    lr=1e-5,
    batch_size=64,
    buffer_size=100_000,
    learning_starts=2_000,
    train_every=4,
    gradient_steps=1,
    target_update_every=500,
    double_dqn=True,
    prioritized=True,
    per_alpha=0.6,
    per_beta0=1.0,
    eps_start=0.1,
    eps_end=0.02,
    eps_decay_fraction=0.3,
    eval_every=20_000,
    eval_episodes=0,
)
"""The learner of the correction (module docstring, "Choices"): double DQN with prioritized
replay whose importance weights are full from the start (beta = 1), little exploration, since
the decomposition is a good policy to start from, and lr 1e-5. The joint baseline uses
``JOINT_DQN``."""

DELTA_L2 = 0.01
"""The default L2 coefficient on delta's outputs (per joint action, ``CorrectedQ``); notebook
04 chooses the one it reports by an ablation on tuning seeds (``study.correction.DELTA_L2_SPACE``).
"""

JOINT_DQN = dataclasses.replace(CORRECTION_DQN, lr=5e-4, eps_start=1.0, eps_end=0.05, per_beta0=0.4)
"""The joint DQN+PER baseline from scratch: the same budget, a from-scratch learning rate, full
exploration and PER's usual annealed beta."""


@dataclass(frozen=True)
class CorrectionConfig:
    """One deep-correction (or joint-DQN) run on n drones (``train_correction``)."""

    map: str = "delivery_10x10"
    """Template name or map text (``env.maps``)."""
    n_agents: int = 3
    """Drones; the joint problem has 5**n_agents actions."""
    method: str = "correction"
    """"correction": ``CorrectedQ`` on the frozen single-drone network; "joint": a plain
    ``QNetwork`` from scratch on the same joint problem (the baseline)."""
    fusion: str = "sum"
    """Utility fusion of the decomposition (``FUSIONS``)."""
    weight: float = 1.0
    """Weight of the correction in ``Q = Q_lo + weight * delta``."""
    delta_l2: float = DELTA_L2
    """Coefficient of the L2 penalty on delta's outputs (``CorrectedQ``; 0: none)."""
    margin: float = 0.0
    """Trust region of the scored policy (``TrustRegionPolicy``): the corrected greedy action
    replaces the decomposition's only where its corrected value is higher by more than this;
    0: the plain greedy policy of ``Q``."""
    margins: tuple[float, ...] = ()
    """Further trust-region margins the final network is also scored with, under
    ``margin_key(m)`` in the kept network's log row (the margin's ablation: one trained network,
    several policies, on the same tasks and draws)."""
    obs: str = "relative"
    """Observation encoding of each drone (the single-drone network's)."""
    dqn: DQNConfig = CORRECTION_DQN
    """The learner; ``hidden`` is delta's (or the joint network's) hidden layers."""
    eval_tasks: int = 200
    """Fixed joint tasks every log row scores the greedy joint policy on."""
    eval_seed: int = EVAL_SEED
    """Seed of those tasks."""
    validation_tasks: int = 0
    """Fixed joint tasks of seed ``validation_seed`` that every log row also scores
    (``validation_ratio_to_optimum``, its paired gain over row 0 ``validation_gain`` and that
    gain's 95% lower bound ``validation_gain_lo``), to choose the kept network by ``keep``
    (module docstring). 0: the last network is kept."""
    validation_seed: int = VALIDATION_SEED
    """Seed of the validation tasks; it must differ from ``eval_seed``."""
    keep: str = "paired"
    """How the validation tasks choose the kept network: ``"paired"``, row 0 unless a row's
    paired gain over it has a 95% lower bound above 0 (then the best such row); ``"best"``,
    the best row (row 0 only when nothing beats it, by however little). The earliest on a tie."""

    def __post_init__(self):
        check_type("map", self.map, str)
        check_int("n_agents", self.n_agents, 1)
        check_choice("method", self.method, METHODS)
        check_choice("keep", self.keep, KEEP_RULES)
        check_choice("fusion", self.fusion, FUSIONS)
        object.__setattr__(self, "weight", check_finite("weight", self.weight))
        bounded = check_float("delta_l2", self.delta_l2, 0, math.inf)
        object.__setattr__(self, "delta_l2", check_finite("delta_l2", bounded))
        object.__setattr__(
            self, "margin", check_finite("margin", check_float("margin", self.margin, 0, math.inf))
        )
        if not isinstance(self.margins, tuple | list):
            raise TypeError(f"margins must be a tuple of floats >= 0, got {self.margins!r}")
        margins = tuple(
            check_finite("margins", check_float("margins", m, 0, math.inf)) for m in self.margins
        )
        object.__setattr__(self, "margins", margins)
        if self.method == "joint" and (self.margin > 0 or margins):
            raise ValueError("margin and margins need a decomposition: method='joint' has none")
        check_obs(self.obs)
        check_type("dqn", self.dqn, DQNConfig)
        check_int("eval_tasks", self.eval_tasks, 1)
        check_int("eval_seed", self.eval_seed, 0)
        check_int("validation_tasks", self.validation_tasks, 0)
        check_int("validation_seed", self.validation_seed, 0)
        if self.validation_tasks and self.validation_seed == self.eval_seed:
            raise ValueError(
                f"validation_seed must differ from eval_seed ({self.eval_seed}): the tasks that "
                "choose the kept network must not be the ones that score it"
            )
        self.delivery()  # the map and n_agents must make a valid problem

    def delivery(self) -> DeliveryConfig:
        """The joint delivery problem."""
        return DeliveryConfig(self.map, n_agents=self.n_agents)

    def with_(self, **changes) -> CorrectionConfig:
        """A copy with some fields changed; ``dqn`` may be a dict of DQNConfig changes."""
        if isinstance(changes.get("dqn"), dict):
            changes["dqn"] = dataclasses.replace(self.dqn, **changes["dqn"])
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return to_jsonable(dataclasses.asdict(self))


@functools.lru_cache(maxsize=16)
def evaluation_tasks(delivery: DeliveryConfig, n_tasks: int, seed: int) -> TaskSet:
    """The fixed joint tasks a run's log rows score on (evaluation or validation tasks). Their
    exact optimum is solved once per process: the runs of one sweep worker share them
    (``TaskSet.rollout`` always starts them afresh, with the same draws)."""
    return TaskSet(delivery, n_tasks, seed=seed)


def decomposition_scores(single: nn.Module, config: CorrectionConfig, tasks: TaskSet) -> dict:
    """The decomposition alone (every drone flies the single-drone network's greedy policy) on
    ``tasks``: its exact value (the sum over drones of each drone's exact greedy value,
    ``learn.policy.greedy_policy_values``) and its rollouts, both as fractions of the exact joint
    optimum. With the sum fusion this is the greedy policy of ``Q_lo``, i.e. ``delta = 0``."""
    joint = config.delivery()
    one = joint.with_(n_agents=1)
    env = tasks.reset()
    values = greedy_policy_values(
        single, one, env.cell, env.task_packet, env.task_dest, config.obs
    ).sum(axis=1)
    optimum = float(tasks.values.mean())
    rollouts = tasks.evaluate(QPolicy(single, joint, config.obs), optimal=False)
    return {
        "exact_value_mean": float(values.mean()),
        "exact_ratio_to_optimum": float(values.mean()) / optimum,
        "rollout_ratio_to_optimum": rollouts["ratio_to_optimum"],
        "optimum_mean": optimum,
    }


def frozen_base(config: CorrectionConfig, single: nn.Module) -> DecomposedQ:
    """The decomposition of ``config``'s drones on a frozen copy of ``single`` (a copy: freezing
    it must not touch the caller's network)."""
    return DecomposedQ(copy.deepcopy(single).cpu(), config.delivery(), config.obs, config.fusion)


def network_factory(config: CorrectionConfig, single: nn.Module | None, base=None):
    """``network_fn(obs_dim, n_actions)`` for ``learn.dqn.train``: the corrected network on
    ``base`` (``frozen_base(config, single)`` when None), or a plain ``QNetwork`` for the joint
    baseline. Delta reads the joint observation, also when the task's observations carry the
    base's values (``BaseValuedTask``)."""
    if config.method == "joint":
        return None
    if single is None:
        raise ValueError("method='correction' needs the single-drone network (single=...)")

    def build(obs_dim: int, n_actions: int) -> CorrectedQ:
        frozen = frozen_base(config, single) if base is None else base
        delta = correction_network(frozen.raw_dim, n_actions, config.dqn.hidden)
        return CorrectedQ(frozen, delta, config.weight, config.delta_l2)

    return build


def _check_single(config: CorrectionConfig, single: nn.Module | None) -> None:
    """A ValueError unless ``single`` fits ``config`` (one drone's observation to 5 values)."""
    if single is not None:
        check_type("single", single, nn.Module)
        delivery = config.delivery()
        g = delivery.grid
        expected = obs_size(config.obs, g.width, g.height, delivery.f_max)
        if isinstance(single, TabularQ):
            if single.obs_dim != expected:
                raise ValueError(
                    f"single is a TabularQ of {single.obs_dim}-float {single.obs!r} "
                    f"observations; this run needs {config.obs!r} ones ({expected} floats on "
                    f"{g.width}x{g.height})"
                )
        elif (linear := [m for m in single.modules() if isinstance(m, nn.Linear)]) and (
            linear[0].in_features != expected or linear[-1].out_features != N_ACTIONS
        ):
            first, last = linear[0], linear[-1]
            raise ValueError(
                f"single must map one drone's {config.obs!r} observation ({expected} floats on "
                f"{g.width}x{g.height}) to {N_ACTIONS} Q-values, got {first.in_features} -> "
                f"{last.out_features}"
            )
    if config.method == "correction" and single is None:
        raise ValueError("method='correction' needs the single-drone network (single=...)")


class _CorrectionRun:
    """One run's pieces around its DQN (``train_correction``, ``train_corrections``): the task
    and network factories, the log rows' scoring with the choice of the kept network, and the
    result."""

    def __init__(self, config: CorrectionConfig, single, decomposition: dict | None):
        check_type("config", config, CorrectionConfig)
        _check_single(config, single)
        if decomposition is not None:
            check_type("decomposition", decomposition, dict)
        self.config, self.single, self.decomposition = config, single, decomposition
        self.delivery = delivery = config.delivery()
        self.tasks = evaluation_tasks(delivery, config.eval_tasks, config.eval_seed)
        self.validation = None
        if config.validation_tasks:
            self.validation = evaluation_tasks(
                delivery, config.validation_tasks, config.validation_seed
            )
        self.kept = {"row": -1, "score": -math.inf, "state": None, "first_returns": None}
        self.rows_scored = 0
        # The rollouts of the network while delta is exactly 0 (row 0): the decomposition's
        # own, so runs on one base share them (``train_corrections`` hands them one dict).
        self.start_rollouts: dict = {}
        if config.method == "joint":
            self.make_task = functools.partial(DeliveryTask, delivery, obs=config.obs)
            self.network_fn = None
        else:
            # One frozen base for the task, which puts its values into the observations the
            # replay keeps, and for the network, which reads them back.
            base = frozen_base(config, single)
            self.make_task = functools.partial(
                BaseValuedTask, delivery, obs=config.obs, decomposed=base
            )
            self.network_fn = network_factory(config, single, base)

    def _once_at_start(self, q_network, key: tuple, compute):
        """``compute()``, or while delta is exactly 0 what it gave the first run on this base
        (``start_rollouts``): the policy is then the decomposition's, whatever the run."""
        if not (isinstance(q_network, CorrectedQ) and q_network.delta_is_zero()):
            return compute()
        if key not in self.start_rollouts:
            self.start_rollouts[key] = compute()
        return self.start_rollouts[key]

    def scores(self, q_network, margin) -> dict:
        """``TaskSet.evaluate`` of the corrected policy under ``margin`` on the evaluation
        tasks."""

        def evaluate():
            policy = corrected_policy(q_network, self.delivery, self.config.obs, margin)
            return self.tasks.evaluate(policy, optimal=False)

        return dict(self._once_at_start(q_network, ("evaluation", margin), evaluate))

    def validation_returns(self, q_network, margin) -> np.ndarray:
        """(B,) returns of the corrected policy under ``margin`` on the validation tasks."""

        def returns():
            policy = corrected_policy(q_network, self.delivery, self.config.obs, margin)
            return self.validation.rollout(policy).returns

        return self._once_at_start(q_network, ("validation", margin), returns)

    def eval_fn(self, q_network) -> dict:
        """One log row's scores; with validation tasks it also keeps the row's network when
        the keep rule prefers it."""
        config, validation, kept = self.config, self.validation, self.kept
        row = self.scores(q_network, config.margin)
        out = {k: row[k] for k in ("ratio_to_optimum", "return_mean", "success_rate")}
        if validation is not None:
            returns = self.validation_returns(q_network, config.margin)
            score = float(returns.mean()) / float(validation.values.mean())
            out["validation_ratio_to_optimum"] = score
            if self.rows_scored == 0:
                kept["first_returns"] = returns
            # The paired gain over row 0 on the same tasks and draws; under keep="paired" a
            # later row is kept only when its whole 95% interval lies above 0, so noise cannot
            # replace the start.
            gain, lo, _ = mean_ci95((returns - kept["first_returns"]) / validation.values.mean())
            out["validation_gain"], out["validation_gain_lo"] = gain, lo
            beats_start = lo > 0 if config.keep == "paired" else True
            if self.rows_scored == 0 or (beats_start and score > kept["score"]):
                state = {k: v.detach().clone() for k, v in q_network.state_dict().items()}
                kept.update(row=self.rows_scored, score=score, state=state)
        self.rows_scored += 1
        return out

    def result(self, trained) -> dict:
        """``train_correction``'s result from the run's ``TrainResult``."""
        config = self.config
        network = trained.q_network
        if self.validation is None:
            kept_row = len(trained.log) - 1
        else:
            kept_row = self.kept["row"]
            network.load_state_dict(self.kept["state"])
        with torch.no_grad():  # the margins' ablation: the kept network under other policies
            for margin in config.margins:
                score = self.scores(network, margin)["ratio_to_optimum"]
                trained.log[kept_row][margin_key(margin)] = score
        decomposition = self.decomposition
        if config.method == "correction" and decomposition is None:
            decomposition = decomposition_scores(self.single, config, self.tasks)
        final = trained.log[-1]
        state = network.state_dict()
        return {
            "log": trained.log,
            "wall_s": trained.wall_s,
            "final": final,
            "kept_row": kept_row,
            "kept": trained.log[kept_row],
            "decomposition": decomposition if config.method == "correction" else None,
            "bellman_updates": int(final["bellman_updates"]),
            "state_dict": {k: v.detach().cpu() for k, v in state.items()},
        }


def train_correction(
    config: CorrectionConfig,
    single: nn.Module | None = None,
    progress: bool = False,
    decomposition: dict | None = None,
) -> dict:
    """Train one run of ``config`` (its ``dqn.seed`` is the run's seed) and score it.

    ``single``: the frozen single-drone network (``method="correction"``). Every log row adds
    ``ratio_to_optimum`` (greedy joint rollouts on ``eval_tasks`` fixed tasks, the same random
    draws at every row, over their exact joint optimum), ``return_mean`` and ``success_rate``,
    and with ``validation_tasks`` the same ratio on the validation tasks
    (``validation_ratio_to_optimum``). ``decomposition``: ``decomposition_scores(single,
    config, evaluation_tasks(config.delivery(), config.eval_tasks, config.eval_seed))`` when
    the caller already has it (the runs on one base share it); computed here when None.

    Returns ``log``, ``wall_s`` (training seconds, evaluations excluded), ``final`` (the last
    row), ``kept_row`` (the index of the kept network's row: row 0 or the best row whose paired
    gain over it on the validation tasks is above 0 at 95%, or the last without them), ``kept``
    (that row), ``decomposition`` (None for the joint baseline), ``bellman_updates`` (of the
    last row) and the kept network's ``state_dict``.
    """
    run = _CorrectionRun(config, single, decomposition)
    trained = train(
        config.dqn, run.make_task, eval_fn=run.eval_fn, progress=progress, network_fn=run.network_fn
    )
    return run.result(trained)


def train_corrections(configs, singles, progress: bool = False, decompositions=None) -> list[dict]:
    """``[train_correction(c, s, decomposition=d) for ...]``, the runs trained in lockstep
    (``learn.stacked.train_stacked``): within its contract, the same runs to float rounding
    over a short run and statistically over a long one, for a fraction of the time (one
    batched step serves every run). Each run's ``wall_s`` is the stack's training clock.

    ``singles``: one base per config (None for the joint baseline); ``decompositions``: None,
    or one ``decomposition_scores`` dict (or None) per config. The configs' DQNs must share
    ``learn.stacked.SHARED``, and be all corrections on bases of one fusion, encoding and
    map, or all joint baselines. Runs whose base is one object (the same entry of ``singles``)
    and that score on the same tasks roll out their start once: delta is 0 there, so each
    such run's policy is the decomposition's.
    """
    configs, singles = list(configs), list(singles)
    decompositions = [None] * len(configs) if decompositions is None else list(decompositions)
    if not len(configs) == len(singles) == len(decompositions):
        raise ValueError(
            f"train_corrections needs one single (and decomposition) per config, got "
            f"{len(configs)} configs, {len(singles)} singles, {len(decompositions)} decompositions"
        )
    runs = [
        _CorrectionRun(c, s, d) for c, s, d in zip(configs, singles, decompositions, strict=True)
    ]
    # Runs on one base object and scoring problem roll their start (delta = 0) out once.
    start_rollouts: dict = {}
    for run, single in zip(runs, singles, strict=True):
        if single is not None:
            c = run.config
            key = (id(single), c.delivery(), c.obs, c.fusion, c.eval_tasks, c.eval_seed)
            key += (c.validation_tasks, c.validation_seed)
            run.start_rollouts = start_rollouts.setdefault(key, {})
    trained = train_stacked(
        [c.dqn for c in configs],
        [r.make_task for r in runs],
        eval_fn=[r.eval_fn for r in runs],
        progress=progress,
        network_fn=[r.network_fn for r in runs],
    )
    return [run.result(t) for run, t in zip(runs, trained, strict=True)]
