"""The rendezvous experiments of notebooks 02 and 03: DQN runs scored against the exact V*.

``run_rendezvous_dqn(config, seed)`` is a top-level, picklable function, so that
``dronelib.study.sweeps.run_sweep`` can run configs x seeds in worker processes or on a Dask
cluster. Every log row of a run holds, next to the DQN's own columns:

- ``mse``: the mean squared error between ``max_a Q(s, a)`` and the exact ``V*(s)`` over every
  non-terminal joint state (notebook 02);
- ``eval_return``: the DQN's default evaluation, greedy episodes from random starts drawn with a
  seed of the run's own (``dqn.eval_episodes`` of them; NaN with 0; notebook 02);
- ``exact_return``: the greedy policy's **exact** expected return from a uniformly random
  non-terminal start (its values by one linear solve over the 625 joint states,
  ``dronelib.learn.policy.rendezvous_greedy_values``), the reference of ``optimum``: no rollout
  noise (notebooks 02 and 03 decide C1 and C3 on it);
- ``greedy_return``: greedy rollouts from a fixed set of starts, the same starts and slip draws
  in every run of a sweep (``eval_tasks`` of them, only when > 0).

``TUNING_SPACE`` holds the DQN knobs the paper leaves open for Figs. 8 and 10, and
``tune_rendezvous`` runs a ``study.tuning`` protocol over them (C1 in notebook 02, C3 in 03).

``sweep_rendezvous(configs, seeds)`` trains the same runs as
``run_sweep(configs, seeds, run_rendezvous_dqn)``, within ``learn.stacked``'s contract (the same
rows to float rounding over a short run, statistically the same runs over a long one), as
stacks of many small DQNs in lockstep (``dronelib.learn.stacked``): runs that share
``stacked.SHARED`` go into one stack of at most ``max_stack`` runs, and the stacks run in
worker processes.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import os
from dataclasses import dataclass

import numpy as np
import torch

from dronelib.common.checks import check_int, check_type
from dronelib.common.io import to_jsonable
from dronelib.common.stats import mean_ci95
from dronelib.env.tabular import Rendezvous
from dronelib.learn.dqn import DQNConfig, greedy_returns, train
from dronelib.learn.policy import rendezvous_greedy_values
from dronelib.learn.stacked import SHARED, train_stacked
from dronelib.learn.tasks import RendezvousTask
from dronelib.solve.value_iteration import value_iteration
from dronelib.study.curves import curve_band, settle_point, summarize_steps
from dronelib.study.sweeps import run_stacked_sweep
from dronelib.study.tuning import TuningProtocol, check_knobs, load_or_tune, trial_scores

RENDEZVOUS_EVAL_SEED = 1_000_003
"""Seed of the fixed evaluation starts (the same for every run of a sweep)."""


@dataclass(frozen=True)
class RendezvousReference:
    """The exact solution of the n-agent rendezvous and the states the MSE runs over."""

    problem: Rendezvous
    values: np.ndarray
    """(S,) exact V* of every joint state."""
    observations: np.ndarray
    """(S', obs_dim) encodings of every non-terminal joint state."""
    states: np.ndarray
    """(S',) their joint-state indices."""

    @property
    def tabular_parameters(self) -> int:
        """Entries of a tabular Q: the paper's yardstick for network sizes (Fig. 8)."""
        return self.problem.n_states * self.problem.n_joint_actions

    @property
    def optimum(self) -> float:
        """Mean V* over the non-terminal states: the expected optimal return from a uniform
        random non-terminal start, which is how the default evaluation episodes start."""
        return float(self.values[self.states].mean())

    def start_optimum(self, task: RendezvousTask) -> float:
        """Mean V* over the current start states of ``task``."""
        return float(self.values[task.joint_states()].mean())


@functools.lru_cache(maxsize=4)
def rendezvous_reference(n_agents: int = 2, gamma: float = 0.99, p_act: float = 0.8):
    problem = Rendezvous(n_agents=n_agents, gamma=gamma, p_act=p_act)
    values, _, _ = value_iteration(problem.table())
    task = RendezvousTask(problem, batch_size=1, seed=0)
    observations, states = task.all_nonterminal_observations()
    return RendezvousReference(problem, values, observations, states)


def fixed_starts(problem: Rendezvous, n_tasks: int, seed: int = RENDEZVOUS_EVAL_SEED):
    """A fresh evaluation task: the same starts (and slip draws) for the same arguments."""
    return RendezvousTask(problem, batch_size=n_tasks, seed=seed)


def q_network_parameters(obs_dim: int, n_actions: int, hidden: tuple[int, ...]) -> int:
    """Weights and biases of the MLP ``dronelib.learn.dqn.QNetwork`` builds."""
    widths = [obs_dim, *hidden, n_actions]
    return sum(a * b + b for a, b in zip(widths[:-1], widths[1:], strict=True))


def value_mse(q_network, reference: RendezvousReference) -> float:
    """Mean squared error of ``max_a Q(s, a)`` against ``V*(s)`` over non-terminal states."""
    with torch.no_grad():
        q = q_network(torch.from_numpy(reference.observations)).max(dim=1).values.numpy()
    return float(np.mean((q - reference.values[reference.states]) ** 2))


RENDEZVOUS_DQN = DQNConfig(
    total_env_steps=5_000,
    num_envs=1,
    hidden=(64, 64),
    batch_size=32,
    buffer_size=4096,
    learning_starts=200,
    train_every=1,
    gradient_steps=1,
    target_update_every=200,
    lr=1e-3,
    eps_decay_fraction=0.5,
    eval_every=500,
    eval_episodes=200,
)
"""The default learner of ``RendezvousConfig``; notebooks 02 and 03 change some of its knobs."""


@dataclass(frozen=True)
class RendezvousConfig:
    """One DQN run on the n-agent 5x5 rendezvous (``run_rendezvous_dqn``)."""

    dqn: DQNConfig = RENDEZVOUS_DQN
    """The learner. Its ``seed`` is replaced by the sweep's; its ``gamma`` is also the
    problem's, so that V* and the learner discount alike."""
    n_agents: int = 2
    """Agents that must meet on the rendezvous cell."""
    eval_tasks: int = 0
    """Fixed evaluation starts: every log row gets ``greedy_return``, the mean discounted
    return of greedy rollouts from them (0: no such column)."""
    eval_seed: int = RENDEZVOUS_EVAL_SEED
    """Seed of the fixed evaluation starts and their slip draws."""

    def __post_init__(self):
        check_type("dqn", self.dqn, DQNConfig)
        check_int("n_agents", self.n_agents, 1)
        check_int("eval_tasks", self.eval_tasks, 0)
        check_int("eval_seed", self.eval_seed, 0)

    def with_(self, **changes) -> RendezvousConfig:
        """A copy with some fields changed; ``dqn`` may be a dict of DQNConfig changes."""
        if isinstance(changes.get("dqn"), dict):
            changes["dqn"] = dataclasses.replace(self.dqn, **changes["dqn"])
        return dataclasses.replace(self, **changes)


def log_scores(config: RendezvousConfig, gamma: float, reference: RendezvousReference):
    """``eval_fn(q_network) -> dict``: the log columns of the module docstring for a run of
    ``config`` (``gamma``: its learner's)."""
    table = reference.problem.table()

    def eval_fn(q_network):
        values = rendezvous_greedy_values(q_network, reference.problem, table)
        scores = {
            "mse": value_mse(q_network, reference),
            "exact_return": float(values[reference.states].mean()),
        }
        if config.eval_tasks:
            task = fixed_starts(reference.problem, config.eval_tasks, config.eval_seed)
            scores["greedy_return"] = float(greedy_returns(q_network, task, gamma).mean())
        return scores

    return eval_fn


def _result(config: RendezvousConfig, dqn: DQNConfig, reference, log, wall_s) -> dict:
    last = log[-1]
    eval_optimum = None
    if config.eval_tasks:
        starts = fixed_starts(reference.problem, config.eval_tasks, config.eval_seed)
        eval_optimum = reference.start_optimum(starts)
    return {
        "log": log,
        "final_mse": last["mse"],
        "final_return": last["eval_return"],
        "final_exact_return": last["exact_return"],
        "optimum": reference.optimum,
        "eval_optimum": eval_optimum,
        "parameters": q_network_parameters(
            reference.observations.shape[1], reference.problem.n_joint_actions, dqn.hidden
        ),
        "wall_s": wall_s,
    }


def run_rendezvous_dqn(config: RendezvousConfig, seed: int) -> dict:
    """One DQN run of ``config`` with seed ``seed``; its log columns are the module docstring's.

    Returns ``log``, ``final_mse``, ``final_return`` and ``final_exact_return`` (the last row's
    ``mse``, ``eval_return`` and ``exact_return``), ``optimum`` (mean V* over the non-terminal
    states, the reference of ``eval_return`` and ``exact_return``), ``eval_optimum`` (mean V*
    over the fixed starts, the reference of ``greedy_return``; None without them),
    ``parameters`` (of the Q-network) and ``wall_s``.
    """
    dqn = dataclasses.replace(config.dqn, seed=int(seed))
    reference = rendezvous_reference(config.n_agents, dqn.gamma)
    make_task = functools.partial(RendezvousTask, reference.problem)
    result = train(dqn, make_task, eval_fn=log_scores(config, dqn.gamma, reference), progress=False)
    return _result(config, dqn, reference, result.log, result.wall_s)


# ---------------------------------------------------------------------- stacked sweeps
@dataclass(frozen=True)
class RendezvousStack:
    """Runs trained together by ``run_rendezvous_stack``: run k is ``configs[k]`` with seed
    ``seeds[k]``. The configs share ``n_agents`` and the ``stacked.SHARED`` DQN fields."""

    configs: tuple[RendezvousConfig, ...]
    seeds: tuple[int, ...]

    def __post_init__(self):
        if not self.configs or len(self.configs) != len(self.seeds):
            raise ValueError(
                f"a stack needs one seed per config and at least one run, got "
                f"{len(self.configs)} configs and {len(self.seeds)} seeds"
            )
        for i, config in enumerate(self.configs):
            check_type(f"configs[{i}]", config, RendezvousConfig)
            check_int(f"seeds[{i}]", self.seeds[i], 0)
        if len({_stack_key(c) for c in self.configs}) > 1:
            raise ValueError(f"a stack's configs must share n_agents and {', '.join(SHARED)}")


def _stack_key(config: RendezvousConfig) -> tuple:
    return (config.n_agents, config.dqn.gamma, *(getattr(config.dqn, f) for f in SHARED))


def run_rendezvous_stack(stack: RendezvousStack, seed: int = 0) -> dict:
    """The runs of ``stack`` in lockstep (``learn.stacked.train_stacked``); ``seed`` is unused
    (each run has its own). Returns ``{"runs": [...]}``, one ``run_rendezvous_dqn`` result per
    run, in order; each run's ``wall_s`` is the stack's."""
    first = stack.configs[0]
    reference = rendezvous_reference(first.n_agents, first.dqn.gamma)
    pairs = list(zip(stack.configs, stack.seeds, strict=True))
    dqns = [dataclasses.replace(c.dqn, seed=int(s)) for c, s in pairs]
    eval_fns = [log_scores(c, d.gamma, reference) for c, d in zip(stack.configs, dqns, strict=True)]
    make_task = functools.partial(RendezvousTask, reference.problem)
    results = train_stacked(dqns, make_task, eval_fn=eval_fns, progress=False)
    return {
        "runs": [
            _result(c, d, reference, r.log, r.wall_s)
            for c, d, r in zip(stack.configs, dqns, results, strict=True)
        ]
    }


def rendezvous_stacks(
    configs, seeds, max_stack: int = 36, min_stacks: int = 1
) -> tuple[list, list]:
    """The stacks of a sweep: ``(stacks, pairs)``, where ``pairs[k]`` lists the (config index,
    seed) of each run of ``stacks[k]``. Runs that can share a stack are split into stacks of
    nearly equal size, at most ``max_stack`` each, runs with the same gradient-step schedule
    side by side; a sweep of fewer groups than ``min_stacks`` (the workers) splits each group
    into enough stacks that every worker gets one, each with its share of every schedule."""
    check_int("max_stack", max_stack, 1)
    check_int("min_stacks", min_stacks, 1)
    groups: dict[tuple, list[tuple[int, int]]] = {}
    for i, config in enumerate(configs):
        check_type(f"configs[{i}]", config, RendezvousConfig)
        for s in seeds:
            groups.setdefault(_stack_key(config), []).append((i, int(s)))

    def schedule(pair):
        dqn = configs[pair[0]].dqn
        return (dqn.train_every, dqn.gradient_steps, dqn.learning_starts, dqn.batch_size)

    stacks, pairs = [], []
    for members in groups.values():
        # Runs that take their gradient steps in the same rounds go together: a stack whose
        # runs are all due in every round does the most work per batched step.
        members = sorted(members, key=schedule)
        by_size = math.ceil(len(members) / max_stack)
        n_stacks = max(by_size, min(math.ceil(min_stacks / len(groups)), len(members)))
        if n_stacks > by_size:
            # Split for the workers, which train the stacks side by side: each stack gets its
            # share of every schedule (dealt in turn), so that none ends long after the others.
            chunks = [members[k::n_stacks] for k in range(n_stacks)]
        else:
            bounds = np.linspace(0, len(members), n_stacks + 1).round().astype(int)
            chunks = [members[bounds[k] : bounds[k + 1]] for k in range(n_stacks)]
        for chunk in chunks:
            stacks.append(
                RendezvousStack(tuple(configs[i] for i, _ in chunk), tuple(s for _, s in chunk))
            )
            pairs.append(chunk)
    return stacks, pairs


GRID_SEARCH = tuple(itertools.product((16, 32), (128, 512, 4096), (16, 32, 64), (1, 16)))
"""Notebook 02's grid search (Table 2): every (batch, buffer, hidden, epochs)."""


def grid_search_configs(total_env_steps: int, eval_every: int) -> list[RendezvousConfig]:
    """One config per ``GRID_SEARCH`` cell, in its order: hidden (h, h), ``total_env_steps``
    env steps on 4 envs, a log row every ``eval_every``, scored exactly (no rollouts)."""
    return [
        RendezvousConfig().with_(
            dqn=dict(
                batch_size=b,
                buffer_size=buf,
                hidden=(h, h),
                gradient_steps=e,
                num_envs=4,
                eps_decay_fraction=0.3,
                total_env_steps=total_env_steps,
                eval_every=eval_every,
                eval_episodes=0,  # scored exactly instead (exact_return)
                learning_starts=min(200, total_env_steps // 3),
            )
        )
        for b, buf, h, e in GRID_SEARCH
    ]


# A stack's per run-step time is about a fixed overhead plus a cost per parameter; the
# overhead is worth about this many parameters (the fit is in docs/performance.md).
_STEP_OVERHEAD_PARAMETERS = 6750


def stack_cost(stack: RendezvousStack) -> float:
    """Estimated run time of ``stack`` (arbitrary units): each run's gradient steps and acting
    steps times its network's parameters plus a fixed per-step overhead. Only orders the
    stacks of a sweep (``sweep_rendezvous`` starts the costliest first)."""
    first = stack.configs[0]  # a stack shares n_agents and hidden, so one network size
    problem = Rendezvous(first.n_agents)
    size = q_network_parameters(
        problem.n_agents * problem.n_cells, problem.n_joint_actions, first.dqn.hidden
    )
    steps = 0
    for dqn in (config.dqn for config in stack.configs):
        learning = max(dqn.total_env_steps - dqn.learning_starts, 0)
        steps += learning // dqn.train_every * dqn.gradient_steps
        steps += dqn.total_env_steps // dqn.num_envs
    return float(steps * (size + _STEP_OVERHEAD_PARAMETERS))


def sweep_rendezvous(
    configs,
    seeds,
    max_stack: int = 36,
    executor=None,
    progress: bool = True,
    workers: int | None = None,
) -> list[dict]:
    """``run_sweep(configs, seeds, run_rendezvous_dqn)``'s rows, in its order, trained as
    stacks (``rendezvous_stacks``, at least ``workers`` of them: default ``os.cpu_count()``)
    on ``executor`` (default: a process pool, one stack per worker), the costliest first
    (``stack_cost``). The stacking changes a row at most by float32 rounding. A stack that
    fails marks each of its runs ``status="error"`` with its traceback."""
    configs = list(configs)
    workers = (os.cpu_count() or 1) if workers is None else check_int("workers", workers, 1)
    stacks, pairs = rendezvous_stacks(configs, seeds, max_stack, min_stacks=workers)
    return run_stacked_sweep(
        configs,
        seeds,
        stacks,
        pairs,
        run_rendezvous_stack,
        executor=executor,
        progress=progress,
        cost=stack_cost,
    )


# ------------------------------------------------------------------------------- tuning
TUNING_SPACE = {
    "replay_ratio": (2.0, 0.25),
    "target_update_every": (500, 200),
    "epsilon": ((0.3, 0.05), (0.2, 0.02)),
    "batch_buffer": ((32, 4096), (64, 10_000)),
}
"""The DQN knobs the paper leaves open for its rendezvous figures (Figs. 8 and 10), and the
values the tuning protocol tries: gradient steps per env step, gradient steps between target
updates, epsilon's (decay fraction of the run, final value), and (batch, replay capacity).
The first value of each is notebook 02's former hand-set choice, the last notebook 03's; the
grid's 16 trials hold both (``HAND_SET_02`` is trial 0, ``HAND_SET_03`` trial 15)."""

HAND_SET_02 = to_jsonable({k: v[0] for k, v in TUNING_SPACE.items()})
"""Notebook 02's former C1 settings, set by hand (kept to show what the choice does), in the
form a tuning record holds them (lists, not tuples), so that it compares equal to a trial."""
HAND_SET_03 = to_jsonable({k: v[-1] for k, v in TUNING_SPACE.items()})
"""Notebook 03's former C3 settings, set by hand (kept to show what the choice does)."""


def dqn_changes(settings: dict) -> dict:
    """The ``DQNConfig`` changes of one tuning trial's ``settings`` (``TUNING_SPACE``'s knobs):
    a replay ratio r >= 1 is r gradient steps every env step, r < 1 one every 1/r env steps."""
    check_knobs(settings, TUNING_SPACE)
    changes = {}
    if "replay_ratio" in settings:
        ratio = float(settings["replay_ratio"])
        if not ratio > 0:
            raise ValueError(f"replay_ratio must be > 0, got {settings['replay_ratio']!r}")
        if ratio >= 1:
            changes.update(train_every=1, gradient_steps=round(ratio))
        else:
            changes.update(train_every=round(1 / ratio), gradient_steps=1)
    if "target_update_every" in settings:
        changes["target_update_every"] = int(settings["target_update_every"])
    if "epsilon" in settings:
        fraction, end = settings["epsilon"]
        changes.update(eps_decay_fraction=float(fraction), eps_end=float(end))
    if "batch_buffer" in settings:
        batch, buffer = settings["batch_buffer"]
        changes.update(batch_size=int(batch), buffer_size=int(buffer))
    return changes


def tuning_protocol(claim: str, budget: str, metric: str, tuning_seeds, seeds) -> TuningProtocol:
    """The rendezvous tuning protocol of ``claim`` over ``TUNING_SPACE``."""
    return TuningProtocol(claim, TUNING_SPACE, budget, metric, tuple(tuning_seeds), tuple(seeds))


def final_ratio(row: dict) -> float:
    """A run's last exact greedy return over the optimum (C1's selection score)."""
    return row["final_exact_return"] / row["optimum"]


def mean_curve_ratio(row: dict) -> float:
    """A run's exact greedy return over the optimum, averaged over its log rows: the area under
    its learning curve, which rewards learning early as well as well (C3's selection score)."""
    return float(np.mean([r["exact_return"] for r in row["log"]]) / row["optimum"])


def tune_rendezvous(protocol: TuningProtocol, configs_of, score, **sweep) -> tuple[dict, list]:
    """Run ``protocol``'s trials on its tuning seeds and choose: ``configs_of(settings)`` gives
    a trial's runs (the same number for every trial, e.g. one per network size), ``score(row)``
    a run's score; a trial's score on a seed is the mean over its runs. Returns the tuning
    record (``TuningProtocol.record``) and the sweep's rows (``sweep`` goes to
    ``sweep_rendezvous``). A failed run stops with its traceback."""
    trials = protocol.trials()
    per_trial = [list(configs_of(settings)) for settings in trials]
    if len({len(c) for c in per_trial}) != 1 or not per_trial[0]:
        raise ValueError("configs_of must give every trial the same, non-zero number of runs")
    configs = [c for runs in per_trial for c in runs]
    rows = sweep_rendezvous(configs, protocol.tuning_seeds, **sweep)
    n_seeds = len(protocol.tuning_seeds)
    return protocol.record(trial_scores(rows, len(trials), n_seeds, score, protocol.claim)), rows


def load_or_tune_rendezvous(
    protocol: TuningProtocol, configs_of, score, path, **sweep
) -> tuple[dict, bool]:
    """``(record, loaded)``: ``tune_rendezvous``'s record through ``tuning.load_or_tune`` at
    ``path``, read back when the file holds this very protocol, trial runs and score."""
    runs = [[dataclasses.asdict(c) for c in configs_of(settings)] for settings in protocol.trials()]
    described = {"runs": runs, "score": f"{score.__module__}.{score.__qualname__}"}
    return load_or_tune(
        protocol, described, path, lambda: tune_rendezvous(protocol, configs_of, score, **sweep)[0]
    )


# ---------------------------------------------------------------------- C1's summary
NETWORK_SIZES = {"large": (64, 64), "small": (23, 23)}
"""C1's two Q-networks (Fig. 8): 58% and 15% of the tabular parameter count on the two-agent
5x5 rendezvous (the paper's 56% and 15%)."""


def network_size_configs(settings: dict, total_env_steps: int, eval_every: int) -> list:
    """C1's runs of one setting of ``TUNING_SPACE``: one ``RendezvousConfig`` per network of
    ``NETWORK_SIZES``, in its order, with double DQN on 4 episodes stepped together, scored
    exactly every ``eval_every`` env steps (no rollouts)."""
    return [
        RendezvousConfig().with_(
            dqn=dict(
                hidden=hidden,
                num_envs=4,
                double_dqn=True,
                total_env_steps=total_env_steps,
                eval_every=eval_every,
                eval_episodes=0,  # scored exactly instead (exact_return)
                **dqn_changes(settings),
            )
        )
        for hidden in NETWORK_SIZES.values()
    ]


def network_size_summary(rows: list[dict], names: list[str], reference) -> dict:
    """C1's numbers per network size from a sweep's rows (config ``i`` is network ``names[i]``,
    every row over the same seeds): parameters and their share of the tabular count, the final
    exact return and MSE (mean, lo, hi), each seed's env steps to 95% of the optimum (None where
    never), how many seeds got there, where the mean MSE curve settles, and the seeds."""
    by_name = {name: [r for r in rows if r["config_index"] == i] for i, name in enumerate(names)}
    logs = {name: [r["log"] for r in runs] for name, runs in by_name.items()}
    reach = summarize_steps(logs, 0.95 * reference.optimum, "exact_return", keys=("env_steps",))
    out = {}
    for name, runs in by_name.items():
        band = curve_band(logs[name], "bellman_updates", "mse", log=True)
        steps = reach[name]["env_steps"]
        out[name] = {
            "parameters": runs[0]["parameters"],
            "share_of_tabular": runs[0]["parameters"] / reference.tabular_parameters,
            "final_return": mean_ci95([r["final_exact_return"] for r in runs]),
            "final_mse": mean_ci95([r["final_mse"] for r in runs]),
            "steps_to_95pct": steps["values"],
            "seeds_reaching_95pct": steps["n_reached"],
            "mse_settles_at_bellman_updates": settle_point(band["x"], band["mean"]),
            "budget_env_steps": runs[0]["log"][-1]["env_steps"],
            "n_seeds": len(runs),
            "seeds": [r["seed"] for r in runs],
        }
    return out
