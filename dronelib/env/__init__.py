"""The problems as simulators: maps and moves, the batched delivery env, the grid world and
rendezvous tables, observation encoders, the one rollout loop, and the Gymnasium and
PettingZoo adapters."""
