"""The sizes of every notebook in each profile: ``full`` (the study) and ``smoke`` (the same cells
at a size CI runs in seconds; its numbers mean nothing).

``PROFILES[notebook][profile]`` is a frozen dataclass of that notebook's sizes; a notebook reads
its own with ``sizes(notebook, profile)`` (``notebook`` is the file stem, e.g. ``"02_dqn"``).
``study_config(profile, seed)`` is the curriculum run that makes the study's drone policy:
notebook 05 trains it and notebook 06 loads it, so both get the same config.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from dronelib.assign.ga import GAConfig
from dronelib.common.checks import check_int
from dronelib.learn.bench import BenchConfig
from dronelib.learn.critic import CriticConfig
from dronelib.learn.curriculum import STUDY_DQN, CurriculumConfig
from dronelib.learn.ppo import PPOConfig


@dataclass(frozen=True)
class Sizes:
    """One notebook's sizes in one profile; every field is a count (an int >= 1) or a tuple of
    them."""

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            for i, item in enumerate(value if isinstance(value, tuple) else (value,)):
                name = f"{field.name}[{i}]" if isinstance(value, tuple) else field.name
                check_int(name, item, 1)


@dataclass(frozen=True)
class MDPSizes(Sizes):
    """Notebook 01: the MDPs and their exact solutions."""

    n_tasks: int
    """Random 10x10 delivery tasks whose exact optimum is reported."""


@dataclass(frozen=True)
class DQNSizes(Sizes):
    """Notebook 02: DQN on the rendezvous, two network sizes (C1) and the grid search (C2)."""

    c1_steps: int
    """Env steps of each network-size run."""
    c1_seeds: int
    """Seeds per network size."""
    c1_every: int
    """Env steps between log rows of the network-size runs."""
    c1_tuning_seeds: int
    """Tuning seeds of the C1 settings' protocol (``study.tuning``)."""
    anchor_seeds: int
    """Seeds of SB3's DQN on the chosen C1 settings (``study.sb3_anchor``)."""
    grid_steps: int
    """Env steps of each grid-search run."""
    grid_seeds: int
    """Seeds per grid-search config."""
    grid_every: int
    """Env steps between log rows of the grid-search runs."""


@dataclass(frozen=True)
class PERSizes(Sizes):
    """Notebook 03: PER on the rendezvous (C3) and one drone on 10x10 (C5)."""

    per_seeds: int
    """Seeds per PER alpha."""
    per_env_steps: int
    """Env steps of each PER run."""
    per_eval_every: int
    """Env steps between log rows of the PER runs."""
    per_tuning_seeds: int
    """Tuning seeds of the C3 settings' protocol (``study.tuning``), run at alpha 0."""
    d10_env_steps: int
    """Env steps of the single-drone 10x10 run."""
    d10_eval_every: int
    """Env steps between its log rows."""
    d10_tasks: int
    """Fixed 10x10 tasks that score it."""
    d10_seeds: int
    """Seeds of the single-drone 10x10 run with the chosen settings."""
    d10_tuning_seeds: int
    """Tuning seeds of each C5 trial (``per.C5_SPACE``)."""


@dataclass(frozen=True)
class CurriculumSizes(Sizes):
    """Notebook 05: the curriculum against plain DQN (C8), and the study's drone policy (the
    curriculum run of ``study_config``, which notebook 06 loads)."""

    n_seeds: int
    """Seeds per method."""
    c8_tuning_seeds: int
    """Tuning seeds of C8's protocol (``study.curriculum``), the same for both arms."""
    policy_tasks: int
    """Random 10x10 tasks that score the drone policy."""
    total_env_steps: int
    """Env steps of each run, all levels together."""
    level_steps: tuple[int, ...]
    """Most env steps of each level before the last."""
    eval_every: int
    """Env steps between log rows."""
    learning_starts: int
    """Env steps before the first gradient step (of each level)."""
    eval_tasks: int
    """Fixed level-3 tasks that score every log row."""
    level_eval_tasks: int
    """Fixed tasks of the current level for the promotion test."""
    ppo_env_steps: int
    """Env steps of each PPO run (``ppo_config``)."""
    ppo_eval_every: int
    """Env steps between a PPO run's exact scores."""
    ppo_num_envs: int
    """Episodes PPO steps together."""
    ppo_num_steps: int
    """Steps per episode slot in each PPO rollout."""
    ppo_minibatch: int
    """Transitions per PPO gradient step."""
    bench_steps: int
    """Gradient steps of each upper-bound bench fit (``bench_configs``)."""
    bench_long_steps: int
    """Gradient steps of the bench's longest fit (the upper bound)."""
    bench_train_tasks: int
    """Tasks whose exact Q* the bench fits."""
    bench_eval_tasks: int
    """Held-out tasks that score each bench fit exactly."""
    critic_train_tasks: int
    """Tasks whose exact values of the drone policy its critic is fitted to (``critic_config``)."""
    critic_steps: int
    """Gradient steps of the critic's fit."""
    critic_eval_tasks: int
    """Held-out tasks the critic is tracked on."""


@dataclass(frozen=True)
class CorrectionSizes(Sizes):
    """Notebook 04: deep correction on 5x5 (Fig. 11) and 10x10 (Fig. 12b)."""

    n_seeds: int
    """Seeds per curve (correction seed s sits on base seed s % 3)."""
    tuning_seeds: tuple[int, ...]
    """Seeds of the L2 coefficient's tuning runs, disjoint from the reported ones."""
    base_env_steps: int
    """Env steps of the 5x5 single-drone DQN (the base network of the 5x5 corrections)."""
    base_eval_every: int
    """Env steps between its log rows (each scores it exactly)."""
    base_eval_tasks: int
    """Tasks its log rows score it on."""
    small_env_steps: int
    """Env steps of each 5x5 correction run."""
    small_eval_every: int
    """Env steps between their log rows."""
    large_env_steps: int
    """Env steps of each 10x10 run with 3 drones (correction and joint DQN)."""
    five_env_steps: int
    """Env steps of each 10x10 correction run with 5 drones."""
    large_eval_every: int
    """Env steps between the log rows of the 10x10 runs."""
    small_eval_tasks: int
    """Fixed 5x5 joint tasks each log row scores the greedy joint policy on."""
    large_eval_tasks: int
    """Fixed 10x10 joint tasks each log row scores the greedy joint policy on."""
    validation_tasks: int
    """Fixed joint tasks of another seed each log row also scores, on either map: they choose
    the kept network (``CorrectionConfig.validation_tasks``)."""


@dataclass(frozen=True)
class GASizes(Sizes):
    """Notebook 06: GA packet distribution for 2 to 10 drones (C9-C12)."""

    scenarios: int
    """Random scenarios per drone count."""
    generations: int
    """GA generations at most (it stops earlier when the best has not improved for
    ``GAConfig.patience`` generations)."""


@dataclass(frozen=True)
class ScalingSizes(Sizes):
    """Notebook 07: assignment against fleet size and continuous operation (issue #13)."""

    fleet_sizes: tuple
    """Fleet sizes of the assignment sweep (above 1000 only greedy nearest, time only)."""
    fleet_seeds: int
    """Random fleets (seeds) per fleet size."""
    ga_max_agents: int
    """Largest fleet the paper's GA (K rollouts) runs on."""
    ga_generations: int
    """Generations at most of both GAs."""
    dispatch_drones: int
    """Drones of each continuous-operation episode."""
    dispatch_episodes: int
    """Independent episodes per arrival rate and dispatcher."""
    dispatch_steps: int
    """Steps of each continuous-operation episode."""
    dispatch_tuning_episodes: int
    """Episodes per arrival rate and tuning seed of the stranded cost's protocol."""
    risk_tasks: int
    """Tasks of the map whose least risk is computed: a fixed sample of this many, or all of
    them when the map has no more (10x10: 8010)."""


@dataclass(frozen=True)
class BenchmarkSizes(Sizes):
    """Notebook 08: the leaderboard on the published suites (``study.leaderboard``)."""

    score_tasks: int
    """Tasks of each suite scored: its first ``score_tasks`` (all 1000 in the full profile)."""
    peer_steps_10x10: int
    """Env steps each peer (SB3 DQN, MaskablePPO) trains on the 10x10 suite's map."""
    peer_steps_5x5: int
    """Env steps each peer trains on the 5x5 suite's map."""
    peer_envs: int
    """Envs MaskablePPO steps together (``leaderboard.PeerConfig.n_envs``); each rollout holds
    sb3-contrib's 2048 steps of every env, however few env steps the run is given."""
    bench_steps: int
    """Gradient steps of the upper-bound bench's fit on each suite's map."""
    bench_train_tasks: int
    """Tasks whose exact optimal moves the bench fits."""


PROFILES = {
    "01_mdp": {"full": MDPSizes(n_tasks=1000), "smoke": MDPSizes(n_tasks=100)},
    "02_dqn": {
        "full": DQNSizes(
            c1_steps=40_000,
            c1_seeds=10,
            c1_every=1000,
            c1_tuning_seeds=2,
            anchor_seeds=3,
            grid_steps=5_000,
            grid_seeds=5,
            grid_every=250,
        ),
        "smoke": DQNSizes(
            c1_steps=600,
            c1_seeds=2,
            c1_every=200,
            c1_tuning_seeds=1,
            anchor_seeds=1,
            grid_steps=200,
            grid_seeds=2,
            grid_every=100,
        ),
    },
    "03_per": {
        "full": PERSizes(
            per_seeds=10,
            per_env_steps=48_000,
            per_eval_every=1_000,
            per_tuning_seeds=2,
            d10_env_steps=5_632_000,
            d10_eval_every=512_000,
            d10_tasks=1000,
            d10_seeds=3,
            d10_tuning_seeds=2,
        ),
        "smoke": PERSizes(
            per_seeds=2,
            per_env_steps=1_024,
            per_eval_every=256,
            per_tuning_seeds=1,
            d10_env_steps=10_240,
            d10_eval_every=5_120,
            d10_tasks=50,
            d10_seeds=1,
            d10_tuning_seeds=1,
        ),
    },
    "05_curriculum": {
        "full": CurriculumSizes(
            n_seeds=3,
            c8_tuning_seeds=2,
            policy_tasks=1000,
            total_env_steps=4_000_000,
            level_steps=(300_000, 800_000),
            eval_every=100_000,
            learning_starts=5_000,
            eval_tasks=300,
            level_eval_tasks=200,
            ppo_env_steps=80_000_000,
            ppo_eval_every=8_000_000,
            ppo_num_envs=4096,
            ppo_num_steps=8,
            ppo_minibatch=8192,
            bench_steps=10_000,
            bench_long_steps=40_000,
            bench_train_tasks=2_000,
            bench_eval_tasks=300,
            critic_train_tasks=2_000,
            critic_steps=10_000,
            critic_eval_tasks=1_000,
        ),
        "smoke": CurriculumSizes(
            n_seeds=2,
            c8_tuning_seeds=1,
            policy_tasks=100,
            total_env_steps=5_120,
            level_steps=(1_024, 1_536),
            eval_every=1_024,
            learning_starts=512,
            eval_tasks=30,
            level_eval_tasks=30,
            ppo_env_steps=16_384,
            ppo_eval_every=8_192,
            ppo_num_envs=256,
            ppo_num_steps=8,
            ppo_minibatch=512,
            bench_steps=100,
            bench_long_steps=200,
            bench_train_tasks=50,
            bench_eval_tasks=30,
            critic_train_tasks=50,
            critic_steps=200,
            critic_eval_tasks=30,
        ),
    },
    "04_correction": {
        "full": CorrectionSizes(
            n_seeds=5,
            tuning_seeds=(100, 101),
            base_env_steps=1_000_000,
            base_eval_every=100_000,
            base_eval_tasks=300,
            small_env_steps=24_000,
            small_eval_every=3_000,
            large_env_steps=66_000,
            five_env_steps=6_000,
            large_eval_every=8_250,
            small_eval_tasks=1_000,
            large_eval_tasks=1_000,
            validation_tasks=500,
        ),
        "smoke": CorrectionSizes(
            n_seeds=2,
            tuning_seeds=(3,),
            base_env_steps=4_096,
            base_eval_every=2_048,
            base_eval_tasks=16,
            small_env_steps=512,
            small_eval_every=256,
            large_env_steps=512,
            five_env_steps=256,
            large_eval_every=256,
            small_eval_tasks=16,
            large_eval_tasks=8,
            validation_tasks=8,
        ),
    },
    "06_ga": {
        "full": GASizes(scenarios=200, generations=GAConfig.generations),
        "smoke": GASizes(scenarios=8, generations=4),
    },
    "07_scaling": {
        "full": ScalingSizes(
            fleet_sizes=(2, 10, 30, 100, 300, 1000, 10_000),
            fleet_seeds=5,
            ga_max_agents=1000,
            ga_generations=GAConfig.generations,
            dispatch_drones=10,
            dispatch_episodes=30,
            dispatch_steps=1000,
            dispatch_tuning_episodes=8,
            risk_tasks=10_000,
        ),
        "smoke": ScalingSizes(
            fleet_sizes=(2, 10, 30),
            fleet_seeds=2,
            ga_max_agents=10,
            ga_generations=4,
            dispatch_drones=4,
            dispatch_episodes=4,
            dispatch_steps=60,
            dispatch_tuning_episodes=2,
            risk_tasks=128,
        ),
    },
    "08_benchmark": {
        "full": BenchmarkSizes(
            score_tasks=1000,
            peer_steps_10x10=200_000,
            peer_steps_5x5=100_000,
            peer_envs=8,
            bench_steps=5_000,
            bench_train_tasks=2_000,
        ),
        "smoke": BenchmarkSizes(
            score_tasks=40,
            peer_steps_10x10=600,
            peer_steps_5x5=600,
            peer_envs=1,
            bench_steps=50,
            bench_train_tasks=50,
        ),
    },
}
"""Notebook (file stem) -> profile -> that notebook's sizes."""


def sizes(notebook: str, profile: str) -> Sizes:
    """The sizes of ``notebook`` (e.g. ``"02_dqn"``) in ``profile`` (``"full"`` or ``"smoke"``)."""
    if notebook not in PROFILES:
        raise ValueError(f"notebook must be one of {sorted(PROFILES)}, got {notebook!r}")
    table = PROFILES[notebook]
    if profile not in table:
        raise ValueError(f"profile must be one of {sorted(table)}, got {profile!r}")
    return table[profile]


def study_config(profile: str, seed: int = 0) -> CurriculumConfig:
    """The curriculum run that makes the study's drone policy: ``STUDY_DQN`` with the
    ``profile``'s sizes of notebook 05, the relative observation, promotion at 90% success,
    seed ``seed``.

    Notebook 05 trains it and saves it; notebook 06 loads it through
    ``learn.curriculum.load_or_train_curriculum``, which retrains when the saved file's hash is
    not this config's.
    """
    size = sizes("05_curriculum", profile)
    dqn = dataclasses.replace(
        STUDY_DQN,
        seed=int(seed),
        total_env_steps=size.total_env_steps,
        eval_every=size.eval_every,
        learning_starts=size.learning_starts,
    )
    return CurriculumConfig(
        dqn=dqn,
        # The relative encoding (one-hot plus offsets to the packet and the delivery point):
        # on single 4M-step runs it reached a greedy success rate of 0.61-0.67 on the level-3
        # evaluation tasks where the plain one-hot code reached 0.55 (optimal: 0.72).
        obs="relative",
        level_steps=size.level_steps,
        thresholds=(0.9, 0.9),
        level_eps_start=(0.3, 0.2),
        eval_tasks=size.eval_tasks,
        level_eval_tasks=size.level_eval_tasks,
    )


def ppo_config(profile: str, seed: int = 0) -> PPOConfig:
    """The PPO run of notebook 05 (``learn.ppo``'s defaults, the study's drone learner) at the
    ``profile``'s sizes, seed ``seed``. The full profile's env steps are sized to stay inside
    the drone policy's 15-minute training budget at the slowest speed measured on the study's
    2-core machine (``docs/performance.md``).

    The smoke profile computes in float32: a CPU without bf16 units (CI's, this study's)
    emulates bfloat16 products many times slower (docs/performance.md), and smoke numbers
    mean nothing."""
    size = sizes("05_curriculum", profile)
    return PPOConfig(
        seed=int(seed),
        total_env_steps=size.ppo_env_steps,
        eval_every=size.ppo_eval_every,
        num_envs=size.ppo_num_envs,
        num_steps=size.ppo_num_steps,
        minibatch_size=size.ppo_minibatch,
        threads=2 if profile == "full" else 1,
        bf16=profile == "full",
    )


def critic_config(profile: str) -> CriticConfig:
    """The critic of the drone policy (``learn.critic``: fitted to the frozen greedy actor's
    exact values) at the ``profile``'s sizes of notebook 05."""
    size = sizes("05_curriculum", profile)
    return CriticConfig(
        train_tasks=size.critic_train_tasks,
        gradient_steps=size.critic_steps,
        eval_tasks=size.critic_eval_tasks,
        eval_every=max(1, size.critic_steps // 4),
    )


def bench_configs(profile: str) -> list[BenchConfig]:
    """Notebook 05's upper-bound bench (``dronelib.learn.bench``): the study's network
    (``QNetwork`` (256, 256) on the relative observation) fitted onto exact targets by each loss
    on uniform states, by regression on the optimal policy's states, and by classification for
    longer (the bound it reports)."""
    size = sizes("05_curriculum", profile)
    common = dict(train_tasks=size.bench_train_tasks, eval_tasks=size.bench_eval_tasks)
    short = dict(common, gradient_steps=size.bench_steps, eval_every=max(1, size.bench_steps // 4))
    return [
        BenchConfig(loss="regression", states="uniform", **short),
        BenchConfig(loss="regression", states="optimal", **short),
        BenchConfig(loss="advantage", states="uniform", **short),
        BenchConfig(loss="classification", states="uniform", **short),
        BenchConfig(
            loss="classification",
            states="uniform",
            gradient_steps=size.bench_long_steps,
            eval_every=max(1, size.bench_long_steps // 6),
            **common,
        ),
    ]


def leaderboard_bench(profile: str) -> BenchConfig:
    """Notebook 08's upper-bound bench: notebook 05's long fit (classification onto the exact
    optimal moves, uniform states, the study's network) at the ``profile``'s sizes, scored on
    held-out tasks only at its end."""
    size = sizes("08_benchmark", profile)
    return BenchConfig(
        loss="classification",
        states="uniform",
        train_tasks=size.bench_train_tasks,
        eval_tasks=min(size.score_tasks, 100),
        gradient_steps=size.bench_steps,
        eval_every=size.bench_steps,
    )
