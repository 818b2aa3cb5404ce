"""Learning from rewards: sum tree and replay, batched training tasks, DQN, a network as a
drone policy (and its exact evaluation through ``dronelib.solve``), the curriculum."""
