# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# expect: check 1
# ARCH-COMP stochastic category, "Building automation system" (BAS) 4-D, variant 1: the ARCH-COMP19
# report's case 1 as the SReachTools ARCH2020 package codes it.
# Source: sreachtools/ARCH2020 buildingAutomationSystem4D.m (commit 9d24618e):
#   x+ = A x + B u + w, w ~ N(Q, Sigma^T Sigma), Q = (3.3378, 2.9272, 13.0207, 10.4166),
#   Sigma = diag(0.0774, 0.0774, 0.3872, 0.3098) read as GAINS (dist_sigma = diag(...).^2), so
#   std = (0.0774, 0.0774, 0.3872, 0.3098); U = [15, 22]; Tube('viability', x1, x2 in [19.5, 20.5],
#   x3, x4 free, N = 6); reported at the slice x3 = x4 = 20.
#   ArchCompStochasticModels.jl src/benchmarks/building_automation_system.jl (cs1_bas) has the same
#   Q1 = 3.3378 but a DiagonalGaussianKernel whose vector is the VARIANCE (std = sqrt(0.0774), ...).
#   IMPaCT has Q1 = 3.4378 and variances: bas-4d-v2.yaml.
# Deviations:
#   * cfabs needs a bounded state set. x1, x2: the safe set [19.5, 20.5] with cell centres 19.5, 19.75,
#     ..., 20.5 (5 cells of 0.25, box [19.375, 20.625]; leaving the safe set is failure anyway; cells of
#     0.1, 34969 states, took 3 min of synthesis here: bench/bench_arch.py must fit in 5 min; that grid gave
#     the abstract value 0.9088 at x0 with the spec's epsilon = 0.1). x3, x4 (free in the source): [19.5, 36.5] in cells of 1
#     (17 per axis), chosen to hold the initial x3 = x4 = 20 and the drift to ~33; mass that leaves
#     this box counts as failure here but not in the benchmark (the exit mass is reported by
#     bench/bench_arch.py: the x3/x4 steady state is ~33 +- 3 std from both edges).
#   * Input: 8 values 15, 16, ..., 22 (cells of 1 on [14.5, 22.5]); the source's U is the interval.
#   * SReachTools computes an open-loop under-approximation of the viability set; cfabs a feedback
#     policy on its abstraction at one initial state (20, 20, 20, 20), the slice's centre.
#   No certificate shipped (check exits 1, missing); `cfabs certify` finds one (bench/bench_arch.py).
version: 1
name: bas-4d-v1
M: 1
horizon: 6
epsilon: 0.1
initial_state: [20.0, 20.0, 20.0, 20.0]
subsystems:
  - name: bas
    A: [[0.6682, 0.0, 0.02632, 0.0],
        [0.0, 0.6830, 0.0, 0.02096],
        [1.0005, 0.0, -0.000499, 0.0],
        [0.0, 0.8004, 0.0, 0.1996]]
    B: [[0.1320], [0.1402], [0.0], [0.0]]
    c: [3.3378, 2.9272, 13.0207, 10.4166]
    R: [[0.0774, 0.0, 0.0, 0.0],
        [0.0, 0.0774, 0.0, 0.0],
        [0.0, 0.0, 0.3872, 0.0],
        [0.0, 0.0, 0.0, 0.3098]]
    sets:
      state: [[19.375, 20.625], [19.375, 20.625], [19.5, 36.5], [19.5, 36.5]]
      input: [[14.5, 22.5]]
    grid:
      state: [0.25, 0.25, 1.0, 1.0]
      input: 1.0
