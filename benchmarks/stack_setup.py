"""What a lockstep stack's replay setup costs: R empty buffers adopted into one stacked store.

``learn.stacked`` keeps the replay of a stack's runs in one (R, capacity, ...) store per field,
so that a gradient round gathers every run's batch in one ``take``; each run's buffer adopts
its slice (``learn.replay.ReplayBuffer.adopt_storage``) before anything is stored. Setup: five
100,000-slot buffers of notebook 04's 5x5 4-drone correction (joint relative observations with
the base's 20 values, 625 joint actions, so a 625-wide action mask per transition), one fresh
store each repeat.

Prints the seconds per repeat. Run: ``python benchmarks/stack_setup.py`` (a few seconds).
"""

from __future__ import annotations

import time

import numpy as np

from dronelib.env.delivery import DeliveryConfig
from dronelib.env.encoders import obs_size
from dronelib.env.moves import N_ACTIONS
from dronelib.learn.replay import ReplayBuffer

RUNS, CAPACITY, DRONES, REPEATS = 5, 100_000, 4, 3


def main() -> None:
    config = DeliveryConfig("delivery_5x5", n_agents=DRONES)
    g = config.grid
    obs_dim = DRONES * (obs_size("relative", g.width, g.height, config.f_max) + N_ACTIONS)
    for repeat in range(REPEATS):
        buffers = [
            ReplayBuffer(CAPACITY, (obs_dim,), n_actions=N_ACTIONS**DRONES, seed=s)
            for s in range(RUNS)
        ]
        started = time.perf_counter()
        store = {
            f: np.zeros((RUNS, CAPACITY, *a.shape[1:]), a.dtype)
            for f, a in buffers[0].storage.items()
        }
        for r, buffer in enumerate(buffers):
            buffer.adopt_storage({f: a[r] for f, a in store.items()})
        print(
            f"repeat {repeat}: {RUNS} buffers of {CAPACITY:,} slots ({obs_dim} floats a state) "
            f"adopted in {time.perf_counter() - started:.3f} s",
            flush=True,
        )


if __name__ == "__main__":
    main()
