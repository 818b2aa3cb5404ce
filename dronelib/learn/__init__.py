"""Learning from rewards: sum tree and replay, batched training tasks, DQN (one run, or many
small runs in lockstep: ``stacked``), masked PPO, the upper-bound bench, a network as a
drone policy (and its exact evaluation through ``dronelib.solve``), the curriculum."""
