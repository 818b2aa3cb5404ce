"""A single-drone Q-network as a policy of the batched delivery env, and its evaluation.

``QPolicy`` is the frozen drone policy of the later notebooks (deep correction, GA): the same
single-agent network flies every drone of a ``DeliveryEnv`` independently. Each call encodes
the eq. 16 state of every *active* drone in one batched call, runs one forward pass for all of
them, and takes the argmax over the actions ``env.action_mask()`` allows; drones that are done
(delivered or out of fuel) do nothing without touching the network.

``greedy_table`` tabulates the network's greedy policy for given tasks in the solver's policy
table format; ``greedy_table_policy`` flies it as a ``TablePolicy`` and ``greedy_policy_values``
evaluates it *exactly* with ``dronelib.solve.single_drone.SingleDroneModel.evaluate`` (the
backward induction that finds the optimum, with the greedy move in place of the max), which
removes the rollouts' sampling noise from a ratio to the optimum.

``rendezvous_greedy_policy`` tabulates a rendezvous Q-network's greedy joint action in every
joint state and ``rendezvous_greedy_values`` gives that policy's exact values on the joint table
(``dronelib.solve.value_iteration.evaluate_policy``).

``save_q_network`` / ``load_q_network``: a network with what rebuilds it; ``load_or_train``
reuses a saved run when its file holds the run's config hash.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from dataclasses import asdict, fields
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch
from torch import nn

from dronelib.common.io import (
    DEFAULT_HINT,
    CorruptFileError,
    atomic_write,
    load_torch,
    to_jsonable,
)
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.encoders import SPARSE_KINDS, check_obs, drone_states, encode, hot_slots, obs_size
from dronelib.env.moves import N_ACTIONS, NOOP
from dronelib.env.tabular import Rendezvous, TabularMDP
from dronelib.learn.dqn import QNetwork
from dronelib.learn.tasks import RendezvousTask, joint_action_digits, joint_action_mask
from dronelib.solve.single_drone import SingleDroneModel
from dronelib.solve.table_policy import TablePolicy, distinct_tasks, task_keys
from dronelib.solve.value_iteration import evaluate_policy

log = logging.getLogger(__name__)
T = TypeVar("T")


def _device(module: nn.Module) -> torch.device:
    try:
        return next(module.parameters()).device
    except StopIteration:  # a parameter-free module (tests): CPU
        return torch.device("cpu")


def outputs_of_states(net: nn.Module, obs: str, shape: tuple, states: np.ndarray) -> np.ndarray:
    """A single-drone network's float32 outputs for (K, 7) eq. 16 states, in one forward pass
    of their ``obs`` code (``shape`` = (width, height, f_max)); a ``QNetwork`` on a one-hot code
    reads the hot slots (``forward_slots``). The network is only read."""
    sparse = isinstance(net, QNetwork) and obs in SPARSE_KINDS and isinstance(net.net[0], nn.Linear)
    if sparse:
        x = torch.from_numpy(hot_slots(states, obs, *shape))
    else:
        x = torch.from_numpy(encode(states, obs, *shape))
    device = _device(net)
    x = x if device.type == "cpu" else x.to(device)
    with torch.inference_mode():
        return (net.forward_slots(x) if sparse else net(x)).cpu().numpy()


class QPolicy:
    """Greedy policy of a single-drone Q-network (5 outputs), applied to every drone.

    ``obs`` is the encoding the network was trained on (one of ``OBS_KINDS``, as in
    ``dronelib.learn.tasks.DeliveryTask`` with one drone). The network is only read (no mode change,
    no gradients), so a training loop can keep using it.
    """

    def __init__(self, q_network: nn.Module, config: DeliveryConfig, obs: str = "onehot"):
        check_obs(obs)
        self.q_network = q_network
        self.config = config
        self.obs = obs
        g = config.grid
        self._shape = (g.width, g.height, config.f_max)

    def q_of_states(self, states: np.ndarray) -> np.ndarray:
        """(K, 5) float32 Q-values of (K, 7) eq. 16 states (``outputs_of_states``)."""
        q = outputs_of_states(self.q_network, self.obs, self._shape, states)
        if q.shape != (len(states), N_ACTIONS):
            raise ValueError(
                f"the network must map one drone's observation to {N_ACTIONS} Q-values, "
                f"got output shape {q.shape}"
            )
        return q

    def q_values(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n, 5) float32 Q-values of every drone's current state; -inf where not allowed."""
        mask = env.action_mask().reshape(-1, N_ACTIONS)
        q = self.q_of_states(env.state().reshape(-1, 7))
        return np.where(mask, q, -np.inf).reshape(env.batch_size, env.n_agents, N_ACTIONS)

    def act(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) greedy valid actions; do-nothing for drones that are done."""
        active = env.active().reshape(-1)
        actions = np.full(active.shape, NOOP, np.int64)
        rows = np.flatnonzero(active)
        if rows.size:
            q = self.q_of_states(env.state().reshape(-1, 7)[rows])
            mask = env.action_mask().reshape(-1, N_ACTIONS)[rows]
            actions[rows] = np.where(mask, q, -np.inf).argmax(axis=1)
        return actions.reshape(env.batch_size, env.n_agents)

    def q_start_values(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) max over allowed actions of Q at every drone's current state (the start
        state after a reset: the network's own estimate of the value of each drone's task)."""
        return self.q_values(env).max(axis=2).astype(np.float64)


class JointQPolicy:
    """Greedy policy of a joint Q-network over n drones: its input is the concatenation of the
    drones' encodings and its ``5**n`` outputs are joint actions ``a = sum_i a_i 5**i``, as in
    ``dronelib.learn.tasks.DeliveryTask`` (joint DQN, deep correction). Only allowed joint
    actions are taken; the network is only read."""

    def __init__(self, q_network: nn.Module, config: DeliveryConfig, obs: str = "onehot"):
        check_obs(obs)
        self.q_network, self.config, self.obs = q_network, config, obs
        g = config.grid
        self._shape = (g.width, g.height, config.f_max)
        self.digits = joint_action_digits(config.n_agents)

    def q_values(self, env: DeliveryEnv, rows: np.ndarray | None = None) -> np.ndarray:
        """(B, 5**n) float32 joint Q-values of the current states; -inf where not allowed.
        ``rows`` (indices or a (B,) bool mask): those episodes' only, in their order."""
        rows = slice(None) if rows is None else rows
        state = env.state()[rows]
        obs = encode(state, self.obs, *self._shape).reshape(len(state), -1)
        device = _device(self.q_network)
        with torch.inference_mode():
            q = self.q_network(torch.from_numpy(obs).to(device)).cpu().numpy()
        if q.shape != (len(state), len(self.digits)):
            raise ValueError(
                f"the network must map the joint observation of {env.n_agents} drones to "
                f"{len(self.digits)} joint Q-values, got output shape {q.shape}"
            )
        return np.where(joint_action_mask(env.action_mask()[rows], self.digits), q, -np.inf)

    def act(self, env: DeliveryEnv) -> np.ndarray:
        """(B, n) per-drone actions of the greedy joint action; do-nothing in episodes whose
        drones are all done (the network runs on the others only: a batch of rollouts spends
        most of its steps waiting for its longest episodes)."""
        live = np.flatnonzero(env.active().any(axis=1))
        actions = np.full((env.batch_size, env.n_agents), NOOP, np.int64)
        if live.size:
            actions[live] = self.digits[self.q_values(env, live).argmax(axis=1)]
        return actions


# ------------------------------------------------------------------- exact policy evaluation
def _table_moves(choose, cfg: DeliveryConfig, packets, dests, chunk: int, blocked: int):
    """(F, C, K) ``choose``'s actions at every active (fuel, cell) of K tasks.

    ``packets[k] = -1`` means the packet is picked up (the carrying phase: the drone sees the
    picked sentinel). Blocked cells hold ``blocked``; they are never reached.
    """
    g = cfg.grid
    n_cells, f_max, k = g.n_cells, cfg.f_max, len(packets)
    table = np.full((f_max, n_cells, k), blocked, np.int64)
    free = np.flatnonzero(~g.blocked.reshape(-1))
    fu, ce = (a.reshape(-1) for a in np.meshgrid(np.arange(1, f_max + 1), free, indexing="ij"))
    for start in range(0, k, chunk):
        tasks = np.arange(start, min(start + chunk, k))
        t = np.repeat(tasks, fu.size)
        f, c = np.tile(fu, len(tasks)), np.tile(ce, len(tasks))
        states = drone_states(g.width, c, f, packets[t], dests[t], packets[t] < 0)
        table[f - 1, c, t] = choose(states)
    return table


def policy_table(
    choose, config: DeliveryConfig, packets, destinations, chunk=256, blocked: int = 1
) -> np.ndarray:
    """(K, 2, F + 1, C) the actions ``choose((M, 7) states) -> (M,) actions`` takes at every
    active state of K tasks (flat cells): the policy table of ``dronelib.solve.single_drone``
    for any policy that is a function of one drone's observation. The carrying phase sees only
    the delivery point (the picked sentinel), so it is asked once per distinct one; ``chunk``
    tasks a call. Blocked cells, never reached, hold the action ``blocked`` (a move by
    default, as ``SingleDroneModel.evaluate`` wants wherever there is fuel)."""
    cfg = config
    packets = np.asarray(packets, np.int64).reshape(-1)
    dests = np.asarray(destinations, np.int64).reshape(-1)
    unique_dests, dest_of_task = np.unique(dests, return_inverse=True)
    before = _table_moves(choose, cfg, packets, dests, chunk, blocked)  # (F, C, K)
    picked = np.full(len(unique_dests), -1)
    carrying = _table_moves(choose, cfg, picked, unique_dests, chunk, blocked)
    table = np.zeros((len(packets), 2, cfg.f_max + 1, cfg.grid.n_cells), np.int8)
    table[:, 0, 1:] = before.transpose(2, 0, 1)
    table[:, 1, 1:] = carrying[:, :, dest_of_task].transpose(2, 0, 1)
    return table


def greedy_table(
    q_network: nn.Module, config: DeliveryConfig, packets, destinations, obs="onehot", chunk=256
) -> np.ndarray:
    """(K, 2, F + 1, C) the network's greedy actions (its best move) for K tasks (flat
    cells): ``policy_table`` of ``QPolicy``'s argmax over the four moves."""
    policy = QPolicy(q_network, config.with_(n_agents=1), obs)

    def best_move(states):
        return policy.q_of_states(states)[:, 1:].argmax(axis=1) + 1

    return policy_table(best_move, config, packets, destinations, chunk)


def greedy_table_policy(
    q_network, config: DeliveryConfig, packets, destinations, obs="onehot"
) -> TablePolicy:
    """The network's greedy policy tabulated for the distinct tasks among these: the same
    actions as ``QPolicy`` (the network is a fixed function of the state), looked up instead
    of computed, on any env whose drones each hold one of these tasks."""
    packets, dests = distinct_tasks(packets, destinations, config.grid.n_cells)
    table = greedy_table(q_network, config, packets, dests, obs)
    return TablePolicy(config, packets, dests, table)


def _greedy_start_values(q_network, config, packets, destinations, obs, chunk) -> np.ndarray:
    """(..., C) exact value of the greedy policy for each task (any shape) from every start
    cell with full fuel; the distinct tasks are tabulated and evaluated once."""
    n_cells = config.grid.n_cells
    keys = task_keys(packets, destinations, n_cells)
    unique, inverse = np.unique(keys.reshape(-1), return_inverse=True)
    packets, dests = unique // n_cells, unique % n_cells
    table = greedy_table(q_network, config, packets, dests, obs, chunk)
    values = SingleDroneModel.of(config).evaluate(packets, dests, table).start_values()
    return values[inverse].reshape(*keys.shape, n_cells)


def greedy_policy_values(
    q_network: nn.Module,
    config: DeliveryConfig,
    starts,
    packets,
    destinations,
    obs: str = "onehot",
    chunk: int = 256,
) -> np.ndarray:
    """Exact expected discounted return of the network's greedy policy on single-drone tasks
    (flat cells, any shape: one value per task).

    The policy is tabulated (``greedy_table``) and evaluated by the solver's backward
    induction (``SingleDroneModel.evaluate``). Costs one forward pass over every active state
    of every distinct task (about 900 per 10x10 task, plus as many per distinct delivery
    point), ``chunk`` tasks at a time.
    """
    starts = np.asarray(starts, np.int64)
    values = _greedy_start_values(q_network, config, packets, destinations, obs, chunk)
    return np.take_along_axis(values, starts[..., None], axis=-1)[..., 0]


def greedy_start_values(
    q_network, config: DeliveryConfig, packets, destinations, obs="onehot", chunk=256
) -> np.ndarray:
    """(K, C) exact value of the network's greedy policy for each task (flat packet and
    delivery cells) from every start cell with full fuel; distinct tasks are solved once."""
    packets = np.asarray(packets, np.int64).reshape(-1)
    dests = np.asarray(destinations, np.int64).reshape(-1)
    return _greedy_start_values(q_network, config, packets, dests, obs, chunk)


# ------------------------------------------------------------------------------ rendezvous
def rendezvous_greedy_policy(q_network: nn.Module, problem: Rendezvous) -> np.ndarray:
    """(S,) the network's greedy joint action in every joint state of ``problem`` (the rows of
    ``problem.table()``), terminal states included (their action is never used). Observations
    are ``RendezvousTask``'s; every joint action is allowed, so greedy is the plain argmax
    (first index on ties), as ``dqn.GreedyQ`` takes it."""
    task = RendezvousTask(problem, batch_size=1, seed=0)
    obs = task.encode_cells(problem.decode(np.arange(problem.n_states)))
    with torch.no_grad():
        q = q_network(torch.from_numpy(obs).to(_device(q_network))).cpu().numpy()
    return q.argmax(axis=1)


def rendezvous_greedy_values(
    q_network: nn.Module, problem: Rendezvous, table: TabularMDP | None = None
) -> np.ndarray:
    """(S,) exact expected discounted return of the network's greedy policy from every joint
    state (0 at the terminal one), on ``problem.table()`` or the given ``table`` of it."""
    table = problem.table() if table is None else table
    return evaluate_policy(table, rendezvous_greedy_policy(q_network, problem))


# ------------------------------------------------------------------------- saved networks
def _delivery_fields(config: DeliveryConfig) -> dict:
    """Every init field of the config, the map as its text (so a load needs no template).
    ``shared_cells`` only when on: it came later, and saved networks keep their hashes."""
    out = {f.name: getattr(config, f.name) for f in fields(config) if f.init}
    if not out.get("shared_cells", True):
        del out["shared_cells"]
    return {**out, "map": config.grid.text()}


def _learner_fields(learner_config) -> dict:
    """A learner's config as the dict a saved file records and its hash covers: a dict as it
    is, a config with ``saved_fields()`` (one that keeps its old runs' hashes) by it, any other
    dataclass by ``asdict``."""
    if isinstance(learner_config, dict):
        return dict(learner_config)
    if hasattr(learner_config, "saved_fields"):
        return learner_config.saved_fields()
    return asdict(learner_config)


def network_hash(learner_config, delivery: DeliveryConfig, **context) -> str:
    """The ``config_hash`` ``save_q_network`` stores by default: of the learner's config (a
    dataclass or its dict) and the problem, so a saved network can be matched to the run that
    made it. ``context``: more of what the run depends on (its observation kind, the tasks its
    log scores), hashed with them."""
    payload = {
        "dqn_config": _learner_fields(learner_config),
        "delivery": _delivery_fields(delivery),
    }
    return config_hash({**payload, **context})


def config_hash(payload: dict) -> str:
    """First 16 hex digits of the SHA-256 of ``payload`` as sorted, compact JSON."""
    text = json.dumps(to_jsonable(payload), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_q_network(
    path,
    q_network: nn.Module,
    delivery: DeliveryConfig,
    dqn_config,
    obs="onehot",
    critic: nn.Module | None = None,
    config_hash: str | None = None,
    **extra,
):
    """Save a single-drone network with what rebuilds it: its DQNConfig (as a dict), the
    delivery problem it was trained on, the observation kind, ``extra`` (JSON-able notes) and
    ``config_hash``, the hash ``load_or_train`` matches (``network_hash`` of the two configs
    unless the caller gives the hash of its whole run). ``critic``: a value network kept beside
    it (a PPO run's, read back by ``load_critic``). Returns the metadata written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dqn = _learner_fields(dqn_config)
    meta = {"dqn_config": dqn, "delivery": _delivery_fields(delivery), "obs": obs, **extra}
    meta["config_hash"] = network_hash(dqn, delivery) if config_hash is None else config_hash
    saved = {"meta": meta, "state_dict": _cpu_state(q_network)}
    if critic is not None:
        saved["critic_state_dict"] = _cpu_state(critic)
    # Atomic: a reader (another notebook, a parallel test) sees the old file or the new one.
    atomic_write(path, lambda f: torch.save(saved, f), binary=True)
    return meta


def _cpu_state(module: nn.Module) -> dict:
    return {k: v.detach().cpu() for k, v in module.state_dict().items()}


def learner_of(meta: dict) -> str:
    """The learner a ``save_q_network`` file says made it: its ``learner`` field ("ppo",
    "curriculum DQN", ...), or a plain DQN."""
    return str(meta.get("learner", "DQN"))


def check_learner(path, meta: dict, wanted: str, what: str) -> None:
    """Stop with ``CorruptFileError`` naming ``path`` when its file holds another learner's
    network than ``wanted`` (a retrain would overwrite the user's file)."""
    found = learner_of(meta)
    if found != wanted:
        raise CorruptFileError(
            path,
            what,
            f"it holds a {found} network, not a {wanted} one",
            "it was left as it is; move it away, or point the run at the right file",
        )


def stored_hash(
    path, what: str = "saved Q-network (save_q_network file)", hint: str = DEFAULT_HINT
) -> str | None:
    """The ``config_hash`` stored in ``path``; None when there is no file there. A file that is
    there but unreadable, or without a hash, raises ``CorruptFileError`` (it is never taken for
    a missing one: that would retrain and overwrite it); ``what`` and ``hint`` word it."""
    path = Path(path)
    if not path.exists():
        return None
    meta = load_torch(path, what, keys=("meta", "state_dict"), hint=hint)["meta"]
    if not isinstance(meta, dict) or not isinstance(meta.get("config_hash"), str):
        raise CorruptFileError(path, what, "its metadata has no config_hash", hint)
    return meta["config_hash"]


def load_or_train(
    path,
    wanted: str,
    learner: str,
    what: str,
    train: Callable[[], T],
    save: Callable[[Path, T], object],
    read: Callable[[nn.Module, dict], T],
    keys: tuple[str, ...] = (),
    hint: str = DEFAULT_HINT,
    load: Callable[[Path, str, str], tuple[object, dict]] | None = None,
) -> tuple[T, bool]:
    """``(run, loaded)``: ``read(saved, meta)`` of the run saved in ``path`` when the file
    holds ``learner``'s run of config hash ``wanted``; else ``run = train()``, saved with
    ``save(path, run)``. The one rule by which every saved run of the study is reused.

    ``load(path, what, hint) -> (saved, meta)`` reads the file: by default a ``save_q_network``
    file, its network and metadata; a run kept in another format passes its own (notebook
    08's SB3 peers: a JSON record beside the model's ``.zip``).

    No file: it trains. A file of ``learner`` with another hash is trained again and replaced,
    with a warning that names it. A file that is there but unreadable, lacks the metadata
    ``keys`` the read needs, or holds another learner's network (``what`` names the file's kind
    in the message) stops the run with ``CorruptFileError`` and is left as it is: a retrain
    would overwrite the user's file. ``hint``: what the message tells a person to do.
    """
    path = Path(path)
    if path.exists():
        saved, meta = (load or _network_and_meta)(path, what, hint)
        check_learner(path, meta, learner, what)
        missing = [key for key in keys if key not in meta]
        if missing:
            raise CorruptFileError(path, what, f"its metadata lacks {missing}", hint)
        if meta.get("config_hash") == wanted:
            return read(saved, meta), True
        log.warning(
            "%s holds another run's %s network (config hash %s, this run's %s): training it "
            "again and replacing the file",
            path,
            learner,
            meta.get("config_hash"),
            wanted,
        )
    run = train()
    save(path, run)
    return run, False


def _network_and_meta(path, what: str, hint: str) -> tuple[nn.Module, dict]:
    network, _, meta = load_q_network(path, what, hint)
    return network, meta


def load_q_network(
    path, what: str = "saved Q-network (save_q_network file)", hint: str = DEFAULT_HINT
) -> tuple[nn.Module, DeliveryConfig, dict]:
    """The network saved by ``save_q_network`` (eval mode), its DeliveryConfig and metadata.

    A missing file raises FileNotFoundError; a truncated, empty or garbage file, or one whose
    contents do not rebuild a network, raises ``CorruptFileError`` naming ``path`` (``what``
    and ``hint`` word its message) and leaves the file as it is.
    """
    path = Path(path)
    saved = load_torch(path, what, keys=("meta", "state_dict"), hint=hint)
    try:
        meta = saved["meta"]
        delivery = DeliveryConfig(**meta["delivery"])
        g = delivery.grid
        obs_dim = obs_size(meta["obs"], g.width, g.height, delivery.f_max)
        hidden = tuple(meta["dqn_config"]["hidden"])
        net = QNetwork(obs_dim, int(meta.get("outputs", N_ACTIONS)), hidden)
        net.load_state_dict(saved["state_dict"])
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as error:
        reason = f"its contents do not rebuild the network ({type(error).__name__}: {error})"
        raise CorruptFileError(path, what, reason, hint) from error
    return net.eval(), delivery, meta


def load_critic(path, what: str = "PPO actor file") -> nn.Module | None:
    """The critic a ``save_q_network(..., critic=...)`` file keeps beside its network (eval
    mode), or None when it keeps none (a file saved before PPO runs kept theirs: a warning
    says so). A file whose critic does not rebuild raises ``CorruptFileError``."""
    path = Path(path)
    saved = load_torch(path, what, keys=("meta", "state_dict"))
    if "critic_state_dict" not in saved:
        log.warning(
            "%s holds no critic (saved before PPO runs kept theirs): only its actor loads; "
            "fit one to the frozen actor with dronelib.learn.critic.fit_critic",
            path,
        )
        return None
    try:
        meta = saved["meta"]
        delivery = DeliveryConfig(**meta["delivery"])
        g = delivery.grid
        obs_dim = obs_size(meta["obs"], g.width, g.height, delivery.f_max)
        learner = meta["dqn_config"]
        critic = QNetwork(obs_dim, 1, tuple(learner.get("critic_hidden") or learner["hidden"]))
        critic.load_state_dict(saved["critic_state_dict"])
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as error:
        reason = f"its critic does not rebuild ({type(error).__name__}: {error})"
        raise CorruptFileError(path, what, reason) from error
    return critic.eval()
