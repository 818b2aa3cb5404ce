"""Many small DQNs in lockstep: R independent runs of ``dronelib.learn.dqn`` as one batched
computation, in CleanRL style.

The rendezvous sweeps of notebooks 02 and 03 train dozens of tiny MLPs (hidden 16 to 64). One
such run spends its time in Python and in launching tiny kernels, not in arithmetic; stacking R
runs' parameters along a leading run axis lets one kernel do the work of R.

Read top to bottom: what the runs must share, the stacked MLP, one run's own state (task,
replay, n-step, exploration: exactly ``dqn._Run``'s), the stack (parameters, target, Adam), the
loop. One loop iteration is one batched env step of every run (one forward for all R), then
*rounds* of gradient steps: in round k every run with more than k gradient steps due takes one,
all of them in one backward and one fused Adam call (a forward per group of runs that share
double_dqn and huber_delta, batches padded to the group's largest; an Adam call per learning
rate).

Per run, as its own ``DQNConfig`` says: seed (network init, task, replay, exploration,
evaluation), batch_size, buffer_size, learning_starts, train_every, gradient_steps ("epochs"),
target_update_every, tau, double_dqn, huber_delta, max_grad_norm, lr, gamma, n_step, the
epsilon schedule, prioritized with its own per_alpha / per_beta0 / per_eps, eval_every,
eval_episodes. Shared (``SHARED``; a ValueError names the field otherwise): ``hidden`` (one
architecture), ``num_envs`` (the acting forward is one (R, num_envs, obs) batch),
``total_env_steps`` (lockstep: every run takes the same number of loop iterations) and
``device`` (tested on CPU only). The task comes from one ``make_task`` (same obs and action
sizes; relabeling tasks work). What ``train_stacked`` does not offer, as ``dqn.train`` does:
log_dir (log files and checkpoints, so ``checkpoint_every`` is unused, as in ``dqn.train``
without a log_dir), resume, ``init_state``, ``stop_when`` and ``stop_after_env_steps``.

A round's forward, losses, gradients and clipping norm are one call (``fused_round``): a C++
extension that torch compiles on first use, running the ATen ops autograd's backward runs, in
its order and layouts, or autograd itself where the extension cannot build (no compiler or
ninja; a warning says so). Both give the same bits; ``tests/test_stacked.py`` runs every test
with each.

Exactness: on CPU a stack reproduces ``dqn.train`` of each of its configs bit for bit (same
final weights, Adam state and log rows but ``wall_s``; ``tests/test_stacked.py``) wherever MKL
runs the stack's gemms with the rounding of F.linear's. On some CPUs (an AMD EPYC with
AVX-512) it holds for the study's networks (``benchmarks/stacked_dqn.py`` checks their bits)
but small layers come out within float32 rounding only; those tests end as xfails that say
so (``docs/performance.md`` lists where each held). Where it holds, it is because

- the products are ``torch.baddbmm`` over the run axis: MKL runs each run's gemm with the very
  shapes ``F.linear`` gives it alone. A weight whose per-run slice is a whole number of
  vectors (``ALIGN``, below) is kept as W^T, (R, in, out) contiguous, which the gemm reads
  about twice as fast as a transposed view of W, with the same products; its clipping norm is
  taken over a copy in nn.Linear's element order (a sum's rounding depends on its order);
- the runs' draws from uniform replay are each buffer's own (``replay.LockstepIntegers``:
  numpy's method for ``Generator.integers`` on each buffer's stream of random words, for the
  whole group in a few array operations instead of a ~17 us numpy call per run);
- a run whose batch is smaller than its group's is padded with real transitions of its own,
  and its loss is the mean over its own columns only. The padding then gets exactly zero
  gradient, and the weight gradient's sum over the batch (MKL's gemm accumulates the batch in
  order) only adds zeros after the run's own terms;
- per-run losses are row means of (G, B) and gradient norms row norms of each run's slice:
  the same reductions, in the same order, as on one run's own tensors. A round whose
  gradients together have a norm under half the smallest max_grad_norm skips them
  (``_Stack._clips_nothing``): each run's clip would multiply by exactly 1.0, so Adam reads
  the backward's gradients as they are;
- the targets' Q-values of the next states: where the task lists its observations (the
  rendezvous's 625) and every run's target changes rarely enough (``TABLE_WHEN``), the stack
  keeps each run's target Q-values of all of them as a table, recomputed at each target
  update, and gathers from it instead of running the target network. A row of MKL's gemm
  comes out the same bits from a 625-row product as from a 16- or 32-row one; the stack
  checks that on its initial targets for each batch size and otherwise runs the targets.
  Where no run is double DQN and every next action is allowed, td_target's masked max is
  the table's row max (the same values, the same reduction);
- Adam is torch's fused kernel (the call ``torch.optim.Adam(fused=True)`` makes), with a step
  counter per run. One ``Adam`` over the stacked tensors would not do: its step counter (the
  bias correction) is per tensor, so shared by the runs, and a run with no gradient step due in
  a round would still move with its momentum. The kernel's last bits depend on where an
  element sits in the tensor it is given (a vector loop, then a scalar loop over the last
  numel % vector-width elements), so the runs in step share a call on their rows of a tensor
  only where a run's slice is a whole number of vectors (``ALIGN``); the others (the output
  bias) are run by run, and such a weight keeps nn.Linear's layout (the scalar loop would
  take other elements of a W^T). ``tests/test_stacked.py`` fails if every tensor is shared,
  and if every weight is kept as W^T.

The measured choices behind this design, with their A/B figures, are in `docs/performance.md`.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import time
from collections.abc import Callable, Collection, Sequence

import numpy as np
import torch
from torch.optim.adam import adam
from tqdm.auto import tqdm

from dronelib.common.checks import check_type
from dronelib.learn.dqn import (
    DQNConfig,
    QNetwork,
    RunData,
    TrainResult,
    bootstrapped,
    deterministic,
    td_target,
)
from dronelib.learn.fused_round import kernels
from dronelib.learn.replay import LockstepIntegers, ReplayBuffer

SHARED = ("hidden", "num_envs", "total_env_steps", "device")
"""The ``DQNConfig`` fields every run of a stack must share (the module docstring says why)."""

ADAM_BETAS, ADAM_EPS = (0.9, 0.999), 1e-8  # torch.optim.Adam's defaults, which dqn.train uses
ALIGN = 16  # floats: a multiple of every CPU vector width torch's fused Adam loop uses
TABLE_WHEN = 2
"""A stack keeps its targets' Q-values as a table of the task's K observations
(``_Stack._target_table``) only if every run's target_update_every * batch_size is at least
TABLE_WHEN * K: recomputing the table then costs at most 1 / TABLE_WHEN of the target
forwards it saves."""
_BATCH_KEYS = ("obs", "action", "reward", "next_obs", "terminated", "next_mask", "discount")


# ------------------------------------------------------------------------------- configs
def check_stack(configs) -> list[DQNConfig]:
    """``configs`` as a list of DQNConfigs that can train as one stack; a ValueError names the
    first ``SHARED`` field that differs."""
    configs = list(configs)
    if not configs:
        raise ValueError("configs must hold at least one DQNConfig")
    for i, cfg in enumerate(configs):
        check_type(f"configs[{i}]", cfg, DQNConfig)
    first = configs[0]
    for i, cfg in enumerate(configs[1:], 1):
        for name in SHARED:
            if getattr(cfg, name) != getattr(first, name):
                raise ValueError(
                    f"configs[{i}].{name} is {getattr(cfg, name)!r} but configs[0].{name} is "
                    f"{getattr(first, name)!r}: the runs of a stack share {', '.join(SHARED)}"
                )
    return configs


# --------------------------------------------------------------------------- stacked MLP
def stack_networks(
    nets: Sequence[QNetwork], transposed: Collection[int] = ()
) -> list[torch.Tensor]:
    """``[W0, b0, W1, b1, ...]``: each layer's weight (R, out, in) and bias (R, out), slice r a
    copy of ``nets[r]``'s. The layout is nn.Linear's, so slice r is laid out like run r's own
    tensor, but for the weights that ``transposed`` marks (indices into the list), which are
    kept as W^T, (R, in, out) contiguous: the forward's gemm reads a contiguous W^T about twice
    as fast as a transposed view of W (the products are the same bit for bit)."""
    params = []
    for layers in zip(*(net.net[::2] for net in nets), strict=True):  # the Linear layers
        params.append(torch.stack([layer.weight.detach() for layer in layers]))
        params.append(torch.stack([layer.bias.detach() for layer in layers]))
    return [p.mT.contiguous() if i in transposed else p for i, p in enumerate(params)]


def stacked_forward(
    params: Sequence[torch.Tensor], x: torch.Tensor, transposed: Collection[int] = ()
) -> torch.Tensor:
    """(G, B, obs_dim) -> (G, B, n_actions): network g of ``params`` (``stack_networks``,
    with the same ``transposed``) on batch g."""
    n_layers = len(params) // 2
    for i in range(n_layers):
        weight, bias = params[2 * i], params[2 * i + 1]
        # bias + x @ W^T per run, which is what F.linear computes for one run.
        x = torch.baddbmm(bias.unsqueeze(1), x, weight if 2 * i in transposed else weight.mT)
        if i < n_layers - 1:
            x = torch.relu(x)
    return x


def in_linear_order(tensor: torch.Tensor, i: int, transposed: Collection[int]) -> torch.Tensor:
    """Parameter i's ``tensor`` (a run's slice, or rows of them) as nn.Linear lays it out: a
    view, transposed back where ``transposed`` marks it."""
    return tensor.mT if i in transposed else tensor


def copy_into(
    params: Sequence[torch.Tensor], run: int, net: QNetwork, transposed: Collection[int] = ()
) -> QNetwork:
    """Write run ``run``'s slice of stacked ``params`` (``stack_networks``, with the same
    ``transposed``) into the ordinary ``net``."""
    with torch.no_grad():
        for i, (p, q) in enumerate(zip(net.parameters(), params, strict=True)):  # W0, b0, ...
            p.copy_(in_linear_order(q[run], i, transposed))
    return net


# ------------------------------------------------------------------------- one run's state
class _Member(RunData):
    """One run of the stack: ``dqn.RunData`` (the single run's task, replay, exploration and
    log, from the same seeds) and its seeded initial network, which the stack takes over."""

    def __init__(self, config: DQNConfig, make_task, eval_fn):
        super().__init__(config, make_task, eval_fn)
        self.net = self.new_network()

    def collect(self, q: np.ndarray) -> None:
        """One batched env step, acting on ``q`` (num_envs, n_actions) from the stack's forward."""
        self.step(q)

    def evaluate(self, net: QNetwork, wall_s: float) -> dict:
        """A log row, as ``dqn.train`` writes it, of the network ``net``."""
        row = self.log_row(net, wall_s)
        cfg, c = self.config, self.counters
        c["next_eval"] = (c["env_steps"] // cfg.eval_every + 1) * cfg.eval_every
        return row


def _ranges(rows: list[int]) -> list[tuple[int, int]]:
    """Sorted ``rows`` as maximal ``[start, stop)`` ranges of consecutive rows."""
    ranges: list[list[int]] = []
    for r in rows:
        if ranges and ranges[-1][1] == r:
            ranges[-1][1] = r + 1
        else:
            ranges.append([r, r + 1])
    return [(a, b) for a, b in ranges]


def _pad(a: np.ndarray, width: int) -> np.ndarray:
    """``a`` (batch, ...) with copies of its first row appended up to ``width`` rows: real
    transitions (no NaN from an all-False action mask), which no loss or gradient uses (for
    sampled batches; batches gathered from a stack's store pad with slot 0)."""
    if len(a) == width:
        return a
    return np.concatenate([a, np.repeat(a[:1], width - len(a), axis=0)])


def _spans(sizes: list[int]) -> list[tuple[int, int, int]]:
    """``(start, stop, size)`` for each maximal run of equal consecutive ``sizes``."""
    spans, start = [], 0
    for size, run in itertools.groupby(sizes):
        stop = start + len(list(run))
        spans.append((start, stop, size))
        start = stop
    return spans


@dataclasses.dataclass(frozen=True)
class _Layout:
    """A group's rows in a round (``_Stack._layout``): batch sizes and their padded width,
    where the rows are (and views of their parameters), their store positions, the weights
    of a uniform batch (0 on padding), the loss spans, their first rows in the table, and
    whether any has priorities to update."""

    sizes: list[int]
    width: int
    where: slice | torch.Tensor
    online: list[torch.Tensor] | None
    positions: list[int]
    first_slot: np.ndarray
    weights: np.ndarray
    spans: list[int]
    table_row: np.ndarray
    prioritized: bool


class _Stack:
    """The R runs' networks, targets and Adam state as stacked tensors, and the two batched
    computations of the loop: acting for every run, and one gradient round.

    Row order: the runs sorted by (double_dqn, huber_delta), which make a forward group, then
    by (learning_starts, train_every, gradient_steps), which make runs learn in the same
    rounds, then by batch_size: the active runs of a group are then mostly neighbouring rows,
    a slice of the stacked tensors rather than a gather, and runs of one batch size within
    them neighbours too (one loss slice each)."""

    def __init__(self, members: list[_Member]):
        def key(i):
            cfg = members[i].config
            group = (cfg.double_dqn, cfg.huber_delta)
            return (
                *group,
                cfg.learning_starts,
                cfg.train_every,
                cfg.gradient_steps,
                cfg.batch_size,
            )

        self.order = sorted(range(len(members)), key=key)  # row r holds members[order[r]]
        self.members = [members[i] for i in self.order]
        self.device = device = members[0].device
        # Plain tensors: a round differentiates with respect to leaves of its active rows
        # (``gradient_round``), so autograd never builds gradients of the whole stack.
        # Weights kept as W^T (``stack_networks``): those whose per-run slice Adam treats as
        # the run's own tensor wherever the slice sits (ALIGN, below), as the element order
        # differs; their clipping norms are taken over a copy in nn.Linear's order.
        first = list(self.members[0].net.parameters())
        self.transposed = frozenset(
            i for i, p in enumerate(first) if p.dim() == 2 and p.numel() % ALIGN == 0
        )
        self.online = stack_networks([m.net for m in self.members], self.transposed)
        self.ordered = {i: self.online[i].mT.contiguous() for i in self.transposed}  # scratch
        self.forward = functools.partial(stacked_forward, transposed=self.transposed)
        self.is_transposed = [i in self.transposed for i in range(len(self.online))]
        # A round's draws, forward, losses and gradients: the C++ extension's, or numpy's and
        # autograd's (the same bits).
        self.kernels = kernels()
        self.target = [p.clone() for p in self.online]
        # Adam's state as torch keeps it (exp_avg and exp_avg_sq like the parameter, a step
        # count per run), and persistent buffers for the clipped gradients.
        self.exp_avg = [torch.zeros_like(p) for p in self.online]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.online]
        self.grad = [torch.zeros_like(p) for p in self.online]
        self.moments = (self.exp_avg, self.exp_avg_sq)
        # float32, as torch's; one tensor so that a round counts its steps in one op (each
        # Adam call reads a copy: _adam_plan).
        self.steps = torch.zeros(len(members), device=device)
        self.step = list(self.steps)
        # Adam's tensors in torch.optim.adam.adam's argument order. The kernel runs a vector
        # loop over a tensor's elements and a scalar loop over the last numel % vector-width
        # ones, and the two round differently: a run's slice of a stacked tensor goes through
        # the same loops as the run's own tensor only if its numel is a multiple of the vector
        # width (ALIGN covers AVX-512's 16 floats and every narrower width). Runs in step (one lr,
        # one step count) in neighbouring rows share a call on their rows of those tensors;
        # the other tensors (the output bias: n_actions values) go per run.
        self.state = (self.online, self.grad, self.exp_avg, self.exp_avg_sq)
        self.aligned = [p[0].numel() % ALIGN == 0 for p in self.online]
        self.adam_plans: dict[tuple, list] = {}  # a round's pattern -> its calls (_adam_plan)
        self.layouts: dict[tuple[int, ...], _Layout] = {}  # a group's active rows -> _Layout
        self.lr = [m.config.lr for m in self.members]
        self.max_grad_norm = torch.tensor(
            [m.config.max_grad_norm for m in self.members], dtype=torch.float32, device=device
        )
        # Runs with one double_dqn and huber_delta share a forward (no per-run branches); a
        # run's batch is padded to the round's largest (the module docstring says why that is
        # exact).
        self.batch_size = [m.config.batch_size for m in self.members]
        self.groups: dict[tuple, list[int]] = {}
        for r, m in enumerate(self.members):
            cfg = m.config
            self.groups.setdefault((cfg.double_dqn, cfg.huber_delta), []).append(r)
        keys = list(self.groups)
        self.group_of = [
            keys.index((m.config.double_dqn, m.config.huber_delta)) for m in self.members
        ]
        # Below this norm no run's gradients are clipped (``_clips_nothing``).
        self.unclipped_below = 0.5 * min(m.config.max_grad_norm for m in self.members)
        # One replay store per group, (G, largest capacity, ...) per field, each run's buffer
        # keeping its transitions in its own slice: a round gathers the group's batches with
        # one fancy index per field instead of one per run and field plus a stack. Runs that
        # relabel sampled batches (a task of their own per batch) sample run by run.
        self.stores: dict[tuple, tuple[dict, dict]] = {}
        for key, rows in self.groups.items():
            if any(self.members[r].relabels for r in rows):
                continue
            buffers = [self.members[r].replay for r in rows]
            depth = max(b.capacity for b in buffers)
            store = {
                field: np.zeros((len(rows), depth, *a.shape[1:]), a.dtype)
                for field, a in buffers[0].storage.items()
            }
            for g, buffer in enumerate(buffers):
                buffer.adopt_storage({f: a[g, : buffer.capacity] for f, a in store.items()})
            # Flat views (G * depth, ...) and each run's first slot in them: a 1-d take per
            # field gathers 2-3x faster than a 2-d fancy index.
            flat = {f: a.reshape(len(rows) * depth, *a.shape[2:]) for f, a in store.items()}
            # Uniform buffers draw their indices all at once (the same draws, bit for bit).
            uniform = all(type(b) is ReplayBuffer for b in buffers)
            generators = [b.generator for b in buffers]
            lockstep = LockstepIntegers(generators, self.kernels.lemire_draw) if uniform else None
            self.stores[key] = (flat, {r: g for g, r in enumerate(rows)}, depth, lockstep)
        self.table = self._target_table()

    # --------------------------------------------------------------------- target table
    def _target_table(self) -> torch.Tensor | None:
        """(R, K, n_actions): each run's target Q-values of the task's K observations, or None.

        Kept where the task lists its observations (``observation_table`` and
        ``observation_index``, as ``RendezvousTask``), every run refreshes its target rarely
        enough (``TABLE_WHEN``), and a row's Q-values come out the same bits from the table's
        K-row product as from a batch of each batch size the runs use (checked here on the
        initial targets; MKL's gemm computes each row on its own, but that is not promised).
        A round then gathers its next-state values instead of running the target network."""
        tasks = [m.task for m in self.members]
        if not all(hasattr(t, "observation_table") for t in tasks):
            return None
        observations = tasks[0].observation_table()
        if any(not np.array_equal(t.observation_table(), observations) for t in tasks[1:]):
            return None
        K, R = len(observations), len(self.members)
        for m in self.members:
            if m.config.target_update_every * m.config.batch_size < TABLE_WHEN * K:
                return None
        self.observation_index = tasks[0].observation_index
        self.table_input = (
            torch.from_numpy(observations)
            .to(self.device)
            .expand(R, *observations.shape)
            .contiguous()
        )
        table = self._table_of(slice(0, R))
        self.table_max = table.amax(dim=2)  # (R, K): td_target's max where all are allowed
        rng = np.random.default_rng(0)  # not any run's stream
        for width in sorted({m.config.batch_size for m in self.members}):
            rows = torch.from_numpy(rng.choice(K, size=min(width, K), replace=False))
            batch = self.table_input[:, rows]
            with torch.no_grad():
                if not torch.equal(self.forward(self.target, batch), table[:, rows]):
                    return None
        return table

    def _table_of(self, where: slice | torch.Tensor) -> torch.Tensor:
        """The rows ``where``'s target Q-values of every listed observation, (G, K, actions)."""
        target = self._take(self.target, where)
        with torch.no_grad():
            return self.forward(target, self.table_input[: len(target[0])])

    def _refresh_table(self, rows: list[int]) -> None:
        """Recompute the table rows of runs whose target network just changed."""
        where = self._where(rows)
        values = self._table_of(where)
        if isinstance(where, slice):
            self.table[where] = values
            self.table_max[where] = values.amax(dim=2)
        else:
            self.table.index_copy_(0, where, values)
            self.table_max.index_copy_(0, where, values.amax(dim=2))

    # --------------------------------------------------------------------- acting
    def act(self) -> None:
        """One env step of every run: one forward over (R, num_envs, obs_dim)."""
        obs = torch.from_numpy(np.stack([m.obs for m in self.members])).to(self.device)
        with torch.inference_mode():
            q = self.forward(self.online, obs).cpu().numpy()
        for m, q_run in zip(self.members, q, strict=True):
            m.collect(q_run)

    # --------------------------------------------------------------------- learning
    def _where(self, rows: list[int]) -> slice | torch.Tensor:
        """Where ``rows`` are: a slice, or an index when they are not one range."""
        ranges = _ranges(rows)
        if len(ranges) == 1:
            return slice(*ranges[0])
        return torch.tensor(rows, device=self.device)

    @staticmethod
    def _take(tensors, where: slice | torch.Tensor) -> list[torch.Tensor]:
        """The rows ``where`` of each stacked tensor (views of a slice, copies of a gather)."""
        if isinstance(where, slice):
            return [t[where] for t in tensors]
        return [t.index_select(0, where) for t in tensors]

    def gradient_round(self, active: list[int]) -> None:
        """One gradient step of every run in rows ``active`` (sorted; ``dqn._Run.gradient_step``
        for each)."""
        active_set = set(active)
        done = []  # (row, loss, td, indices) per run
        parts = []  # (where, gradients) per group: the rows its gradients belong to
        norms = []  # per group, the norm of its gradients together
        for key, rows in self.groups.items():
            double_dqn, delta = key
            rows = tuple(r for r in rows if r in active_set)
            if not rows:
                continue
            lay = self.layouts.get(rows) or self._layout(key, rows)
            sizes, width = lay.sizes, lay.width
            if key in self.stores:
                # The same draws as each run's own sample(), then one gather per field.
                store, _, depth, lockstep = self.stores[key]
                # Padding: slot 0 of the run's own buffer (a real transition), weight 0.
                if lockstep is not None:
                    bounds = [len(self.members[r].replay) for r in rows]
                    indices = lockstep.draw(lay.positions, sizes, bounds)
                    weights = lay.weights
                    samples = None  # uniform: no priorities to update
                else:
                    samples = [self.members[r].replay.draw(self.batch_size[r]) for r in rows]
                    indices = np.zeros((len(rows), width), np.int64)
                    weights = np.zeros((len(rows), width), np.float32)
                    for g, sample in enumerate(samples):
                        indices[g, : sizes[g]] = sample["indices"]
                        weights[g, : sizes[g]] = sample["weights"]
                indices += lay.first_slot  # slots of the flat store
                arrays = {k: store[k].take(indices, axis=0) for k in _BATCH_KEYS}
                arrays["weights"] = weights
            else:
                samples = [self.members[r].sample() for r in rows]
                arrays = {
                    k: np.stack([_pad(s[k], width) for s in samples])
                    for k in (*_BATCH_KEYS, "weights")
                }
            b = {k: self._tensor(v) for k, v in arrays.items()}
            where = lay.where
            online = lay.online or self._take(self.online, where)  # these rows' gradients only
            with torch.no_grad():
                online_next = self.forward(online, b["next_obs"]) if double_dqn else None
                y = self._td_targets(lay, arrays, b, online_next)
            # Row g is run g's loss, the mean over its own batch (its first batch_size columns:
            # the padding gets no gradient) as in the single run; the gradients are those of
            # the sum of the runs' losses, so each run gets its own loss's.
            *grads, loss, q, norm = self.kernels.loss_and_grads(
                online, self.is_transposed, b["obs"], b["action"], y, b["weights"], delta, lay.spans
            )
            parts.append((where, grads))
            norms.append(norm)
            # |TD errors| for the runs' priorities (uniform replay has none to update).
            td = (y - q).abs().cpu().numpy() if lay.prioritized else None
            for g, (r, value) in enumerate(zip(rows, loss.tolist(), strict=True)):
                if td is None:
                    done.append((r, value, None, None))
                else:
                    done.append((r, value, td[g, : sizes[g]], samples[g]["indices"]))
        for r, value, _, _ in done:
            if not math.isfinite(value):
                c = self.members[r].counters
                raise FloatingPointError(
                    f"run {self.order[r]}: loss is {value} at gradient step "
                    f"{c['gradient_steps'] + 1} (env step {c['env_steps']}); lower lr or check "
                    "the rewards"
                )
        if self._clips_nothing(norms):
            sources = self._as_they_are(parts)
        else:
            for where, part_grads in parts:
                self._clip(where, part_grads)
            sources = {}
        self._adam(active, sources)
        refreshed = []  # rows whose target network changed
        for r, value, td, indices in done:
            m = self.members[r]
            cfg, c = m.config, m.counters
            if cfg.prioritized:
                m.replay.update_priorities(indices, td)
            c["gradient_steps"] += 1
            c["loss_sum"] += value
            c["loss_count"] += 1
            if c["gradient_steps"] % cfg.target_update_every == 0:
                with torch.no_grad():
                    for t, p in zip(self.target, self.online, strict=True):
                        t[r].lerp_(p[r], cfg.tau)
                refreshed.append(r)
        if refreshed and self.table is not None:
            self._refresh_table(sorted(refreshed))

    def _td_targets(self, lay: _Layout, arrays: dict, b: dict, online_next) -> torch.Tensor:
        """``dqn.td_target`` of a group's batches (G, width): from the target table where the
        stack keeps one, else from the target networks (td_target works on (batch, actions):
        the batches go end to end)."""
        G, width = len(lay.sizes), lay.width
        if self.table is not None:
            # Row r's values of observation k are row r * K + k of the flat table.
            slots = self._tensor(self.observation_index(arrays["next_obs"]) + lay.table_row)
            if online_next is None and arrays["next_mask"].all():
                # td_target where every next action is allowed (its where and any are then
                # identities), with max_a Q_target(s', a) from the table's row maxima; the
                # same elementwise ops on (G, width) as on its flat batch.
                next_v = self.table_max.view(-1).index_select(0, slots.view(-1)).view(G, width)
                return bootstrapped(b["reward"], b["discount"], ~b["terminated"], next_v)
            next_q_target = self.table.view(-1, self.table.shape[2]).index_select(0, slots.view(-1))
        else:
            next_q_target = self.forward(self._take(self.target, lay.where), b["next_obs"])
        flat = {k: b[k].flatten(0, 1) for k in ("reward", "discount", "terminated", "next_mask")}
        return td_target(
            flat["reward"],
            flat["discount"],
            flat["terminated"],
            flat["next_mask"],
            next_q_target.reshape(-1, next_q_target.shape[-1]),
            None if online_next is None else online_next.flatten(0, 1),
        ).view(G, width)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        """``array`` as a tensor on the stack's device (sharing its memory on CPU)."""
        tensor = torch.from_numpy(array)
        return tensor if self.device.type == "cpu" else tensor.to(self.device)

    def _layout(self, key: tuple, rows: tuple[int, ...]) -> _Layout:
        """What a round of group ``key`` on ``rows`` needs that depends on the rows alone,
        kept for the next round on them (the rounds of a loop iteration repeat)."""
        sizes = [self.batch_size[r] for r in rows]
        width = max(sizes)
        where = self._where(list(rows))
        depth = self.stores[key][2] if key in self.stores else 0
        position = self.stores[key][1] if key in self.stores else {}
        positions = [position.get(r, 0) for r in rows]
        K = 0 if self.table is None else self.table.shape[1]
        lay = _Layout(
            sizes=sizes,
            width=width,
            where=where,
            # Views of the stacked tensors (which Adam updates in place) stay valid; a gather
            # is a copy, taken afresh each round.
            online=self._take(self.online, where) if isinstance(where, slice) else None,
            positions=positions,
            first_slot=np.array(positions, np.int64)[:, None] * depth,
            weights=(np.arange(width) < np.array(sizes)[:, None]).astype(np.float32),
            spans=[n for span in _spans(sizes) for n in span],
            table_row=np.array(rows, np.int64)[:, None] * K,
            prioritized=any(self.members[r].config.prioritized for r in rows),
        )
        if len(self.layouts) > 4096:  # many patterns of active rows: start afresh
            self.layouts.clear()
        self.layouts[rows] = lay
        return lay

    def _clips_nothing(self, norms: list[torch.Tensor]) -> bool:
        """Whether every run's ``clip_grad_norm_`` would multiply its gradients by exactly 1:
        the norm of the round's gradients together (from each group's norm of its own,
        ``norms``; any order: a bound on each run's norm) is well below the smallest
        max_grad_norm. The factor 2 (``unclipped_below``) covers the rounding of a sum of
        squares in another order (at most about numel * 2**-24 of it), so then each run's own
        norm, as torch sums it, is below its max_grad_norm and torch's clamped coefficient is
        1.0. NaN or inf gradients fail the test (the exact clip)."""
        with torch.no_grad():
            bound = norms[0] if len(norms) == 1 else torch.linalg.vector_norm(torch.stack(norms))
            return bound.item() + 1e-6 <= self.unclipped_below

    def _as_they_are(self, per_part) -> dict[int, tuple[int, list]]:
        """The round's gradients where nothing is clipped (``_clips_nothing``), for Adam:
        {group: (first row, per tensor the group's gradient, or None)} for groups whose rows
        are one range, a tensor's gradient given where Adam takes it as one slice (aligned)
        and it is laid out like the parameter; the others copied into the buffers, unscaled."""
        sources = {}
        with torch.no_grad():
            for where, grads in per_part:
                if not isinstance(where, slice):
                    for buf, g in zip(self.grad, grads, strict=True):
                        buf.index_copy_(0, where, g)
                    continue
                given = []
                for i, (buf, g) in enumerate(zip(self.grad, grads, strict=True)):
                    rows = buf[where]
                    if self.aligned[i] and g.stride() == rows.stride():
                        given.append(g)
                    else:
                        rows.copy_(g)
                        given.append(None)
                sources[self.group_of[where.start]] = (where.start, given)
        return sources

    def _clip(self, where: slice | torch.Tensor, grads) -> None:
        """Per-run ``clip_grad_norm_`` of the rows ``where`` (``_where``): each run's global L2
        norm over its own rows, and the clipped gradients into those rows of the buffers."""
        G = len(grads[0])
        rows = isinstance(where, slice)
        with torch.no_grad():
            # Each gradient in nn.Linear's element order and contiguous, as the run's own, for
            # the norms (a sum's rounding depends on its order): a W^T's transposed into its
            # buffer, a W's (from the backward's bmm, transposed) copied, a bias's as it is.
            ordered = []
            for i, g in enumerate(grads):
                g = in_linear_order(g, i, self.transposed)
                if i in self.transposed and rows:
                    ordered.append(self.ordered[i][where].copy_(g))
                else:
                    ordered.append(g.contiguous())
            # As torch: the norm of each tensor, then the norm of those norms; row g is a run.
            norms = [torch.linalg.vector_norm(o.view(G, -1), 2.0, dim=1) for o in ordered]
            total = torch.linalg.vector_norm(torch.stack(norms, dim=1), 2.0, dim=1)
            # torch writes max_norm / (total + 1e-6), which Python evaluates as this.
            max_norm = self.max_grad_norm[where]
            coef = torch.clamp((total + 1e-6).reciprocal() * max_norm, max=1.0)
            for buf, g in zip(self.grad, grads, strict=True):
                coef_g = coef.view(G, *[1] * (g.dim() - 1))
                if rows:
                    torch.mul(g, coef_g, out=buf[where])  # torch's g.mul_(coef), elementwise
                else:
                    buf.index_copy_(0, where, g * coef_g)

    def _adam_args(self, start: int, stop: int) -> tuple[tuple[list, ...], list]:
        """Rows [start, stop)'s (params, grads, exp_avgs, exp_avg_sqs, steps) for one
        fused Adam call: each aligned tensor's rows as one slice (the runs are in step,
        so row ``start``'s step count is theirs), each other tensor per run; and the aligned
        tensors' (position in the lists, tensor index)."""
        lists: tuple[list, ...] = ([], [], [], [], [])
        slots = []
        for i, aligned in enumerate(self.aligned):
            runs = [slice(start, stop)] if aligned else list(range(start, stop))
            for run in runs:
                if aligned:
                    slots.append((len(lists[0]), i))
                for out, tensors in zip(lists[:4], self.state, strict=True):
                    out.append(tensors[i][run])
                lists[4].append(start if aligned else run)  # the row whose step count it reads
        return lists, slots

    def _adam_plan(self, active: list[int], taken: list[int]) -> list[tuple]:
        """The fused Adam calls of a round on rows ``active`` whose Adam steps so far are
        ``taken``: per learning rate, (lr, the call's five lists, and per range of runs in
        step (``_adam_args``) its first row, group and aligned tensors' (position, index))."""
        by_lr: dict[float, list[int]] = {}
        for r in active:
            by_lr.setdefault(self.lr[r], []).append(r)
        plan = []
        for lr, rows in by_lr.items():
            lists: tuple[list, ...] = ([], [], [], [], [])
            ranges = []
            start = rows[0]  # rows in step and neighbours: one range
            for prev, r in zip(rows, [*rows[1:], None], strict=True):
                if (
                    r is None
                    or r != prev + 1
                    or taken[r] != taken[prev]
                    or self.group_of[r] != self.group_of[prev]
                ):
                    args, slots = self._adam_args(start, prev + 1)
                    offset = len(lists[0])
                    ranges.append(
                        (start, prev + 1, self.group_of[start], [(offset + p, i) for p, i in slots])
                    )
                    for out, arg in zip(lists, args, strict=True):
                        out += arg
                    start = r
            # torch.optim.adam.adam counts each tensor's step itself (+1 per entry), so each
            # entry gets its own step tensor, refilled from its row's count before the call.
            step_rows = torch.tensor(lists[4], dtype=torch.long, device=self.device)
            step_buf = torch.zeros(len(lists[4]), device=self.device)
            lists = (*lists[:4], list(step_buf.unbind()))
            plan.append((lr, lists, ranges, step_rows, step_buf))
        return plan

    def _adam(self, active: list[int], sources: dict[int, tuple[int, list]]) -> None:
        """Adam on the active rows only, each with its own step count: torch's fused kernel,
        one call per learning rate (``_adam_plan`` says on which tensors), reading the
        gradients from the buffers or, for a group in ``sources`` (``_as_they_are``), from
        the round's own gradients."""
        # Adam steps taken so far, one per gradient step (counted after the round). The plan
        # depends on which active neighbours are in step, so that is part of its key.
        taken = [m.counters["gradient_steps"] for m in self.members]
        key = (tuple(active), tuple(taken[a] == taken[b] for a, b in itertools.pairwise(active)))
        plan = self.adam_plans.get(key)
        if plan is None:
            if len(self.adam_plans) > 4096:  # many patterns of active rows: start afresh
                self.adam_plans.clear()
            plan = self.adam_plans[key] = self._adam_plan(active, taken)
        with torch.no_grad():
            for *_, step_rows, step_buf in plan:  # the counts before this step
                torch.index_select(self.steps, 0, step_rows, out=step_buf)
            where = self._where(active)
            if isinstance(where, slice):
                self.steps[where] += 1
            else:
                self.steps.index_add_(0, where, torch.ones(len(active), device=self.device))
            for lr, lists, ranges, *_ in plan:
                grads = lists[1]
                for start, stop, group, slots in ranges:
                    source = sources.get(group)
                    if source is None:
                        continue
                    first, given = source
                    if grads is lists[1]:
                        grads = list(grads)
                    for pos, i in slots:
                        if given[i] is not None:
                            grads[pos] = given[i][start - first : stop - first]
                # What torch.optim.Adam(fused=True).step() calls, with the same arguments.
                adam(
                    lists[0],
                    grads,
                    lists[2],
                    lists[3],
                    [],
                    lists[4],
                    fused=True,
                    amsgrad=False,
                    lr=lr,
                    beta1=ADAM_BETAS[0],
                    beta2=ADAM_BETAS[1],
                    weight_decay=0.0,
                    eps=ADAM_EPS,
                    maximize=False,
                )

    # --------------------------------------------------------------------- results
    def network(self, r: int) -> QNetwork:
        """Row r's ordinary QNetwork (its member's ``net``), holding the run's current weights."""
        return copy_into(self.online, r, self.members[r].net, self.transposed)

    def optimizer_state(self, r: int) -> dict:
        """Row r's Adam state as ``torch.optim.Adam(fused=True).state_dict()`` has it (what
        ``dqn.train``'s ``init_state["optimizer"]`` takes)."""
        net, cfg = self.members[r].net, self.members[r].config
        optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, fused=True)
        if self.step[r].item():  # torch keeps no state for a parameter never stepped
            for i, p in enumerate(net.parameters()):
                moments = (in_linear_order(m[i][r], i, self.transposed) for m in self.moments)
                exp_avg, exp_avg_sq = (
                    m.clone(memory_format=torch.contiguous_format) for m in moments
                )
                optimizer.state[p] = {
                    "step": self.step[r].clone(),
                    "exp_avg": exp_avg,
                    "exp_avg_sq": exp_avg_sq,
                }
        return optimizer.state_dict()


# ------------------------------------------------------------------------------ training
def train_stacked(
    configs: Sequence[DQNConfig],
    make_task,
    eval_fn: Callable | Sequence[Callable | None] | None = None,
    progress: bool = True,
) -> list[TrainResult]:
    """Train one DQN per config, all in lockstep; returns one ``TrainResult`` per config.

    Each result is what ``dqn.train(config, make_task, eval_fn)`` returns (on CPU bit for bit,
    but ``wall_s``): its log rows (the same columns, at the same env steps), its network as an
    ordinary ``QNetwork`` in eval mode and its Adam state. ``wall_s`` (in the rows and the
    result) is the stack's clock: the time since the stack started, shared by its runs.

    ``eval_fn`` is None, one callable for every run, or one callable (or None) per config;
    it is called as ``eval_fn(q_network)`` at each of that run's log rows. The configs must
    share ``SHARED`` (``check_stack``); the module docstring lists what is per run.
    Raises FloatingPointError, naming the run, gradient and env step, on a non-finite loss.
    """
    configs = check_stack(configs)
    if eval_fn is None or callable(eval_fn):
        eval_fns = [eval_fn] * len(configs)
    else:
        eval_fns = list(eval_fn)
        if len(eval_fns) != len(configs):
            raise ValueError(f"eval_fn must be one callable or {len(configs)}, got {len(eval_fns)}")
    first = configs[0]
    with deterministic(torch.device(first.device)):
        members = [_Member(c, make_task, f) for c, f in zip(configs, eval_fns, strict=True)]
        sizes = {(m.obs_dim, m.n_actions) for m in members}
        if len(sizes) > 1:
            raise ValueError(f"the runs' tasks differ in (obs_dim, n_actions): {sorted(sizes)}")
        stack = _Stack(members)
        started = time.perf_counter()

        def log_rows(final: bool) -> None:
            for r, m in enumerate(stack.members):
                if final or m.counters["env_steps"] >= m.counters["next_eval"]:
                    m.evaluate(stack.network(r), time.perf_counter() - started)

        bar = tqdm(total=first.total_env_steps, disable=not progress, unit="step")
        with bar:
            log_rows(final=True)  # the rows at env step 0
            env_steps = 0
            while env_steps < first.total_env_steps:
                stack.act()
                due = [m.due() for m in stack.members]
                for k in range(max(due)):  # round k: every run with more than k steps due
                    stack.gradient_round([r for r, d in enumerate(due) if d > k])
                env_steps += first.num_envs
                bar.update(first.num_envs)
                log_rows(final=env_steps >= first.total_env_steps)
        wall_s = time.perf_counter() - started
        results: list[TrainResult] = [None] * len(members)  # type: ignore[list-item]
        for r, m in enumerate(stack.members):
            state = stack.optimizer_state(r)
            net = stack.network(r).eval()
            results[stack.order[r]] = TrainResult(m.config, m.log, net, wall_s, state)
    return results
