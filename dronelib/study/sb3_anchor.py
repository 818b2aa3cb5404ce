"""An outside anchor beside the study's DQN: Stable-Baselines3's DQN on the rendezvous.

If our DQN fails where SB3's succeeds under the same settings, the fault is ours, not the
paper's; if both land together, the verdict is about the settings and the paper. So notebook 02
trains SB3's ``DQN`` on the Gymnasium face of the rendezvous (``"dronelib/Rendezvous-v0"``,
``env.adapters.RendezvousGymEnv``) with the chosen C1 settings, and scores its greedy Q-network
with the study's own exact evaluator (``learn.policy.rendezvous_greedy_values``): no rollouts.

``sb3_dqn_kwargs`` maps a ``DQNConfig`` onto SB3's arguments. The two learners then differ in
what SB3 does not offer, and the notebook says so:

- SB3's DQN bootstraps from the target network's own max (no double DQN);
- SB3 counts ``target_update_interval`` in env steps, ours in gradient steps: the map keeps the
  same number of env steps between target updates;
- SB3 starts epsilon's decay at step 0 and trains ``gradient_steps`` every ``train_freq`` vector
  steps, which gives the same gradient steps per env step as ours.

SB3 is a dev dependency (``pip install -e .[dev]``); without it ``train_sb3_rendezvous`` stops
with an ImportError that says so.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from dronelib.env.adapters import RendezvousGymEnv
from dronelib.learn.dqn import DQNConfig
from dronelib.learn.policy import rendezvous_greedy_values
from dronelib.study.rendezvous import RendezvousConfig, rendezvous_reference


def sb3_dqn_kwargs(dqn: DQNConfig) -> dict:
    """SB3 ``DQN(...)`` keyword arguments for the settings of ``dqn`` (module docstring)."""
    per_vector_step = dqn.num_envs * dqn.gradient_steps / dqn.train_every
    if per_vector_step < 1 and dqn.train_every % dqn.num_envs:
        raise ValueError(
            f"train_every ({dqn.train_every}) must be a multiple of num_envs ({dqn.num_envs}) "
            f"when a vector step holds less than one gradient step"
        )
    if per_vector_step >= 1:
        train_freq, gradient_steps = 1, round(per_vector_step)
    else:
        train_freq, gradient_steps = dqn.train_every // dqn.num_envs, dqn.gradient_steps
    env_steps_per_gradient_step = dqn.train_every / dqn.gradient_steps
    return {
        "learning_rate": dqn.lr,
        "buffer_size": dqn.buffer_size,
        "learning_starts": dqn.learning_starts,
        "batch_size": dqn.batch_size,
        "gamma": dqn.gamma,
        "train_freq": (train_freq, "step"),
        "gradient_steps": gradient_steps,
        "target_update_interval": max(
            round(dqn.target_update_every * env_steps_per_gradient_step), 1
        ),
        "exploration_fraction": dqn.eps_decay_fraction,
        "exploration_initial_eps": dqn.eps_start,
        "exploration_final_eps": dqn.eps_end,
        "max_grad_norm": dqn.max_grad_norm,
        "policy_kwargs": {"net_arch": list(dqn.hidden)},
    }


def train_sb3_rendezvous(config: RendezvousConfig, seed: int) -> dict:
    """SB3's DQN on the rendezvous of ``config`` with its ``dqn`` settings and ``seed``.

    Returns ``final_exact_return`` (the greedy policy's exact return from a uniformly random
    non-terminal start, as ``study.rendezvous`` scores ours), ``optimum`` (mean V* over those
    starts), ``kwargs`` (what SB3 was given) and ``wall_s``."""
    try:
        from stable_baselines3 import DQN
        from stable_baselines3.common.env_util import make_vec_env
    except ImportError as error:  # a dev dependency
        raise ImportError(
            "the SB3 anchor needs stable-baselines3: pip install -e .[dev]"
        ) from error
    dqn = dataclasses.replace(config.dqn, seed=int(seed))
    reference = rendezvous_reference(config.n_agents, dqn.gamma)
    env = make_vec_env(
        RendezvousGymEnv,
        n_envs=dqn.num_envs,
        seed=int(seed),
        env_kwargs={"problem": reference.problem},
    )
    kwargs = sb3_dqn_kwargs(dqn)
    model = DQN("MlpPolicy", env, seed=int(seed), device="cpu", verbose=0, **kwargs)
    start = time.perf_counter()
    model.learn(total_timesteps=dqn.total_env_steps)
    wall_s = time.perf_counter() - start
    values = rendezvous_greedy_values(model.q_net, reference.problem)
    return {
        "final_exact_return": float(np.mean(values[reference.states])),
        "optimum": reference.optimum,
        "kwargs": kwargs,
        "wall_s": wall_s,
    }
