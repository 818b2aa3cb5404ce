"""ipywidgets explorers for the notebooks (used only when ``INTERACTIVE`` is on).

They only wrap the plain drawing functions of ``dronelib.viz.render``: no figure of the study needs
them. Each explorer returns an ``ipywidgets.VBox`` whose ``controls`` attribute maps names to its
widgets, so that tests (and curious users) can drive it programmatically. Pictures are PNGs in an
``ipywidgets.Image``, which renders the same in JupyterLab, in Voila and headless.
"""

from __future__ import annotations

import io

import ipywidgets as W
import numpy as np
from matplotlib.figure import Figure

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.maps import as_map
from dronelib.env.rollout import rollout
from dronelib.env.tabular import GridWorld
from dronelib.solve.exact import joint_optimum
from dronelib.solve.table_policy import exact_policy
from dronelib.solve.value_iteration import value_iteration
from dronelib.viz import render

DELIVERY_MAPS = ("delivery_5x5", "delivery_10x10")
GRIDWORLD_MAPS = ("aima_4x3", "gridworld_5x5")


def _png(fig: Figure) -> bytes:
    # A bare Figure (no pyplot): nothing is left open in the global figure manager.
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return buf.getvalue()


def _rewind(c: dict, last: int, show) -> None:
    """Let the play button and step slider run to ``last``, and show step 0."""
    c["play"].max = last
    c["step"].max = last
    if c["step"].value != 0:
        c["step"].value = 0  # the step observer redraws
    else:
        show()


def _max_agents(map_name: str) -> int:
    """At most 10 drones, and no more than the map's free cells allow (3 distinct cells each)."""
    return max(1, min(10, as_map(map_name).n_free // 3))


def _default_f_max(map_name: str) -> int:
    grid = as_map(map_name)
    return max(grid.width, grid.height)


def delivery_explorer(
    map: str = "delivery_10x10", n_agents: int = 3, p_act: float = 0.8, f_max=None, seed: int = 0
) -> W.VBox:
    """Step through delivery episodes under the exact optimal policy.

    Changing ``p_act``, ``F_max``, the map, the number of drones or the seed draws a new episode;
    "new episode" moves to the next seed. Each episode is simulated once (its states kept), and
    the step slider (or play button) only redraws. ``f_max=None``: the map's default.
    """
    style = {"description_width": "70px"}
    default_f = _default_f_max(map) if f_max is None else f_max
    c = {
        "p_act": W.FloatSlider(p_act, min=0.0, max=1.0, step=0.05, description="p_act"),
        "f_max": W.IntSlider(default_f, min=1, max=20, description="F_max"),
        "map": W.Dropdown(options=DELIVERY_MAPS, value=map, description="map"),
        "n_agents": W.IntSlider(
            min(n_agents, _max_agents(map)), min=1, max=_max_agents(map), description="drones"
        ),
        "seed": W.IntText(seed, description="seed"),
        "new_episode": W.Button(description="new episode", icon="refresh"),
        "play": W.Play(value=0, min=0, max=0, interval=400, description="play"),
        "step": W.IntSlider(0, min=0, max=0, description="step"),
        "image": W.Image(format="png"),
        "status": W.HTML(),
    }
    for name in ("p_act", "f_max", "map", "n_agents", "seed", "step"):
        c[name].style = style
        if hasattr(c[name], "continuous_update"):
            # Recompute on release only: a new episode costs a solve and a simulation.
            c[name].continuous_update = name == "step"
    W.jslink((c["play"], "value"), (c["step"], "value"))
    episode = {}
    hold = []  # non-empty while several controls change at once: draw one episode, not three

    def show(_=None):
        if "error" in episode:
            c["image"].value = b""
            c["status"].value = f"<b>cannot build this episode:</b> {episode['error']}"
            return
        env, k = episode["env"], int(c["step"].value)
        env.set_state(episode["states"][k])
        fig = Figure(figsize=(5.6, 5.0) if env.grid.width > 5 else (4.4, 3.6))
        ax = fig.subplots()
        render.draw_delivery(ax, env)
        render.add_delivery_legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        c["image"].value = _png(fig)
        rewards, gamma = episode["rewards"][:k], env.config.gamma
        so_far = float((rewards * gamma ** np.arange(k)).sum())
        final = episode["final_return"]
        c["status"].value = (
            f"step {k}/{len(episode['states']) - 1} &nbsp; reward so far {rewards.sum():+.2f} "
            f"(discounted {so_far:+.3f}) &nbsp; episode return {final:+.3f} &nbsp; "
            f"<b>exact optimal value {episode['optimum']:+.3f}</b> (expected, before the draws)"
        )

    def new_episode(_=None):
        if hold:
            return
        episode.clear()
        try:
            cfg = DeliveryConfig(
                c["map"].value,
                n_agents=int(c["n_agents"].value),
                f_max=int(c["f_max"].value),
                p_act=float(c["p_act"].value),
            )
            env = DeliveryEnv(cfg, batch_size=1, seed=int(c["seed"].value))
        except ValueError as err:
            episode["error"] = str(err)
            show()
            return
        optimum = float(joint_optimum(env)[0])  # before the episode: its start state's value
        recorded = rollout(env, exact_policy(env), record=True)
        episode.update(
            env=env,
            states=recorded.states,
            rewards=recorded.rewards[:, 0],
            optimum=optimum,
            final_return=float(recorded.returns[0]),
        )
        _rewind(c, len(recorded.states) - 1, show)

    def on_map(change):
        # Each map has its own default F_max (max(W, H)) and room for a different fleet.
        hold.append(True)
        try:
            c["n_agents"].max = _max_agents(change["new"])
            c["f_max"].value = _default_f_max(change["new"])
        finally:
            hold.clear()
        new_episode()

    def on_button(_):
        c["seed"].value = int(c["seed"].value) + 1  # the seed observer draws the episode

    for name in ("p_act", "f_max", "n_agents", "seed"):
        c[name].observe(new_episode, names="value")
    c["map"].observe(on_map, names="value")
    c["new_episode"].on_click(on_button)
    c["step"].observe(show, names="value")
    new_episode()

    box = W.VBox(
        [
            W.HBox([c["map"], c["n_agents"], c["p_act"]]),
            W.HBox([c["f_max"], c["seed"], c["new_episode"]]),
            W.HBox([c["play"], c["step"]]),
            c["status"],
            c["image"],
        ]
    )
    box.controls = c
    box.episode = episode
    return box


def gridworld_explorer(
    map: str = "aima_4x3", p_act: float = 0.8, gamma: float = 1.0, step_reward: float = -0.04
) -> W.VBox:
    """Re-solve the grid world by value iteration as ``p_act``, ``gamma``, the step reward or the
    map change, and draw its values and optimal policy."""
    style = {"description_width": "80px"}
    c = {
        "p_act": W.FloatSlider(p_act, min=0.0, max=1.0, step=0.05, description="p_act"),
        "gamma": W.FloatSlider(gamma, min=0.5, max=1.0, step=0.01, description="gamma"),
        "step_reward": W.FloatSlider(
            step_reward, min=-0.5, max=0.0, step=0.01, description="step reward"
        ),
        "map": W.Dropdown(options=GRIDWORLD_MAPS, value=map, description="map"),
        "image": W.Image(format="png"),
        "status": W.HTML(),
    }
    for name in ("p_act", "gamma", "step_reward", "map"):
        c[name].style = style
        if hasattr(c[name], "continuous_update"):
            c[name].continuous_update = False

    def redraw(_=None):
        world = GridWorld(
            c["map"].value,
            p_act=float(c["p_act"].value),
            gamma=float(c["gamma"].value),
            step_reward=float(c["step_reward"].value),
        )
        try:
            # Few sweeps suffice here; a cap keeps a non-converging setting from hanging the UI.
            V, _, policy = value_iteration(world.table(), max_iter=20_000)
        except RuntimeError as err:
            c["image"].value = b""
            c["status"].value = f"<b>value iteration failed:</b> {err}"
            return
        fig = Figure(figsize=(6.0, 3.6) if world.grid.width <= 4 else (5.6, 4.4))
        ax = fig.subplots()
        title = f"{c['map'].value}: p_act = {world.p_act:.2f}, gamma = {world.gamma:.2f}"
        render.draw_gridworld(ax, world, values=V, policy=policy, title=title)
        c["image"].value = _png(fig)
        c[
            "status"
        ].value = (
            f"V*(start) = {V[world.start_state]:.4f} &nbsp; step reward {world.step_reward:+.2f}"
        )

    for name in ("p_act", "gamma", "step_reward", "map"):
        c[name].observe(redraw, names="value")
    redraw()
    box = W.VBox(
        [
            W.HBox([c["map"], c["p_act"]]),
            W.HBox([c["gamma"], c["step_reward"]]),
            c["status"],
            c["image"],
        ]
    )
    box.controls = c
    return box


def assignment_explorer(
    q_network,
    config=None,
    obs: str = "onehot",
    n_agents: int = 10,
    seed: int = 0,
    ga_config=None,
    critic=None,
) -> W.VBox:
    """Draw a random scenario and step through it under each assignment method (notebook 06).

    Every method's assignment (as given, random, greedy nearest, Hungarian on the ``critic``'s
    values when one is given, GA, exact assignment, best for this policy) is flown by the frozen
    network ``q_network`` with the same slip draws; the status line shows the realised return,
    the exact expected return of that assignment under the policy, and the exact optimum.
    "new scenario" moves to the next seed.
    """
    from dronelib.assign.ga import GAConfig
    from dronelib.assign.scenario import random_scenarios
    from dronelib.study.assignment import LABELS, METHODS, scenario_episodes

    base = DeliveryConfig() if config is None else config
    ga_config = GAConfig(seed=seed) if ga_config is None else ga_config
    style = {"description_width": "70px"}
    c = {
        "n_agents": W.IntSlider(
            n_agents, min=2, max=_max_agents(base.map), description="drones", style=style
        ),
        "seed": W.IntText(seed, description="seed", style=style),
        "new_scenario": W.Button(description="new scenario", icon="refresh"),
        "method": W.Dropdown(
            options=[
                (LABELS[key], key)
                for key in (*METHODS, "policy_optimal")
                if key != "hungarian_value" or critic is not None
            ],
            value="ga",
            description="assignment",
            style=style,
        ),
        "play": W.Play(value=0, min=0, max=0, interval=400, description="play"),
        "step": W.IntSlider(0, min=0, max=0, description="step", style=style),
        "image": W.Image(format="png"),
        "status": W.HTML(),
    }
    c["n_agents"].continuous_update = False
    W.jslink((c["play"], "value"), (c["step"], "value"))
    scenario = {}

    def show(_=None):
        run = scenario["methods"][c["method"].value]
        env, states = run["env"], run["states"]
        k = min(int(c["step"].value), len(states) - 1)
        env.set_state(states[k])
        fig = Figure(figsize=(5.6, 5.0))
        render.draw_delivery(fig.subplots(), env, title=f"{LABELS[c['method'].value]}, t = {k}")
        c["image"].value = _png(fig)
        gamma = env.config.gamma
        realised = float((run["rewards"] * gamma ** np.arange(len(run["rewards"]))).sum())
        c["status"].value = (
            f"drone i carries packet {run['perm'].tolist()} &nbsp; picked "
            f"{env.picked[0].sum()}/{env.n_agents}, delivered {env.delivered[0].sum()} &nbsp; "
            f"episode return {realised:+.3f} &nbsp; expected under this policy "
            f"{run['expected']:+.3f} &nbsp; <b>exact optimum {scenario['optimum']:+.3f}</b>"
        )

    def new_scenario(_=None):
        cfg = base.with_(n_agents=int(c["n_agents"].value))
        drawn = random_scenarios(cfg, 1, seed=int(c["seed"].value))[0]
        scenario.clear()
        scenario.update(
            scenario_episodes(
                q_network, cfg, drawn, ga_config, int(c["seed"].value), obs, critic=critic
            )
        )
        set_steps()

    def set_steps(_=None):
        _rewind(c, len(scenario["methods"][c["method"].value]["states"]) - 1, show)

    c["seed"].observe(new_scenario, names="value")
    c["n_agents"].observe(new_scenario, names="value")
    c["method"].observe(set_steps, names="value")
    c["new_scenario"].on_click(lambda _: setattr(c["seed"], "value", int(c["seed"].value) + 1))
    c["step"].observe(show, names="value")
    new_scenario()
    box = W.VBox(
        [
            W.HBox([c["n_agents"], c["seed"], c["new_scenario"]]),
            W.HBox([c["method"], c["play"], c["step"]]),
            c["status"],
            c["image"],
        ]
    )
    box.controls = c
    box.scenario = scenario
    return box


def correction_explorer(policies: dict, config: DeliveryConfig, seed: int = 0) -> W.VBox:
    """Fly one joint episode under each of ``policies`` ({label: policy with ``act(env)``}, e.g.
    the decomposition and the corrected network of notebook 04) side by side, with the same slip
    draws; "new episode" moves to the next seed. The status line gives each policy's episode
    return and the exact optimum of the episode."""
    if not isinstance(policies, dict) or not policies:
        raise ValueError("policies must be a non-empty dict {label: policy}")
    style = {"description_width": "70px"}
    c = {
        "seed": W.IntText(seed, description="seed", style=style),
        "new_episode": W.Button(description="new episode", icon="refresh"),
        "play": W.Play(value=0, min=0, max=0, interval=400, description="play"),
        "step": W.IntSlider(0, min=0, max=0, description="step", style=style),
        "image": W.Image(format="png"),
        "status": W.HTML(),
    }
    W.jslink((c["play"], "value"), (c["step"], "value"))
    episode = {}

    def show(_=None):
        k = int(c["step"].value)
        fig = Figure(figsize=(5.0 * len(policies), 4.6 if config.grid.width > 5 else 3.6))
        axes = np.atleast_1d(fig.subplots(1, len(policies)))
        for ax, (label, run) in zip(axes, episode["runs"].items(), strict=True):
            env = episode["env"]
            env.set_state(run["states"][min(k, len(run["states"]) - 1)])
            render.draw_delivery(ax, env, title=f"{label}, t = {k}")
        c["image"].value = _png(fig)
        c["status"].value = (
            " &nbsp; ".join(
                f"{label}: return {run['return']:+.3f}, delivered {run['delivered']}/"
                f"{config.n_agents}"
                for label, run in episode["runs"].items()
            )
            + f" &nbsp; <b>exact optimum {episode['optimum']:+.3f}</b>"
        )

    def new_episode(_=None):
        env = DeliveryEnv(config, batch_size=1, seed=int(c["seed"].value))
        start = env.get_state()
        runs = {}
        for label, policy in policies.items():
            env.set_state(start)  # the same start and the same draws for every policy
            recorded = rollout(env, policy, record=True)
            runs[label] = {
                "states": recorded.states,
                "return": float(recorded.returns[0]),
                "delivered": int(env.delivered[0].sum()),
            }
        env.set_state(start)
        episode.update(env=env, runs=runs, optimum=float(joint_optimum(env)[0]))
        _rewind(c, max(len(r["states"]) for r in runs.values()) - 1, show)

    c["seed"].observe(new_episode, names="value")
    c["new_episode"].on_click(lambda _: setattr(c["seed"], "value", int(c["seed"].value) + 1))
    c["step"].observe(show, names="value")
    new_episode()
    box = W.VBox(
        [W.HBox([c["seed"], c["new_episode"], c["play"], c["step"]]), c["status"], c["image"]]
    )
    box.controls = c
    box.episode = episode
    return box


def dispatch_explorer(
    config: DeliveryConfig | None = None,
    rate: float = 0.1,
    steps: int = 100,
    seed: int = 0,
    dispatchers=None,
) -> W.VBox:
    """Play one run of continuous operation (``assign.dispatch.simulate``, the exact policy
    flying) and show the queue: waiting packets are grey squares, drones carry their assigned
    packets as in ``draw_delivery(continuous=True)``, with their fuel; idle drones are pale,
    drones on a refuel trip wear an "F" badge. ``dispatchers``: {label: dispatcher or name}
    (default: every one in ``DISPATCHERS``); the arrival rate and the seed draw a new run."""
    from dronelib.assign.dispatch import (
        DISPATCHERS,
        resolve_dispatcher,
        simulate,
        tables_for,
        tables_key,
    )

    base = DeliveryConfig("delivery_10x10", n_agents=10) if config is None else config
    base = base.with_(shared_cells=True)
    dispatchers = dict(DISPATCHERS) if dispatchers is None else dict(dispatchers)
    if not dispatchers:
        raise ValueError("dispatchers must name at least one dispatcher")
    style = {"description_width": "70px"}
    c = {
        "dispatcher": W.Dropdown(options=list(dispatchers), description="dispatch", style=style),
        "rate": W.FloatSlider(rate, min=0.0, max=1.0, step=0.05, description="rate", style=style),
        "seed": W.IntText(seed, description="seed", style=style),
        "play": W.Play(value=0, min=0, max=0, interval=300, description="play"),
        "step": W.IntSlider(0, min=0, max=0, description="step", style=style),
        # A fixed width: JupyterLab stretches an image to the cell, taller than the screen.
        "image": W.Image(format="png", layout=W.Layout(width="540px")),
        "status": W.HTML(),
    }
    c["rate"].continuous_update = False
    W.jslink((c["play"], "value"), (c["step"], "value"))
    dispatchers = {label: resolve_dispatcher(d) for label, d in dispatchers.items()}
    tables = {}  # one per kind of value (myopic, fuel-aware), shared by every run
    run = {}

    def show(_=None):
        result, env = run["result"], run["env"]
        k = min(int(c["step"].value), result.steps)
        env.set_state(result.states[k])
        queue = result.queue_at(k)
        fig = Figure(figsize=(4.6, 4.3))
        ax = fig.subplots()
        render.draw_delivery(ax, env, title=f"{c['dispatcher'].value}, t = {k}", continuous=True)
        cells = result.packet_cell[queue["waiting"]]
        if cells.size:
            y, x = np.divmod(cells, base.grid.width)
            ax.scatter(x, y, marker="s", s=60, color="0.55", edgecolor="black", zorder=6)
        c["image"].value = _png(fig)
        state = result.states[k]
        on_trip = int(
            (
                state["picked"] & ~state["delivered"] & (state["task_packet"] == state["task_dest"])
            ).sum()
        )
        c["status"].value = (
            f"step {k}/{result.steps} &nbsp; waiting <b>{queue['waiting'].size}</b> &nbsp; "
            f"in flight {queue['in_flight'].size} &nbsp; delivered {queue['delivered'].size} "
            f"&nbsp; refuelling {on_trip} &nbsp; drones lost to fuel "
            f"{queue['lost']}/{base.n_agents} &nbsp; (run: "
            f"{result.deliveries_per_100[0]:.1f} deliveries per 100 steps, "
            f"{int(result.refuels[0])} refuel trips)"
        )

    def new_run(_=None):
        dispatch = dispatchers[c["dispatcher"].value]
        key = tables_key(dispatch)
        if key not in tables:
            tables[key] = tables_for(base, dispatch)
        result = simulate(
            base,
            1,
            steps,
            float(c["rate"].value),
            dispatch=dispatch,
            seed=int(c["seed"].value),
            tables=tables[key],
            record=True,
        )
        run.update(result=result, env=DeliveryEnv(base, 1, seed=0))
        _rewind(c, result.steps, show)

    for name in ("dispatcher", "rate", "seed"):
        c[name].observe(new_run, names="value")
    c["step"].observe(show, names="value")
    new_run()
    box = W.VBox(
        [
            W.HBox([c["dispatcher"], c["rate"], c["seed"]]),
            W.HBox([c["play"], c["step"]]),
            c["status"],
            c["image"],
        ]
    )
    box.controls = c
    box.run = run
    return box
