"""dronelib: a reproducible study of multi-agent drone delivery with deep RL.

The library is layered; each subpackage has one job and imports only from the ones above it
in this list (``tests/test_layers.py`` checks it):

- ``common``: boundary checks, atomic files and JSON, summary statistics;
- ``env``: maps, moves, the batched delivery env, the tabular problems, encoders, the one
  rollout, state-space counts, and the Gymnasium and PettingZoo adapters;
- ``solve``: exact references: value iteration and policy evaluation on tables, the public
  single-drone MDP model (optimal values, Q*, and the exact value of any policy table), the table
  policy, joint optimum and value matrices, fixed task sets, exact regret diagnostics;
- ``learn``: sum tree, replay, training tasks, relabeling, DQN (one run, or many in lockstep),
  masked PPO, the network policy and its exact evaluation, the upper-bound bench, the Q-error
  probe, curriculum;
- ``assign``: scenarios, the GA and the assignment baselines;
- ``study``: results files, claim rules, profiles, sweeps, the experiments behind each
  notebook, the papermill pipeline and the README report;
- ``viz``: rendering, and the widgets that let a reader step through the study's episodes.
"""
