"""Dynamic programming on the finite MDPs: the MDP protocol and streamed DPs, the implicit lattice DP and
its tables, objectives (safety, min-exit, reach-avoid by T, terminal reach-avoid) and safe-set masks."""
