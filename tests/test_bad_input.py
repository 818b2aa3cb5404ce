"""Bad input at every boundary: a ValueError whose message names the field (and what it may
be), raised at the boundary, never an error from deep inside numpy or torch.

Each case is ``(id, call, field)``: ``call()`` must raise ValueError and the message must
contain ``field``. Files (corrupt models, results, checkpoints) are in ``test_files.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dronelib.assign.ga import GAConfig, fitness
from dronelib.assign.scenario import random_scenarios
from dronelib.common.checks import check_bool
from dronelib.env.adapters import DeliveryGymEnv, DeliveryParallelEnv, DeliveryVectorEnv
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.maps import parse_map
from dronelib.env.rollout import RandomPolicy, rollout
from dronelib.env.tabular import GridWorld, Rendezvous
from dronelib.learn.curriculum import CurriculumConfig
from dronelib.learn.dqn import DQNConfig
from dronelib.solve.exact import exact_value_matrix, optimal_assignment, task_values
from dronelib.solve.single_drone import solve_single_agent
from dronelib.solve.table_policy import exact_policy
from dronelib.solve.taskset import TaskSet
from dronelib.solve.value_iteration import value_iteration
from dronelib.study.pipeline import StudyRunError, main
from dronelib.study.profiles import sizes
from dronelib.study.rendezvous import RendezvousConfig
from dronelib.study.results import StudyRun

CFG = DeliveryConfig()  # 10x10: flat cell 22 is blocked ("..###.....", row 2)
SCENARIO = random_scenarios(CFG.with_(n_agents=3), 1, seed=0)[0]


def reset_with(**cells):
    env = DeliveryEnv(CFG, batch_size=1, seed=0)
    task = dict(starts=[[0, 0]], packets=[[1, 0]], destinations=[[2, 0]]) | cells
    env.reset(**task)


def step_with(actions):
    DeliveryEnv(CFG, batch_size=1, seed=0).step(actions)


CASES = [
    # DQNConfig
    ("dqn buffer < batch", lambda: DQNConfig(buffer_size=1, batch_size=32), "buffer_size"),
    ("dqn hidden 0", lambda: DQNConfig(hidden=(0,)), "hidden[0]"),
    ("dqn hidden -4", lambda: DQNConfig(hidden=(-4,)), "hidden[0]"),
    ("dqn hidden 32.7", lambda: DQNConfig(hidden=(32.7,)), "hidden[0]"),
    ("dqn hidden str", lambda: DQNConfig(hidden="64"), "hidden"),
    ("dqn per_alpha", lambda: DQNConfig(per_alpha=-0.5), "per_alpha"),
    ("dqn per_beta0", lambda: DQNConfig(per_beta0=1.5), "per_beta0"),
    ("dqn per_eps", lambda: DQNConfig(per_eps=-1), "per_eps"),
    ("dqn per_eps, uniform replay", lambda: DQNConfig(prioritized=False, per_eps=-1), "per_eps"),
    ("dqn lr", lambda: DQNConfig(lr=0.0), "lr"),
    ("dqn lr nan", lambda: DQNConfig(lr=float("nan")), "lr"),
    ("dqn gamma", lambda: DQNConfig(gamma=1.5), "gamma"),
    ("dqn num_envs", lambda: DQNConfig(num_envs=0), "num_envs"),
    ("dqn total steps float", lambda: DQNConfig(total_env_steps=1e5), "total_env_steps"),
    ("dqn double_dqn str", lambda: DQNConfig(double_dqn="no"), "double_dqn"),
    # DeliveryConfig
    ("reward nan", lambda: DeliveryConfig(r_deliver=float("nan")), "r_deliver"),
    ("reward str", lambda: DeliveryConfig(r_move="x"), "r_move"),
    ("reward inf", lambda: DeliveryConfig(r_pick=float("inf")), "r_pick"),
    ("p_act", lambda: DeliveryConfig(p_act=1.2), "p_act"),
    ("f_max", lambda: DeliveryConfig(f_max=0), "f_max"),
    ("n_agents", lambda: DeliveryConfig(n_agents=0), "n_agents"),
    ("too many drones", lambda: DeliveryConfig(map="delivery_5x5", n_agents=9), "n_agents"),
    ("fuel_limit str", lambda: DeliveryConfig(fuel_limit="yes"), "fuel_limit"),
    ("map symbol", lambda: parse_map("..x\n..."), "x"),
    # The env's reset and step
    ("reset start off the map", lambda: reset_with(starts=[[10, 0]]), "starts"),
    ("reset packet blocked", lambda: reset_with(packets=[[2, 2]]), "packets"),
    ("reset packet on its delivery point", lambda: reset_with(destinations=[[1, 0]]), "packets"),
    ("reset start on its packet", lambda: reset_with(packets=[[0, 0]]), "different cells"),
    ("step noop while active", lambda: step_with(np.zeros((1, 1), np.int64)), "actions[0, 0]"),
    ("step shape", lambda: step_with(np.ones((2, 1), np.int64)), "actions"),
    ("step floats", lambda: step_with(np.ones((1, 1))), "actions"),
    # The exact solver's public functions, flat cells
    ("solver packet 100", lambda: solve_single_agent(CFG, [100], [3]), "packets[0]"),
    ("solver packet -1", lambda: solve_single_agent(CFG, [-1], [3]), "packets[0]"),
    ("solver packet blocked", lambda: solve_single_agent(CFG, [22], [3]), "packets[0]"),
    ("solver packet == delivery", lambda: solve_single_agent(CFG, [3], [3]), "packets[0]"),
    ("solver delivery blocked", lambda: solve_single_agent(CFG, [3], [23]), "destinations[0]"),
    ("solver float cells", lambda: solve_single_agent(CFG, [3.0], [4]), "packets"),
    ("task_values start 100", lambda: task_values(CFG, [100], [3], [4]), "starts[0]"),
    ("task_values start -1", lambda: task_values(CFG, [-1], [3], [4]), "starts[0]"),
    (
        "value matrix start",
        lambda: exact_value_matrix(CFG, [[22, 0]], [[1, 2]], [[3, 4]]),
        "starts",
    ),
    # GA
    ("ga population", lambda: GAConfig(population=2), "population"),
    ("ga population 1", lambda: GAConfig(population=1, elite=0), "population"),
    ("ga mutation", lambda: GAConfig(mutation_rate=2.0), "mutation_rate"),
    ("ga rollouts", lambda: GAConfig(rollouts=0), "rollouts"),
    (
        "ga float perms",
        lambda: fitness(SCENARIO, np.array([[0.0, 1.0, 2.0]]), None, CFG),
        "perms",
    ),
    (
        "ga not a permutation",
        lambda: fitness(SCENARIO, np.array([[0, 0, 1]]), None, CFG),
        "perms",
    ),
    # Adapters
    ("gym obs", lambda: DeliveryGymEnv(obs="pixels"), "obs"),
    ("gym invalid mode", lambda: DeliveryGymEnv(invalid_action="ignore"), "invalid_action"),
    ("gym two drones", lambda: DeliveryGymEnv(n_agents=2), "n_agents"),
    ("gym action 5", lambda: gym_step(5), "action"),
    ("gym action float", lambda: gym_step(1.5), "action"),
    ("parallel obs", lambda: DeliveryParallelEnv(obs="pixels"), "obs"),
    # Study configs and parameters
    ("curriculum level steps", lambda: CurriculumConfig(level_steps=(1,)), "level_steps"),
    ("curriculum obs", lambda: CurriculumConfig(obs="pixels"), "obs"),
    ("rendezvous n_agents", lambda: RendezvousConfig(n_agents=0), "n_agents"),
    ("profile name", lambda: sizes("02_dqn", "medium"), "profile"),
    ("profile notebook", lambda: sizes("99_nope", "smoke"), "notebook"),
    ("study run profile", lambda: StudyRun("01_mdp", "medium", ".", [0]), "profile"),
    ("study run claim id", lambda: claim("C13"), "cid"),
    ("study run verdict", lambda: claim("C1", verdict="yes"), "verdict"),
    ("INTERACTIVE 'no'", lambda: check_bool("INTERACTIVE", "no"), "INTERACTIVE"),
    ("INTERACTIVE 1", lambda: check_bool("INTERACTIVE", 1), "INTERACTIVE"),
    # The boundaries of issue #32's held-out list.
    ("taskset-n-tasks-0", lambda: TaskSet(CFG, n_tasks=0), "n_tasks"),
    ("vector-env-num-envs-0", lambda: DeliveryVectorEnv(num_envs=0), "num_envs"),
    ("gridworld-step-reward-nan", lambda: GridWorld(step_reward=float("nan")), "step_reward"),
    (
        "rendezvous-goal-reward-inf",
        lambda: Rendezvous(goal_reward=float("inf")),
        "goal_reward",
    ),
    (
        "assignment-nan",
        lambda: optimal_assignment(np.array([[1.0, np.nan], [0.0, 1.0]])),
        "values",
    ),
    ("assignment-not-square", lambda: optimal_assignment(np.ones((2, 3))), "values"),
    (
        "rollout-gamma-1.5",
        lambda: rollout(DeliveryEnv(CFG, 2, 0), RandomPolicy(0), gamma=1.5),
        "gamma",
    ),
    ("value-iteration-tol-negative", lambda: value_iteration(GridWorld().table(), tol=-1), "tol"),
    ("p-act-string", lambda: DeliveryConfig(p_act="0.8"), "p_act"),
    ("gamma-string", lambda: DeliveryConfig(gamma="0.9"), "gamma"),
    ("per-alpha-1.5", lambda: DQNConfig(per_alpha=1.5), "per_alpha"),
    ("study-run-seed-negative", lambda: StudyRun("01_mdp", "smoke", ".", [-1]), "seed"),
    (
        "parallel-reset-misspelled-option",
        lambda: DeliveryParallelEnv(n_agents=2).reset(seed=0, options={"start": [(0, 0)]}),
        "starts",
    ),
]


def gym_step(action):
    env = DeliveryGymEnv()
    env.reset(seed=0)
    env.step(action)


def claim(cid, verdict="partly"):
    StudyRun("01_mdp", "smoke", ".", [0]).claim(cid, "p", 1.0, None, None, verdict)


@pytest.mark.parametrize("call, field", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_names_the_field(call, field):
    with pytest.raises(ValueError) as error:
        call()
    assert field in str(error.value), str(error.value)


def test_only_abc_is_a_clear_error(capsys):
    assert main(["run", "--profile", "smoke", "--only", "abc"]) == 1
    err = capsys.readouterr().err
    assert "--only" in err and "'abc'" in err and "01" in err
    assert issubclass(StudyRunError, RuntimeError)


def test_good_input_still_passes():
    # The boundaries refuse what is wrong, not what is merely unusual.
    DQNConfig(hidden=(), buffer_size=32, batch_size=32, per_alpha=0.0, per_beta0=1.0)
    DeliveryConfig(r_move=0, r_deliver=np.float32(2.0))
    assert np.isfinite(task_values(CFG, np.int64(0), 1, 2))
    policy = exact_policy(DeliveryEnv(CFG, batch_size=2, seed=1))
    assert policy.table.dtype == np.int8
    GAConfig(population=3, elite=2)


def test_a_bad_seed_stops_a_notebook_before_any_figure(tmp_path):
    """``papermill 01_mdp -p seed -1``: the first cell that uses the seed names it, and nothing
    is written."""
    import papermill
    from papermill.exceptions import PapermillExecutionError

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    with pytest.raises(PapermillExecutionError) as error:
        papermill.execute_notebook(
            str(root / "notebooks" / "01_mdp.ipynb"),
            str(tmp_path / "01.ipynb"),
            parameters={"seed": -1, "out_dir": str(out), "INTERACTIVE": False},
            cwd=str(root / "notebooks"),
            progress_bar=False,
        )
    assert "seed" in str(error.value) and "ValueError" in str(error.value)
    assert not list(out.rglob("*.png"))
