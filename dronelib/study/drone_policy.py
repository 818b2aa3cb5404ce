"""The study's PPO drone policy runs: exact scores along the way, saved networks reused.

``exact_scorer(delivery, n_tasks, seed)`` scores a network's greedy policy *exactly* on fixed
random tasks against their optimum (``ratio_to_optimum``, ``regret_mean``); it is the
``eval_fn`` of every PPO run, so each learning curve is measured without rollout noise.
``load_or_train_ppo(config, path, scorer)`` reads a network saved by an earlier run of the
same config (its hash is in the file) or trains it and saves it, with its log and training
wall time: ``make all`` reuses committed networks, and a corrupt file stops the run
(``dronelib.common.io.CorruptFileError``) instead of being replaced.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.learn.policy import (
    greedy_policy_values,
    load_q_network,
    network_hash,
    save_q_network,
)
from dronelib.learn.ppo import PPOConfig, train_ppo
from dronelib.solve.exact import task_values

FORMAT = "dronelib.ppo/1"
log = logging.getLogger(__name__)


def exact_scorer(delivery: DeliveryConfig, n_tasks: int, seed: int, obs: str = "relative"):
    """A function ``network -> {"ratio_to_optimum", "regret_mean"}`` on ``n_tasks`` fixed
    one-drone tasks of ``delivery`` (``DeliveryEnv(delivery, n_tasks, seed)``)."""
    env = DeliveryEnv(delivery.with_(n_agents=1), n_tasks, seed)
    starts, packets, dests = env.cell[:, 0], env.task_packet[:, 0], env.task_dest[:, 0]
    optimum = task_values(delivery, starts, packets, dests)

    def score(network) -> dict:
        value = greedy_policy_values(network, delivery, starts, packets, dests, obs)
        return {
            "ratio_to_optimum": float(value.mean() / optimum.mean()),
            "regret_mean": float((optimum - value).mean()),
        }

    return score


@dataclass
class PPORun:
    """A PPO run as the study uses it: the greedy actor, its log and training wall time."""

    config: PPOConfig
    actor: torch.nn.Module
    log: list[dict]
    wall_s: float
    loaded: bool


def load_or_train_ppo(
    config: PPOConfig, path, delivery: DeliveryConfig | None = None, scorer=None, progress=False
) -> PPORun:
    """The actor saved in ``path`` when its stored hash is this run's; else train and save."""
    delivery = DeliveryConfig() if delivery is None else delivery.with_(n_agents=1)
    path = Path(path)
    wanted = network_hash(config, delivery)
    if path.exists():
        actor, _, meta = load_q_network(path)
        if meta.get("learner") == "ppo" and meta["config_hash"] == wanted:
            return PPORun(config, actor, meta["log"], float(meta["train_wall_s"]), True)
        log.warning("%s holds another run's network: training it again and replacing it", path)
    result = train_ppo(config, delivery, eval_fn=scorer, progress=progress)
    save_q_network(
        path,
        result.actor,
        delivery,
        asdict(config),
        config.obs,
        format=FORMAT,
        learner="ppo",
        train_wall_s=result.wall_s,
        log=result.log,
    )
    return PPORun(config, result.actor, result.log, result.wall_s, False)


def ppo_model_path(out_dir, seed: int) -> Path:
    """Where notebook 05 keeps PPO seed ``seed``: ``<out_dir>/models/ppo_seed<seed>.pt``."""
    return Path(out_dir).resolve() / "models" / f"ppo_seed{int(seed)}.pt"


def final_scores(run: PPORun) -> dict:
    """The last log row's exact scores and counters."""
    last = run.log[-1]
    keys = ("env_steps", "updates", "samples", "ratio_to_optimum", "regret_mean")
    return {k: last[k] for k in keys if k in last} | {"train_wall_s": run.wall_s}
