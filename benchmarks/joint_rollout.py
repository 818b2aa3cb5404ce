"""What notebook 04's log rows cost: greedy rollouts of a corrected joint policy on the fixed
evaluation tasks, the network run on every episode at every step against on the episodes that
still have a drone flying (``learn.policy.JointQPolicy.act``).

Setup: ``study.correction.settings`` at the full profile, the 10x10 settings with 3 and 5
drones on the curriculum-DQN base seed 0, delta's last layer drawn at scale 0.01 (so that it
moves some actions), the 1,000 evaluation tasks, one thread; each side twice, alternated.
Prints each rollout's wall time and mean return (the same on both sides: the same actions).

Run: ``python benchmarks/joint_rollout.py`` from the repo root (the committed bases). Not part
of ``make bench``.
"""

from __future__ import annotations

import time

import torch

from dronelib.learn.correction import evaluation_tasks, network_factory
from dronelib.learn.policy import JointQPolicy
from dronelib.study.correction import full_setting
from dronelib.study.pipeline import REPO_ROOT


class EveryEpisode(JointQPolicy):
    """The greedy joint policy with the network run on every episode, ended or not."""

    def act(self, env):
        return self.digits[self.q_values(env).argmax(axis=1)]


def main():
    torch.set_num_threads(1)
    for key in ("10x10_n3", "10x10_n5"):
        run = full_setting(key, REPO_ROOT).run
        cfg = run.correction.with_(dqn={"seed": 0})
        net = network_factory(cfg, run.single(0))(0, 5**cfg.n_agents)
        torch.manual_seed(1)
        with torch.no_grad():
            net.delta.net[-1].weight.normal_(0.0, 0.01)
        delivery = cfg.delivery()
        tasks = evaluation_tasks(delivery, cfg.eval_tasks, cfg.eval_seed)
        for _ in range(2):
            for label, kind in (("every episode", EveryEpisode), ("flying only", JointQPolicy)):
                started = time.perf_counter()
                returns = tasks.rollout(kind(net, delivery, cfg.obs)).returns
                wall = time.perf_counter() - started
                print(f"{key}, {label}: {wall:.2f} s, mean return {returns.mean():.6f}")


if __name__ == "__main__":
    main()
