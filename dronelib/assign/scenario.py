"""Assignment scenarios: n drone starts and n packets with their delivery points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.solve.table_policy import TablePolicy

ARRAYS = ("starts", "packets", "destinations")


@dataclass
class Scenario:
    """Drone starts and packets with their delivery points, (n, 2) (x, y) int arrays."""

    starts: np.ndarray
    """(n, 2): start cell of drone i."""
    packets: np.ndarray
    """(n, 2): cell of packet j."""
    destinations: np.ndarray
    """(n, 2): delivery point of packet j."""
    shared_cells: bool = False
    """False: a start differs from every packet and delivery point (any drone may get any
    packet). True: only a packet differs from its own delivery point, as a fleet drawn with
    ``DeliveryConfig.shared_cells`` (needs an env config with ``shared_cells=True``)."""

    def __post_init__(self):
        arrays = [np.asarray(a) for a in (self.starts, self.packets, self.destinations)]
        for name, a in zip(("starts", "packets", "destinations"), arrays, strict=True):
            if a.ndim != 2 or a.shape[1] != 2 or not np.issubdtype(a.dtype, np.integer):
                raise ValueError(f"{name} must be an (n, 2) int array, got {a.shape} {a.dtype}")
        if not arrays[0].shape == arrays[1].shape == arrays[2].shape:
            raise ValueError("starts, packets and destinations must have the same shape")
        self.starts, self.packets, self.destinations = (a.astype(np.int64) for a in arrays)
        if not isinstance(self.shared_cells, bool):
            raise ValueError(f"shared_cells must be a bool, got {self.shared_cells!r}")
        # Any drone may get any packet, so without shared cells a start must differ from every
        # packet and delivery point (DeliveryEnv.reset only checks the drone's own three cells).
        clash = False
        if not self.shared_cells:
            s, p, d = (a[:, None, :] for a in (self.starts, self.packets, self.destinations))
            clash = (
                (s == p.transpose(1, 0, 2)).all(-1) | (s == d.transpose(1, 0, 2)).all(-1)
            ).any()
        if clash or (self.packets == self.destinations).all(-1).any():
            raise ValueError(
                "a start coincides with a packet or delivery point, or a packet with its "
                "delivery point"
            )

    @property
    def n(self) -> int:
        """Number of drones (and packets)."""
        return int(self.starts.shape[0])

    def flat(self, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flat cells ``y * width + x`` of starts, packets and destinations."""
        return tuple(
            a[:, 1] * width + a[:, 0] for a in (self.starts, self.packets, self.destinations)
        )


def flat_cells(scenarios, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, n) flat starts, packets and destinations of a list of scenarios (``Scenario.flat``)."""
    flats = [s.flat(width) for s in scenarios]
    return tuple(np.stack([f[k] for f in flats]) for k in range(3))


def assigned_env(env_config: DeliveryConfig, scenarios, perms: np.ndarray, seed=0) -> DeliveryEnv:
    """A batched env with one episode per row of ``perms`` (B, n), reset so that drone i of
    episode b starts on its scenario's start i and carries packet ``perms[b, i]`` (to that
    packet's delivery point). ``scenarios``: one ``Scenario`` for every row, or a sequence of
    B of them; the slip draws come from ``seed``."""
    perms = np.atleast_2d(np.asarray(perms, np.int64))
    if isinstance(scenarios, Scenario):
        scenarios = [scenarios]
    arrays = [np.stack([getattr(s, a) for s in scenarios]) for a in ARRAYS]  # (S, n, 2)
    n = arrays[0].shape[1]
    if perms.shape[1] != n or not is_permutation(perms):
        raise ValueError(f"perms must be rows of permutations of 0..{n - 1}")
    if len(scenarios) not in (1, len(perms)):
        raise ValueError(f"give one scenario or one per row of perms ({len(perms)})")
    starts, packets, dests = (np.broadcast_to(a, (len(perms), n, 2)) for a in arrays)
    order = np.repeat(perms[..., None], 2, axis=2)
    shared = any(s.shared_cells for s in scenarios)
    env = DeliveryEnv(scenario_config(env_config, n, shared), batch_size=len(perms), seed=seed)
    env.reset(
        starts=starts,
        packets=np.take_along_axis(packets, order, axis=1),
        destinations=np.take_along_axis(dests, order, axis=1),
        observe=False,
    )
    return env


def scenario_config(
    env_config: DeliveryConfig, n: int, shared_cells: bool = False
) -> DeliveryConfig:
    """``env_config`` with ``n_agents = n`` (one config serves scenarios of any size);
    ``shared_cells``: the scenario's (``Scenario.shared_cells``), which the config must allow."""
    if shared_cells and not env_config.shared_cells:
        raise ValueError(
            "env_config: the scenario shares cells between drones (Scenario.shared_cells); "
            "pass a DeliveryConfig with shared_cells=True"
        )
    return env_config if env_config.n_agents == n else env_config.with_(n_agents=n)


def random_scenarios(env_config: DeliveryConfig, count: int, seed) -> list[Scenario]:
    """``count`` scenarios of ``env_config.n_agents`` drones from DeliveryEnv's random spawn
    (3n distinct free cells each)."""
    env = DeliveryEnv(env_config, batch_size=count, seed=seed)
    starts, packets, dests = (env.xy(a) for a in (env.cell, env.task_packet, env.task_dest))
    return [Scenario(starts[b], packets[b], dests[b]) for b in range(count)]


def is_permutation(perm: np.ndarray) -> bool:
    """Every row of ``perm`` (n,) or (m, n) is a permutation of 0..n-1."""
    perm = np.atleast_2d(np.asarray(perm))
    return bool(
        np.array_equal(np.sort(perm, axis=1), np.broadcast_to(np.arange(perm.shape[1]), perm.shape))
    )


def exact_policy_for(scenarios, env_config: DeliveryConfig) -> TablePolicy:
    """The exact optimal policy for every task of ``scenarios`` (one or a sequence), solved
    once: it flies any assignment of them without re-solving."""
    if isinstance(scenarios, Scenario):
        scenarios = [scenarios]
    width = env_config.grid.width
    flats = [s.flat(width) for s in scenarios]
    packets = np.concatenate([f[1] for f in flats])
    dests = np.concatenate([f[2] for f in flats])
    return TablePolicy.optimal(env_config, packets, dests)
