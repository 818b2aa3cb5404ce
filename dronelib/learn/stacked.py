"""Many small DQNs in lockstep: R independent runs of ``dronelib.learn.dqn`` as one batched
computation, in CleanRL style.

The rendezvous sweeps of notebooks 02 and 03 train dozens of tiny MLPs (hidden 16 to 64). One
such run spends its time in Python and in launching tiny kernels, not in arithmetic; stacking R
runs' parameters along a leading run axis lets one kernel do the work of R.

Read top to bottom: what the runs must share, the stacked MLP, one run's own state (task,
replay, n-step, exploration: exactly ``dqn.RunData``'s), a group of runs that learn in the
same rounds (parameters, target, Adam), the loop. One loop iteration is one batched env step of
every run, then *rounds* of gradient steps: in round k every run with more than k gradient
steps due takes one.

**Groups.** Runs with the same learning rate and schedule (``learning_starts``,
``train_every``, ``gradient_steps``) always take their gradient steps in the same rounds, so a
group keeps their parameters as stacked leaf tensors (``stack_networks``) under one public
``torch.optim.Adam``: Adam's step count, kept per tensor, is then each run's own. Within a
group everything else may differ per run: seed, batch_size (batches padded to the group's
largest, the padding weighted 0), buffer_size, target_update_every, tau, double_dqn,
huber_delta, max_grad_norm (each run clipped by its own global norm), gamma, n_step, the
epsilon schedule, prioritized replay with its own alpha / beta0 / eps, eval_every and
eval_episodes. Shared by the whole stack (``SHARED``; a ValueError names the field otherwise):
``hidden`` (one architecture), ``num_envs`` (the acting batch), ``total_env_steps`` (every run
takes the same number of loop iterations) and ``device``. The tasks come from one
``make_task`` or one per run (same obs and action sizes; relabeling tasks work). What
``train_stacked`` does not offer, as ``dqn.train`` does: ``log_dir`` (log files, checkpoints,
resume), ``init_state``, ``stop_when`` and ``stop_after_env_steps``.

**Residual networks.** A ``network_fn`` may build, instead of a ``QNetwork``, a network
``Q(s, .) = prior(s) + weight * mlp(x(s))`` whose only learned part is the ``QNetwork`` ``mlp``
(deep correction: the frozen decomposition plus ``delta``). It says so by a
``residual_parts()`` method (``ResidualParts``): the stack learns the runs' MLPs as one
stacked MLP, computes ``prior`` and ``x`` of a whole round's batch in one ``split`` call, and
adds each run's L2 penalty on the MLP's outputs to its loss, as ``dqn.train`` adds a network's
``q_and_penalty``.

**Where the time goes.** A round is a handful of batched ops whatever R: each run's draws
(a uniform run draws all of an env step's batches in one ``Generator.integers`` call, the
same stream as one call per batch), one ``take`` per replay field from the group's stacked
store, ``torch.baddbmm`` forwards, autograd's backward, per-run norms and one fused Adam step.
Where the task lists its observations (``observation_table``: the rendezvous's 625) and every
run's target changes rarely enough (``TABLE_WHEN``), a group keeps its targets' Q-values of
all of them as a table, refreshed at each target update, instead of running the target
networks each round. The measured levers are in ``docs/performance.md``.

**Contract.** Each run is ``dqn.train`` of its config: the same seeds, so the same initial
network and the same task, exploration and replay draws (each buffer's own ``draw``), and the
same loss, clipping, Adam and target updates. Only float rounding differs (a batched gemm
rounds otherwise than one run's). So a short stacked run's losses and weights are
``allclose`` to the single run's, and over a long run, where rounding can flip a greedy
action and the paths part, the runs are statistically the single runs: ``tests/test_stacked.py``
checks both (the final exact returns of 10 seeds, stacked and single, by a two-sample test).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from dronelib.common.checks import check_type
from dronelib.learn.dqn import DQNConfig, QNetwork, RunData, TrainResult, deterministic, td_target
from dronelib.learn.replay import PrioritizedStack

SHARED = ("hidden", "num_envs", "total_env_steps", "device")
"""The ``DQNConfig`` fields every run of a stack must share (the module docstring says why)."""
TABLE_WHEN = 2
"""A group keeps its targets' Q-values of the task's K observations as a table only if every
run's target_update_every * batch_size is at least TABLE_WHEN * K: refreshing the table then
costs at most 1 / TABLE_WHEN of the target forwards it saves."""
_BATCH_KEYS = ("obs", "action", "reward", "next_obs", "terminated", "next_mask", "discount")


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


@dataclass(frozen=True)
class ResidualParts:
    """A residual Q-network as a stack trains it (module docstring, "Residual networks"):
    ``Q(s, .) = prior(s) + weight * mlp(x(s))``, with ``(prior, x) = split(obs)``."""

    mlp: QNetwork
    """The learned part (its parameters are the ones that require a gradient)."""
    split: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
    """(B, obs_dim) observations -> ((B, n_actions) prior, (B, mlp input) MLP input), without
    a gradient."""
    split_key: Hashable
    """Runs whose keys are equal split alike, so one call serves the stack (the key must say
    everything ``split`` depends on)."""
    weight: float = 1.0
    """The MLP's weight in ``Q``."""
    output_l2: float = 0.0
    """The loss adds ``output_l2 * sum_a mlp(x)**2``, averaged over the batch's states."""


def residual_parts(network: torch.nn.Module) -> ResidualParts | None:
    """``network``'s ``ResidualParts``, None for a plain ``QNetwork``; a TypeError otherwise."""
    if isinstance(network, QNetwork):
        return None
    if not callable(getattr(network, "residual_parts", None)):
        raise TypeError(
            "a stacked run's network must be a QNetwork or have residual_parts() "
            f"(learn.stacked.ResidualParts), got {type(network).__name__}"
        )
    parts = network.residual_parts()
    check_type("residual_parts()", parts, ResidualParts)
    check_type("residual_parts().mlp", parts.mlp, QNetwork)
    return parts


# --------------------------------------------------------------------------- stacked MLP
def stacked_forward(params: Sequence[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """(G, B, obs_dim) -> (G, B, n_actions): network g of ``params`` on batch g.

    ``params`` is ``[W0^T, b0, W1^T, b1, ...]`` (``stack_networks``): each weight transposed,
    (G, in, out) contiguous, which the batched gemm reads about twice as fast as a transposed
    view of nn.Linear's (G, out, in), and each bias (G, 1, out)."""
    n_layers = len(params) // 2
    for i in range(n_layers):
        x = torch.baddbmm(params[2 * i + 1], x, params[2 * i])  # b + x @ W^T, per run
        if i < n_layers - 1:
            x = torch.relu(x)
    return x


def stack_networks(nets: Sequence[QNetwork]) -> list[torch.Tensor]:
    """``stacked_forward``'s parameters, slice g a copy of ``nets[g]``'s."""
    params = []
    for layers in zip(*(net.net[::2] for net in nets), strict=True):  # the Linear layers
        params.append(torch.stack([layer.weight.detach().T for layer in layers]).contiguous())
        params.append(torch.stack([layer.bias.detach()[None] for layer in layers]))
    return params


def unstacked(params: Sequence[torch.Tensor], g: int) -> list[torch.Tensor]:
    """Slice g of ``stack_networks``'s parameters in nn.Linear's shapes (views)."""
    return [p[g].T if i % 2 == 0 else p[g, 0] for i, p in enumerate(params)]


def _group_key(cfg: DQNConfig) -> tuple:
    """Runs with equal keys take their gradient steps in the same rounds with one lr."""
    return (cfg.lr, cfg.learning_starts, cfg.train_every, cfg.gradient_steps)


class _Group:
    """The runs of one learning rate and schedule (module docstring, "Groups"): their online
    and target networks as stacked tensors, one Adam, and one gradient round."""

    def __init__(self, members: list[RunData], network_fns: list):
        self.members = members
        # Each run's seeded initial network; a residual one's learned part is its MLP.
        self.networks = [m.new_network(fn) for m, fn in zip(members, network_fns, strict=True)]
        parts = [residual_parts(net) for net in self.networks]
        if len({p is None for p in parts}) > 1:
            raise ValueError(
                "the runs of one learning rate and schedule must all be QNetworks or all "
                "residual networks"
            )
        self.residual = parts[0] is not None
        nets = [p.mlp for p in parts] if self.residual else self.networks
        self.params = [p.requires_grad_() for p in stack_networks(nets)]
        self.target = [p.detach().clone() for p in self.params]
        self.optimizer = torch.optim.Adam(self.params, lr=members[0].config.lr, fused=True)
        cfgs = [m.config for m in members]
        device = self.params[0].device

        def per_run(values, dtype=torch.float32):
            return torch.tensor(values, dtype=dtype, device=device)

        self.max_grad_norm = per_run([c.max_grad_norm for c in cfgs])
        self.split = None  # a residual stack's (prior, MLP input) of a flat batch
        if self.residual:
            keys = {p.split_key for p in parts}
            if len(keys) > 1:
                raise ValueError(
                    f"the residual networks of a stack must split alike, got split_keys {keys}"
                )
            self.split = parts[0].split
            self.weight = per_run([[[p.weight]] for p in parts])
            self.output_l2 = per_run([p.output_l2 for p in parts])
            self.any_l2 = any(p.output_l2 > 0 for p in parts)
        self.huber_delta = per_run([[c.huber_delta] for c in cfgs])
        self.one_delta = len({c.huber_delta for c in cfgs}) == 1
        self.double = per_run([[c.double_dqn] for c in cfgs], torch.bool)
        self.sizes = [c.batch_size for c in cfgs]
        self.width = max(self.sizes)
        # Row g's mean over its own batch: weight 1 / batch_size on its columns, 0 on padding.
        self.column_weight = per_run(
            (np.arange(self.width) < np.array(self.sizes)[:, None]) / np.array(self.sizes)[:, None]
        )
        self.prioritized_rows = [g for g, c in enumerate(cfgs) if c.prioritized]
        self.prioritized = bool(self.prioritized_rows)
        self.ones = np.ones((len(cfgs), self.width), np.float32)
        self.any_double = any(c.double_dqn for c in cfgs)
        self.all_double = all(c.double_dqn for c in cfgs)
        # Runs that store network inputs keep them in one stacked store per field, each
        # buffer in its own slice: a round gathers every run's batch with one take per field.
        # Runs that relabel sampled batches (a task of their own per batch) sample one by one.
        self.flat = None
        self.per_groups: list = []
        if not any(m.relabels for m in members):
            buffers = [m.replay for m in members]
            depth = max(b.capacity for b in buffers)
            store = {
                f: np.zeros((len(buffers), depth, *a.shape[1:]), a.dtype)
                for f, a in buffers[0].storage.items()
            }
            for g, buffer in enumerate(buffers):
                buffer.adopt_storage({f: a[g, : buffer.capacity] for f, a in store.items()})
            self.flat = {f: a.reshape(-1, *a.shape[2:]) for f, a in store.items()}
            self.first_slot = np.arange(len(buffers))[:, None] * depth
            # Prioritized runs of one capacity and batch size draw and update their priorities
            # together: one sum-tree expression per level for all of them, not one per run.
            groups: dict[tuple[int, int], list[int]] = {}
            for g in self.prioritized_rows:
                groups.setdefault((buffers[g].capacity, self.sizes[g]), []).append(g)
            self.per_groups = [
                (np.array(rows), size, PrioritizedStack([buffers[g] for g in rows]))
                for (_, size), rows in groups.items()
            ]
        # Where the task lists its observations (the rendezvous's 625), the targets' Q-values
        # of all of them, refreshed at each target update, stand in for the target forward.
        self.table = None
        task = members[0].task
        if self.flat is not None and not self.residual and hasattr(task, "observation_table"):
            observations = torch.from_numpy(task.observation_table()).to(device)
            if all(
                c.target_update_every * c.batch_size >= TABLE_WHEN * len(observations) for c in cfgs
            ):
                self.table_input = observations.expand(len(cfgs), *observations.shape)
                self.table_row = np.arange(len(cfgs))[:, None] * len(observations)
                self.observation_index = task.observation_index
                self.table = self._target_values()

    def _target_values(self, rows=slice(None)) -> torch.Tensor:
        """(G, K, n_actions): the target Q-values of every listed observation, for ``rows``."""
        with torch.no_grad():
            target = [t[rows] for t in self.target]
            return stacked_forward(target, self.table_input[: len(target[0])].contiguous())

    def inputs(self, obs: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        """(G, B, obs_dim) observations -> (their (G, B, n_actions) prior, or None for plain
        QNetworks; the (G, B, d) inputs of the stacked MLP)."""
        if self.split is None:
            return None, obs
        g, b = obs.shape[:2]
        with torch.no_grad():
            prior, x = self.split(obs.flatten(0, 1))
        return prior.view(g, b, -1), x.view(g, b, -1)

    def q_values(self, params, prior, x) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q-values, the stacked MLP's outputs) of ``inputs``' (prior, x), both (G, B, A)."""
        out = stacked_forward(params, x)
        return (out, out) if prior is None else (prior + self.weight * out, out)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """(G, num_envs, n_actions) Q-values of the runs' current (G, num_envs, obs_dim) obs."""
        with torch.inference_mode():
            x = torch.from_numpy(obs).to(self.params[0].device)
            return self.q_values(self.params, *self.inputs(x))[0].cpu().numpy()

    def draw_uniform(self, due: int) -> None:
        """Draw the uniform runs' indices for this env step's ``due`` rounds at once: one
        ``Generator.integers`` per run, the stream of its ``due`` draws one at a time (each
        round is drawn from the same replay: nothing is stored between them)."""
        self.drawn = np.zeros((due, len(self.members), self.width), np.int64)  # pad: slot 0
        for g, m in enumerate(self.members):
            if not m.config.prioritized and not m.relabels:
                size = (due, m.config.batch_size)
                self.drawn[:, g, : size[1]] = m.replay.generator.integers(0, len(m.replay), size)

    def _batches(self, k: int) -> tuple[dict, list]:
        """Every run's training batch of round ``k``, padded to ``width``, as (G, width, ...)
        tensors, and the prioritized runs' draws (their indices, for the priorities)."""
        width = self.width
        if self.flat is not None:
            indices = self.drawn[k]
            weights = self.ones.copy() if self.per_groups else self.ones
            draws = []  # per group of prioritized runs: its drawn (rows, batch) indices
            for rows, size, stack in self.per_groups:
                d = stack.draw(size)
                indices[rows, :size] = d["indices"]
                weights[rows, :size] = d["weights"]
                draws.append(d["indices"])
            arrays = {k: self.flat[k].take(indices + self.first_slot, axis=0) for k in _BATCH_KEYS}
        else:
            draws = [m.sample() for m in self.members]
            arrays = {
                k: np.stack([np.resize(d[k], (width, *d[k].shape[1:])) for d in draws])
                for k in (*_BATCH_KEYS, "weights")
            }
            weights = arrays.pop("weights")
        arrays["weights"] = weights
        device = self.params[0].device
        batch = {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in arrays.items()}
        return batch, draws

    def gradient_round(self, k: int) -> list[float]:
        """Round ``k``: one gradient step of every run of the group (``dqn._Run.gradient_step``
        for each); returns the runs' losses."""
        b, draws = self._batches(k)
        G, width = len(self.members), self.width
        q_all, out = self.q_values(self.params, *self.inputs(b["obs"]))
        q = q_all.gather(2, b["action"][..., None])[..., 0]
        with torch.no_grad():
            flat = {
                k: b[k].flatten(0, 1) for k in ("reward", "discount", "terminated", "next_mask")
            }
            next_inputs = self.inputs(b["next_obs"])  # one split for the target and online
            if self.table is None:
                next_target = self.q_values(self.target, *next_inputs)[0].flatten(0, 1)
            else:  # row g * K + k of the flat table: run g's values of observation k
                slots = self.observation_index(b["next_obs"].numpy()) + self.table_row
                next_target = self.table.flatten(0, 1)[torch.from_numpy(slots).flatten()]
            args = (flat["reward"], flat["discount"], flat["terminated"], flat["next_mask"])
            y = None if self.all_double else td_target(*args, next_target).view(G, width)
            if self.any_double:
                online_next = self.q_values(self.params, *next_inputs)[0].flatten(0, 1)
                y_double = td_target(*args, next_target, online_next).view(G, width)
                y = y_double if y is None else torch.where(self.double, y_double, y)
        if self.one_delta:
            delta = self.members[0].config.huber_delta
            huber = F.huber_loss(q, y, reduction="none", delta=delta)
        else:  # F.huber_loss per run: 0.5 e^2 inside the delta, delta (|e| - delta / 2) outside
            err = (q - y).abs()
            d = self.huber_delta
            huber = torch.where(err < d, 0.5 * err * err, d * (err - 0.5 * d))
        # Row g is run g's loss (PER weights times its mean over its own batch); the gradient
        # of their sum is each run's gradient of its own loss.
        losses = (b["weights"] * huber * self.column_weight).sum(dim=1)
        if self.residual and self.any_l2:  # each run's penalty: its mean over its own states
            penalty = (out.square().sum(dim=2) * self.column_weight).sum(dim=1)
            losses = losses + self.output_l2 * penalty
        values = losses.tolist()
        for m, value in zip(self.members, values, strict=True):
            if not math.isfinite(value):
                c = m.counters
                raise FloatingPointError(
                    f"run with seed {m.config.seed}: loss is {value} at gradient step "
                    f"{c['gradient_steps'] + 1} (env step {c['env_steps']}); lower lr or check "
                    "the rewards"
                )
        self.optimizer.zero_grad(set_to_none=True)
        losses.sum().backward()
        with torch.no_grad():  # clip_grad_norm_ per run: its global norm over its own slices
            grads = [p.grad for p in self.params]
            total = torch.linalg.vector_norm(torch.cat([g.flatten(1) for g in grads], 1), dim=1)
            coef = torch.clamp(self.max_grad_norm / (total + 1e-6), max=1.0)
            for g in grads:
                g.mul_(coef.view(-1, *[1] * (g.dim() - 1)))
        self.optimizer.step()
        if self.prioritized:
            td = (y - q).detach().abs().cpu().numpy()
            if self.flat is not None:
                for (rows, size, stack), drawn in zip(self.per_groups, draws, strict=True):
                    stack.update_priorities(drawn, td[rows, :size])
            else:
                for g in self.prioritized_rows:
                    replay = self.members[g].replay
                    replay.update_priorities(draws[g]["indices"], td[g, : self.sizes[g]])
        updated = []  # the runs whose target changed
        for g, (m, value) in enumerate(zip(self.members, values, strict=True)):
            cfg, c = m.config, m.counters
            c["gradient_steps"] += 1
            c["loss_sum"] += value
            c["loss_count"] += 1
            if c["gradient_steps"] % cfg.target_update_every == 0:
                with torch.no_grad():
                    for t, p in zip(self.target, self.params, strict=True):
                        t[g].lerp_(p[g], cfg.tau)
                updated.append(g)
        if updated and self.table is not None:
            if len(updated) == len(self.members):
                self.table = self._target_values()
            else:
                for g in updated:
                    self.table[g] = self._target_values(slice(g, g + 1))[0]
        return values

    def network(self, g: int) -> torch.nn.Module:
        """Run g's current weights as an ordinary network: a QNetwork, or a copy of its
        residual network (``copy.deepcopy``) holding them in its MLP."""
        net = copy.deepcopy(self.networks[g])
        with torch.no_grad():
            for p, q in zip(self._learned(net), unstacked(self.params, g), strict=True):
                p.copy_(q)
        return net

    def _learned(self, net: torch.nn.Module) -> list[torch.Tensor]:
        """The parameters of ``net`` that the stack learns, in the stacked order."""
        mlp = net.residual_parts().mlp if self.residual else net
        return list(mlp.parameters())

    def optimizer_state(self, g: int, net: torch.nn.Module) -> dict:
        """Run g's Adam state as its own ``torch.optim.Adam(fused=True).state_dict()`` over
        the parameters it learns (what ``dqn.train``'s ``init_state["optimizer"]`` takes)."""
        learned = self._learned(net)
        own = torch.optim.Adam(learned, lr=self.members[g].config.lr, fused=True)
        for p, q in zip(learned, self.params, strict=True):
            state = self.optimizer.state.get(q)
            if state:  # torch keeps no state for a parameter never stepped
                moments = [state["exp_avg"][g], state["exp_avg_sq"][g]]
                moments = [m.T if p.dim() == 2 else m[0] for m in moments]  # nn.Linear's shapes
                own.state[p] = {
                    "step": state["step"].clone(),
                    "exp_avg": moments[0].contiguous(),
                    "exp_avg_sq": moments[1].contiguous(),
                }
        return own.state_dict()


# ------------------------------------------------------------------------------ training
def train_stacked(
    configs: Sequence[DQNConfig],
    make_task,
    eval_fn: Callable | Sequence[Callable | None] | None = None,
    progress: bool = True,
    network_fn: Callable | Sequence[Callable | None] | None = None,
) -> list[TrainResult]:
    """Train one DQN per config, all in lockstep; returns one ``TrainResult`` per config.

    Each result is what ``dqn.train(config, make_task, eval_fn, network_fn=network_fn)``
    returns, within the module docstring's contract: its log rows (the same columns, at the
    same env steps), its network in eval mode (a ``QNetwork``, or a copy of its residual
    network) and its Adam state. ``wall_s`` (in the rows and the result) is the stack's clock:
    training time since the stack started, the log rows' evaluations excluded (as in
    ``dqn.train``), shared by its runs.

    ``make_task`` is one task factory for every run or one per config; ``eval_fn`` and
    ``network_fn`` are None, one callable for every run, or one callable (or None) per config.
    ``eval_fn(q_network)`` is called at each of that run's log rows; ``network_fn(obs_dim,
    n_actions)`` builds a run's initial network (a ``QNetwork`` when None), seeded as in
    ``dqn.train``: a ``QNetwork`` or a residual network (module docstring), the same kind for
    every run of a learning rate and schedule. The configs must share ``SHARED``
    (``check_stack``); the module docstring lists what is per run. Raises FloatingPointError,
    naming the run's seed, gradient and env step, on a non-finite loss.
    """
    configs = check_stack(configs)

    def per_config(name, value, allow_none=True):
        if (value is None and allow_none) or callable(value):
            return [value] * len(configs)
        values = list(value)
        if len(values) != len(configs):
            raise ValueError(f"{name} must be one callable or {len(configs)}, got {len(values)}")
        return values

    eval_fns = per_config("eval_fn", eval_fn)
    make_tasks = per_config("make_task", make_task, allow_none=False)
    network_fns = per_config("network_fn", network_fn)
    first = configs[0]
    with deterministic(torch.device(first.device)):
        members = [
            RunData(c, task, f) for c, task, f in zip(configs, make_tasks, eval_fns, strict=True)
        ]
        sizes = {(m.obs_dim, m.n_actions) for m in members}
        if len(sizes) > 1:
            raise ValueError(f"the runs' tasks differ in (obs_dim, n_actions): {sorted(sizes)}")
        by_key: dict[tuple, list[int]] = {}
        for i, c in enumerate(configs):
            by_key.setdefault(_group_key(c), []).append(i)
        for rows in by_key.values():
            for i in rows if len(rows) > 1 else ():
                c = configs[i]
                if c.learning_starts < c.n_step * c.num_envs:
                    # Before that a run's replay may still be empty (its first n-step
                    # windows not closed), so runs of one schedule could be due different steps.
                    raise ValueError(
                        f"configs[{i}].learning_starts must be >= n_step * num_envs "
                        f"({c.n_step * c.num_envs}) in a stack where another run shares its lr "
                        f"and schedule, got {c.learning_starts}"
                    )
        groups = [
            _Group([members[i] for i in rows], [network_fns[i] for i in rows])
            for rows in by_key.values()
        ]
        clock = {"started": time.perf_counter()}

        def log_rows(final: bool) -> None:
            before = time.perf_counter()
            for group in groups:
                for g, m in enumerate(group.members):
                    cfg, c = m.config, m.counters
                    if final or c["env_steps"] >= c["next_eval"]:
                        m.log_row(group.network(g), before - clock["started"])
                        c["next_eval"] = (c["env_steps"] // cfg.eval_every + 1) * cfg.eval_every
            clock["started"] += time.perf_counter() - before  # the clock is training time only

        bar = tqdm(total=first.total_env_steps, disable=not progress, unit="step")
        with bar:
            log_rows(final=True)  # the rows at env step 0
            env_steps = 0
            while env_steps < first.total_env_steps:
                for group in groups:
                    obs = np.stack([m.obs for m in group.members])
                    for m, q in zip(group.members, group.act(obs), strict=True):
                        m.step(q)
                    # The same steps are due to every run of a group (its schedule).
                    due = max(m.due() for m in group.members)
                    if due:
                        group.draw_uniform(due)
                    for k in range(due):
                        group.gradient_round(k)
                env_steps += first.num_envs
                bar.update(first.num_envs)
                log_rows(final=env_steps >= first.total_env_steps)
        wall_s = time.perf_counter() - clock["started"]
        results: list[TrainResult] = [None] * len(members)  # type: ignore[list-item]
        for rows, group in zip(by_key.values(), groups, strict=True):
            for g, i in enumerate(rows):
                net = group.network(g)
                state = group.optimizer_state(g, net)
                results[i] = TrainResult(
                    configs[i], group.members[g].log, net.eval(), wall_s, state
                )
    return results
