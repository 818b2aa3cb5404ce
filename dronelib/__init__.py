"""dronelib: a reproducible study of multi-agent drone delivery with deep RL.

The library is layered; each subpackage has one job and imports only from the ones above it
in this list (``tests/test_layers.py`` checks it):

- ``common``: boundary checks, atomic files and JSON, summary statistics;
- ``env``: maps, moves, the batched delivery env, the tabular problems, encoders, the one
  rollout, state-space counts, and the Gymnasium and PettingZoo adapters;
- ``solve``: exact references: value iteration, the public single-drone MDP model (optimal
  values and the evaluation of any policy table), the table policy, joint optimum and value
  matrices, fixed task sets;
- ``learn``: sum tree, replay, training tasks, relabeling, DQN, the network policy and its
  exact evaluation, curriculum;
- ``assign``: scenarios, the GA and the assignment baselines;
- ``study``: results files, claim rules, profiles, sweeps, the experiments behind each
  notebook, the papermill pipeline and the README report;
- ``viz``: rendering, and the widgets that let a reader step through the study's episodes.
"""
