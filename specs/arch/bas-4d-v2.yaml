# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# expect: check 1
# ARCH-COMP stochastic category, "Building automation system" (BAS) 4-D, variant 2: IMPaCT's reading
# (the 2025 simplified instance "BA").
# Source: Kiguli/IMPaCT examples/ARCH-COMP/2025/BA/BA_4d.cpp (commit 8aa5706f), also
#   examples/ex_4DBAS-S/BAS4D.cpp (same matrices; specs/impact-bas-4d.yaml is that one, horizon 10):
#   x+ = A x + B u + Q + noise, Q = (3.4378, 2.9272, 13.0207, 10.4166),
#   std = (sqrt 0.0774, sqrt 0.0774, sqrt 0.3872, sqrt 0.3098): the four numbers read as VARIANCES,
#   states [19, 21]^2 x [30, 36]^2 with steps (0.5, 0.5, 1, 1) -> 5*5*7*7 = 1225 points,
#   input u in {17, 18, 19, 20}, finiteHorizonSafeControllerSorted(pessimistic, 6): stay in the state set
#   for 6 steps.
# Where the sources disagree (docs/arch-comp.md): the ARCH-COMP19 report / SReachTools ARCH2020 package /
#   ArchCompStochasticModels.jl have Q1 = 3.3378 (IMPaCT: 3.4378); SReachTools squares the four numbers
#   (std = 0.0774, ...: GAINS), the Julia package reads them as variances. Variant 1: bas-4d-v1.yaml.
# Deviations: IMPaCT's grid points become cfabs cell centres (each box widened by half a cell: the same
#   1225 points, the same 4 inputs); the property is IMPaCT's (safe = the state set, 6 steps), not the
#   ARCH-COMP19 one (x1, x2 in [19.5, 20.5]); mass leaving the state set is failure in both.
#   Initial state (20, 20, 33, 33): IMPaCT reports per-state values, not one initial state.
#   No certificate shipped (check exits 1, missing); `cfabs certify` finds one (bench/bench_arch.py).
version: 1
name: bas-4d-v2
M: 1
horizon: 6
epsilon: 0.5
initial_state: [20.0, 20.0, 33.0, 33.0]
subsystems:
  - name: bas
    A: [[0.6682, 0.0, 0.02632, 0.0],
        [0.0, 0.6830, 0.0, 0.02096],
        [1.0005, 0.0, -0.000499, 0.0],
        [0.0, 0.8004, 0.0, 0.1996]]
    B: [[0.1320], [0.1402], [0.0], [0.0]]
    c: [3.4378, 2.9272, 13.0207, 10.4166]
    R: [[0.27820855486487113, 0.0, 0.0, 0.0],
        [0.0, 0.27820855486487113, 0.0, 0.0],
        [0.0, 0.0, 0.6222539674441618, 0.0],
        [0.0, 0.0, 0.0, 0.5565968020030299]]
    sets:
      state: [[18.75, 21.25], [18.75, 21.25], [29.5, 36.5], [29.5, 36.5]]
      input: [[16.5, 20.5]]
    grid:
      state: [0.5, 0.5, 1.0, 1.0]
      input: 1.0
