"""``score(policy, suite)``: how far any single-drone policy is from optimal, task by task, exactly.

A policy that is a function of the observation is tabulated over every state a drone can be in
on the suite's tasks (each (phase, fuel >= 1, free cell)), and its table is evaluated by
backward induction (``SingleDroneModel.evaluate``): the expected discounted return of each task
from its start, with no rollout noise. What a policy may be:

- a ``torch.nn.Module`` from one drone's observation (``obs``: ``"raw"``, ``"onehot"`` or
  ``"relative"``, the encodings of ``dronelib.env.encoders`` and of ``DeliveryGymEnv(obs=...)``)
  to 5 scores, one per action (do nothing, up, down, left, right); the policy is the best
  allowed score (a flying drone may only move, as every dronelib learner acts);
- a path to a dronelib network file (``save_q_network``: its ``obs`` is read from it);
- a Stable-Baselines3 or sb3-contrib model, or the path of its ``.zip`` with ``algo``: its
  ``model.predict(obs, deterministic=True)`` (with ``action_masks=`` for ``MaskablePPO``), on
  observations of ``obs`` as the Gymnasium face gives them;
- a callable ``policy(obs, mask) -> actions`` on a batch: (K, D) observations and (K, 5) bool
  masks of the allowed actions, returning (K,) integer actions.

An action that is not allowed (doing nothing while flying) is replaced by a uniformly random
move, as ``DeliveryGymEnv(invalid_action="random")`` does, and the evaluation counts that
exactly; the report says in how many states the policy chose one (``invalid_action_states``).
"""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dronelib.benchmark.suites import BENCHMARK_VERSION, Suite, success_config
from dronelib.benchmark.suites import suite as get_suite
from dronelib.common.checks import check_int
from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import check_obs, encode
from dronelib.env.moves import N_ACTIONS, NOOP
from dronelib.learn.dqn import QNetwork
from dronelib.learn.policy import greedy_table, load_q_network, policy_table
from dronelib.solve.analysis import score_summary
from dronelib.solve.single_drone import SingleDroneModel

ALGOS = ("dqn", "ppo", "a2c", "maskable_ppo")
"""``algo`` values for a Stable-Baselines3 / sb3-contrib ``.zip``."""
CHUNK = 65_536
"""About how many states a call of a policy gets while it is tabulated."""


def _sb3_class(algo: str):
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS} for a .zip model, got {algo!r}")
    try:
        if algo == "maskable_ppo":
            from sb3_contrib import MaskablePPO

            return MaskablePPO
        import stable_baselines3

        return getattr(stable_baselines3, algo.upper())
    except ImportError as error:
        raise ImportError(
            f"algo={algo!r} needs "
            f"{'sb3-contrib' if algo == 'maskable_ppo' else 'stable-baselines3'} installed"
        ) from error


def as_actor(policy, obs: str | None = None, algo: str | None = None):
    """``(act, obs)``: ``act(obs_batch, mask) -> (K,) actions`` for any policy of the module
    docstring, and the observation kind it reads; a dronelib ``QNetwork`` (or its file) is
    returned as the network itself, which ``greedy_table`` tabulates directly."""
    if isinstance(policy, str | Path):
        path = Path(policy)
        if not path.is_file():
            raise FileNotFoundError(f"policy: no file at {path}")
        if path.suffix == ".zip":
            if algo is None:
                raise ValueError(f"algo: a .zip model needs its algorithm, one of {ALGOS}")
            policy = _sb3_class(algo).load(str(path), device="cpu")
        else:
            network, _, meta = load_q_network(path, "policy network file")
            return network, check_obs(meta["obs"]) if obs is None else check_obs(obs)
    obs = check_obs("relative" if obs is None else obs)
    if isinstance(policy, QNetwork):
        return policy.eval(), obs
    if hasattr(policy, "predict"):
        masked = "action_masks" in inspect.signature(policy.predict).parameters

        def act(x, mask):
            kw = {"action_masks": mask} if masked else {}
            return policy.predict(x, deterministic=True, **kw)[0]

        return act, obs
    if isinstance(policy, nn.Module):
        module = policy.eval()

        def act(x, mask):
            with torch.inference_mode():
                scores = module(torch.from_numpy(np.asarray(x, np.float32))).float().numpy()
            if scores.shape != mask.shape:
                raise ValueError(
                    f"policy: the module must map one drone's observation to {N_ACTIONS} "
                    f"scores, got output shape {scores.shape}"
                )
            return np.where(mask, scores, -np.inf).argmax(axis=1)

        return act, obs
    if callable(policy):
        return policy, obs
    raise TypeError(
        "policy must be a torch.nn.Module, an SB3 model, a callable (obs, mask) -> actions, "
        f"or the path of a saved model, got {type(policy).__name__}"
    )


def action_table(act, config: DeliveryConfig, obs: str, packets, dests) -> tuple[np.ndarray, int]:
    """(K, 2, F + 1, C) ``act``'s actions at every active state of K tasks
    (``learn.policy.policy_table``; do-nothing 0 where it chose one while flying), and in how
    many of the tasks' (phase, fuel >= 1, free cell) states it chose that forbidden action."""
    g = config.grid

    def choose(states):
        x = encode(states, obs, g.width, g.height, config.f_max) if obs != "raw" else states
        mask = np.ones((len(states), N_ACTIONS), bool)
        mask[:, NOOP] = False  # every tabulated drone flies
        actions = np.asarray(act(x, mask)).reshape(-1).astype(np.int64)
        if actions.shape != (len(states),) or actions.min() < 0 or actions.max() >= N_ACTIONS:
            raise ValueError(
                f"policy: must return one action in 0..{N_ACTIONS - 1} per observation, got "
                f"shape {actions.shape} with values in [{actions.min()}, {actions.max()}]"
            )
        return actions

    tasks_a_call = max(1, CHUNK // (config.f_max * g.n_cells))
    table = policy_table(choose, config, packets, dests, chunk=tasks_a_call, blocked=NOOP)
    free = np.flatnonzero(~g.blocked.reshape(-1))
    invalid = int((table[:, :, 1:][..., free] == NOOP).sum())
    return table, invalid


def score(
    policy,
    suite="delivery-10x10-v1",
    obs: str | None = None,
    algo: str | None = None,
    first: int | None = None,
):
    """The exact report of ``policy`` (module docstring) on ``suite`` (a name of ``SUITES``).

    ``first``: score only the suite's first ``first`` tasks (a quick look; a published figure
    uses all of them, the default).

    ``ratio_to_optimum`` (mean value over mean optimum), ``regret_mean`` / ``regret_ci95`` (per
    task, the optimum minus the policy's value), ``normalized_score`` (0 the uniformly random
    policy, 1 the optimum), ``success_rate`` / ``optimal_success_rate`` (exact probabilities of
    a delivery within the horizon), ``invalid_action_states``, ``regret`` (the per-task list),
    ``n_tasks``, ``suite``, ``suite_hash``, ``obs`` and ``benchmark_version``.
    """
    s: Suite = get_suite(suite)
    cfg = s.config
    n = s.n_tasks if first is None else check_int("first", first, 1)
    if n > s.n_tasks:
        raise ValueError(f"first must be at most the suite's {s.n_tasks} tasks, got {n}")
    act, obs = as_actor(policy, obs, algo)
    starts, packets, dests = (a[:n] for a in s.tasks())
    if isinstance(act, QNetwork):
        table, invalid = greedy_table(act, cfg, packets, dests, obs), 0
    else:
        table, invalid = action_table(act, cfg, obs, packets, dests)
    model = SingleDroneModel.of(cfg)
    value = model.evaluate(packets, dests, table, noop_moves_randomly=True).start_value(starts)
    success = SingleDroneModel.of(success_config(cfg))
    p_policy = success.evaluate(packets, dests, table, noop_moves_randomly=True)
    scores = score_summary(
        value,
        s.optima()[:n],
        s.random_values()[:n],
        p_policy.start_value(starts),
        s.optimal_success()[:n],
    )
    return {
        "suite": s.name,
        "suite_hash": s.content_hash(),
        "benchmark_version": BENCHMARK_VERSION,
        "obs": obs,
        "n_tasks": n,
        **scores,
        "invalid_action_states": invalid,
        "regret": scores["regret"].tolist(),
    }
