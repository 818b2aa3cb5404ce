"""Exact references: value iteration on tables, the single-drone MDP model (optimal values and
the exact value of any policy table) and its fuel-aware variant for continuous operation, the
table policy, joint optimum, value matrices and the optimal assignment, and fixed task sets
scored against their optimum; and a fluid upper bound on a fleet's throughput (loose, but
computed)."""
