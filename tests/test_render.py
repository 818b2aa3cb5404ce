"""Text and matplotlib renderings, and the widget explorers built headless."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.rollout import rollout
from dronelib.env.tabular import GridWorld, Rendezvous
from dronelib.env.text import text_delivery
from dronelib.solve.table_policy import exact_policy
from dronelib.solve.value_iteration import value_iteration
from dronelib.viz import render


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def map_rows(text: str, height: int) -> list[str]:
    """The map part of ``text_delivery``: the ``height`` lines after the header."""
    return text.splitlines()[1 : 1 + height]


def scripted_env() -> DeliveryEnv:
    """5x5, deterministic moves: after two steps right drone 0 has delivered, drone 1 carries,
    drone 2 has only moved."""
    env = DeliveryEnv(DeliveryConfig("delivery_5x5", n_agents=3, p_act=1.0), seed=0)
    env.reset(
        starts=[(0, 0), (0, 4), (0, 3)],
        packets=[(1, 0), (1, 4), (4, 3)],
        destinations=[(2, 0), (4, 4), (4, 0)],
    )
    for _ in range(2):
        env.step(np.array([[4, 4, 4]]))
    return env


# ------------------------------------------------------------------------------------ text
@pytest.mark.parametrize(
    ("map_name", "n"),
    [("delivery_10x10", 1), ("delivery_10x10", 10), ("delivery_5x5", 1), ("delivery_5x5", 5)],
)
def test_text_shows_map_and_every_drone(map_name, n):
    env = DeliveryEnv(DeliveryConfig(map_name, n_agents=n), seed=7)
    text = text_delivery(env)
    g = env.grid
    rows = map_rows(text, g.height)
    assert len(rows) == g.height and all(len(r) == g.width for r in rows)
    assert len(text.splitlines()) == 1 + g.height + n  # header, map, one legend line per drone
    cells = env.xy(env.cell[0])
    things = {tuple(c) for c in cells}
    things |= {tuple(c) for c in env.xy(env.task_packet[0])}
    things |= {tuple(c) for c in env.xy(env.task_dest[0])}
    for i, (x, y) in enumerate(cells):  # starts are distinct at reset: every digit is visible
        assert rows[y][x] == str(i)
    for y in range(g.height):
        for x in range(g.width):
            if (x, y) in things:
                continue
            want = "#" if g.blocked[y, x] else "F" if g.fuel[y, x] else "."
            assert rows[y][x] == want, (x, y)
    for i in range(n):
        assert f"drone {i} at ({cells[i][0]}, {cells[i][1]})" in text
        assert f"fuel {env.config.f_max}/{env.config.f_max}" in text


def test_text_status_after_steps():
    env = scripted_env()
    text = text_delivery(env)
    rows = map_rows(text, 5)
    lines = text.splitlines()
    assert lines[0].startswith("t = 2/50") and "picked 2/3" in lines[0]
    assert "delivered 1/3" in lines[0]
    assert rows[0][2] == "0"  # drone 0 on its delivery point (2, 0): no "A" left
    assert "A" not in "".join(rows) and "a" not in "".join(rows) and "b" not in "".join(rows)
    assert rows[4][2] == "1" and rows[4][4] == "B"  # drone 1 carries, its delivery point waits
    assert rows[3][2] == "2" and rows[3][4] == "c" and rows[0][4] == "C"
    assert lines[6].endswith("delivered  t = 2") and "fuel 3/5" in lines[6]
    assert "carrying" in lines[7] and "to pick up" in lines[8]


def test_text_marks_shared_cells_and_stuck_drones():
    env = scripted_env()
    saved = env.get_state()
    saved["cell"][0, 2] = saved["cell"][0, 1]  # drone 2 joins drone 1 at (2, 4)
    saved["fuel"][0, 2] = 0
    env.set_state(saved)
    text = text_delivery(env)
    assert map_rows(text, 5)[4][2] == "*"
    assert "out of fuel (stuck)" in text.splitlines()[-1]


def test_text_wide_mode_for_more_than_ten_drones():
    env = DeliveryEnv(DeliveryConfig("delivery_10x10", n_agents=12), seed=1)
    text = text_delivery(env)
    rows = map_rows(text, 10)
    assert all(len(r) == 4 * 10 - 1 for r in rows)
    for i, (x, y) in enumerate(env.xy(env.cell[0])):
        assert rows[y][4 * x : 4 * x + 3].strip() == str(i)
    for x, y in env.grid.fuel_cells:
        assert rows[y][4 * x : 4 * x + 3] in (" F ",) or (x, y) in {
            tuple(c)
            for c in env.xy(np.concatenate([env.cell[0], env.task_packet[0], env.task_dest[0]]))
        }


def test_text_rejects_a_missing_episode():
    env = DeliveryEnv(DeliveryConfig("delivery_5x5"), batch_size=2, seed=0)
    with pytest.raises(ValueError, match="episode must be in 0..1"):
        text_delivery(env, episode=2)


# ------------------------------------------------------------------------------ matplotlib
@pytest.mark.parametrize(
    ("map_name", "n"), [("delivery_10x10", 1), ("delivery_10x10", 10), ("delivery_5x5", 3)]
)
def test_draw_delivery_runs(map_name, n):
    env = DeliveryEnv(DeliveryConfig(map_name, n_agents=n), seed=2)
    fig, ax = plt.subplots(figsize=(4, 4))
    assert render.draw_delivery(ax, env) is ax
    assert ax.get_title() == f"t = 0: picked 0/{n}, delivered 0/{n}"
    assert ax.get_ylim()[0] > ax.get_ylim()[1]  # row 0 at the top
    drones = [p for p in ax.patches if isinstance(p, Circle)]
    assert len(drones) == n
    labels = {t.get_text() for t in ax.texts}
    assert {str(i) for i in range(n)} <= labels and "F" in labels
    fig.canvas.draw()


def test_draw_delivery_with_picked_delivered_and_shared_cells():
    env = scripted_env()
    saved = env.get_state()
    saved["cell"][0, 2] = saved["cell"][0, 1]  # two drones in one cell
    saved["fuel"][0, 2] = 0
    env.set_state(saved)
    fig, ax = plt.subplots(figsize=(3, 3))
    render.draw_delivery(ax, env, title="")
    assert ax.get_title() == ""
    # Drone 0 has delivered (a star, no circle); drones 1 and 2 share a cell but not a centre.
    centres = [p.center for p in ax.patches if isinstance(p, Circle)]
    assert len(centres) == 2 and centres[0] != centres[1]
    assert np.allclose(np.mean(centres, axis=0), env.xy(env.cell[0, 1]))
    assert "0" in [t.get_text() for t in ax.texts]  # the stuck drone's fuel
    render.add_delivery_legend(ax)
    fig.canvas.draw()


def test_record_episode_and_strip_restore_the_env():
    env = DeliveryEnv(DeliveryConfig("delivery_5x5", n_agents=2), seed=4)
    recorded = rollout(env, exact_policy(env), record=True)
    states, rewards = recorded.states, recorded.rewards
    assert len(states) == len(rewards) + 1 and rewards.shape[1] == 1
    assert (
        states[-1]["delivered"].all()
        or states[-1]["t"][0] == env.config.horizon
        or (states[-1]["fuel"][~states[-1]["delivered"]] == 0).all()
    )
    last = env.get_state()
    shown = [0, len(states) // 2, len(states) - 1]
    fig = render.draw_episode_strip(env, [states[i] for i in shown], times=shown, ncols=2)
    assert isinstance(fig, Figure)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert [t.split(":")[0] for t in titles] == [f"t = {i}" for i in shown]
    assert np.array_equal(env.get_state()["cell"], last["cell"])
    with pytest.raises(ValueError, match="labels"):
        render.draw_episode_strip(env, states[:2], times=[0])


def test_draw_gridworld_values_policy_and_terminals():
    world = GridWorld("aima_4x3", gamma=1.0)
    V, _, policy = value_iteration(world.table())
    fig, axes = plt.subplots(1, 3, figsize=(9, 3))
    render.draw_gridworld(axes[0], world, values=V, policy=policy, title="both")
    render.draw_gridworld(axes[1], world, policy=policy)
    world5 = GridWorld("gridworld_5x5")
    render.draw_gridworld(axes[2], world5, values=np.zeros(world5.n_states))
    texts = [t.get_text() for t in axes[0].texts]
    assert "0.705" in texts and "+1" in texts and "-1" in texts  # AIMA's start utility
    assert len(axes[0].patches) >= 3  # blocked, goal and penalty cells
    assert axes[0].get_title() == "both"
    with pytest.raises(ValueError, match="values must have shape"):
        render.draw_gridworld(axes[0], world, values=V[:-1])
    fig.canvas.draw()


def test_draw_rendezvous_values():
    problem = Rendezvous(2)
    V, _, _ = value_iteration(problem.table())
    fig, ax = plt.subplots(figsize=(4, 4))
    render.draw_rendezvous_values(ax, problem, V, fixed_agent_cell=(4, 4))
    texts = [t.get_text() for t in ax.texts]
    assert "R" in texts and "0" in texts and len(texts) >= problem.n_cells
    assert "(4, 4)" in ax.get_title()
    with pytest.raises(ValueError, match="free"):
        render.draw_rendezvous_values(ax, problem, V, fixed_agent_cell=(9, 9))
    with pytest.raises(ValueError, match="2 agents"):
        render.draw_rendezvous_values(ax, Rendezvous(1), V)
    fig.canvas.draw()


def test_plot_learning_curve_labels_the_optimum_once():
    fig, ax = plt.subplots()
    x = np.arange(10.0)
    for k in range(2):
        render.plot_learning_curve(ax, x, x * k, x * k - 1, x * k + 1, optimum=9.0, label=f"c{k}")
    render.plot_learning_curve(ax, x, x, optimum=np.full(10, 9.5), logx=True, xlabel="updates")
    labels = [line.get_label() for line in ax.get_lines()]
    assert labels.count("exact optimum") == 1 and "c0" in labels and "c1" in labels
    assert ax.get_xscale() == "log" and ax.get_xlabel() == "updates"
    with pytest.raises(ValueError, match="together"):
        render.plot_learning_curve(ax, x, x, y_lo=x)


# --------------------------------------------------------------------------------- widgets
def test_delivery_explorer_builds_and_steps():
    from dronelib.viz import widgets

    box = widgets.delivery_explorer(map="delivery_5x5", n_agents=2, seed=3)
    c = box.controls
    first = bytes(c["image"].value)
    assert first.startswith(b"\x89PNG") and "exact optimal value" in c["status"].value
    assert c["step"].max == len(box.episode["states"]) - 1 >= 1
    c["step"].value = 1
    assert c["status"].value.startswith("step 1/") and bytes(c["image"].value) != first
    c["new_episode"].click()
    assert c["seed"].value == 4 and c["step"].value == 0
    c["map"].value = "delivery_10x10"
    assert c["f_max"].value == 10 and box.episode["env"].grid.width == 10
    c["n_agents"].value = 10
    assert box.episode["env"].n_agents == 10


def test_gridworld_explorer_redraws():
    from dronelib.viz import widgets

    box = widgets.gridworld_explorer()
    c = box.controls
    assert "V*(start) = 0.7053" in c["status"].value and bytes(c["image"].value).startswith(
        b"\x89PNG"
    )
    c["gamma"].value = 0.9
    assert "V*(start) = 0.7053" not in c["status"].value
    c["map"].value = "gridworld_5x5"
    assert bytes(c["image"].value).startswith(b"\x89PNG")


def test_regret_histogram_draws_one_histogram_and_mean_per_policy():
    fig, ax = plt.subplots()
    render.plot_regret_histogram(ax, {"a": [0.0, 0.1, 0.2], "b": np.zeros(4)})
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["a (mean 0.1000)", "b (mean 0.0000)"]
    assert len(ax.lines) == 2
    with pytest.raises(ValueError, match="non-empty"):
        render.plot_regret_histogram(ax, {"a": []})
    plt.close(fig)


def test_plot_trials_draws_every_trial_best_first_and_marks_the_chosen_one():
    from matplotlib.colors import to_rgba

    from dronelib.study.tuning import TuningProtocol

    protocol = TuningProtocol("C1", {"a": (1, 2), "b": ((0.1, 1), (0.2, 2))}, "b", "m", (9,), (0,))
    record = protocol.record([[0.2], [0.9], [0.5], [0.1]])
    fig, ax = plt.subplots()
    render.plot_trials(ax, record, marks={"former": {"a": 1, "b": (0.1, 1)}})
    bars = ax.patches
    assert [b.get_height() for b in bars] == [0.9, 0.5, 0.2, 0.1]
    assert bars[0].get_facecolor() == to_rgba("tab:green")
    assert [t.get_text() for t in ax.texts] == ["former"]
    labels = [t.get_text() for t in ax.get_xticklabels()]
    assert labels[0] == "a1 b0.2/2"
    with pytest.raises(ValueError, match="lacks the key"):
        render.plot_trials(ax, {"trials": []})
    plt.close(fig)


def test_draw_delivery_in_continuous_operation_shows_idle_drones_fuel_and_refuel_trips():
    """Idle drones (delivered, waiting for a task) are drones with their fuel, not delivered
    stars; a refuel trip (a task whose packet is its station) wears an "F" badge and draws no
    delivery star."""
    cfg = DeliveryConfig("delivery_5x5", n_agents=3, shared_cells=True)
    env = DeliveryEnv(cfg, 1, seed=0)
    env.picked[:] = env.delivered[:] = True  # every drone idle, as simulate starts
    station = int(np.flatnonzero(cfg.grid.fuel.reshape(-1))[0])
    fig, ax = plt.subplots(figsize=(3, 3))
    render.draw_delivery(ax, env, title="", continuous=True)
    stars = [p for p in ax.patches if type(p).__name__ == "PathPatch"]
    assert not stars, "idle drones drawn as delivered stars"
    circles = [p for p in ax.patches if isinstance(p, Circle)]
    assert len(circles) == 3
    assert {t.get_text() for t in ax.texts} >= {str(cfg.f_max)}  # each idle drone's fuel
    # Drone 1 on a refuel trip to the station.
    env.task_packet[0, 1] = env.task_dest[0, 1] = station
    env.delivered[0, 1] = False
    env.cell[0, 1] = station - 1 if station - 1 != env.cell[0, 0] else station + 1
    render.draw_delivery(ax, env, title="", continuous=True)
    assert not [p for p in ax.patches if type(p).__name__ == "PathPatch"]
    assert "F" in [t.get_text() for t in ax.texts if t.get_position() != (0, 0)]
    badges = [
        p
        for p in ax.patches
        if isinstance(p, Circle) and p.get_facecolor()[:3] == to_rgb(render.FUEL_COLOR)
    ]
    assert len(badges) == 1
    render.draw_delivery(ax, env, title="")  # the episode view: delivered drones are stars
    assert len([p for p in ax.patches if type(p).__name__ == "PathPatch"]) >= 2
