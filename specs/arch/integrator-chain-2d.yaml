# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# expect: check 1
# ARCH-COMP stochastic category, benchmark "Integrator chain" (IC), n = 2 integrators.
# Sources (matrices, noise, sets and horizon agree in all three):
#   SReachTools ARCH2020 package, sreachtools/ARCH2020 chainOfIntegrators.m (commit 1ec6de1b):
#     getChainOfIntegLtiSystem(2, Ts = 0.1, U = [-1, 1], w ~ N(0, 0.01 I));
#     Tube('reach-avoid', safe [-10, 10]^2, target [-8, 8]^2, N = 5)  (target at k = N, safe for k < N).
#   IMPaCT, Kiguli/IMPaCT examples/ARCH-COMP/2025/IC/IC_reach_2d.cpp and IC_safe_2d.cpp (commit 8aa5706f):
#     x1+ = x1 + Ts x2 + Ts^2/2 u,  x2+ = x2 + Ts u,  Ts = 0.1, std sqrt(0.01) = 0.1 per axis,
#     states [-10, 10]^2 step 0.5 (41 x 41 points), input [-1, 1] step 0.5 (5 values), horizon 5;
#     IC_reach: reach [-8, 8]^2 within 5 steps staying in X; IC_safe: stay in [-10, 10]^2 for 5 steps.
#   ArchCompStochasticModels.jl, Zinoex/ArchCompStochasticModels.jl src/benchmarks/integrator_chain.jl
#     (commit 14c137bc): ExactTimeReachAvoidSpecification(safe [-10,10]^n, target [-8,8]^n, 5).
# So A = [[1, Ts], [0, 1]], B = [Ts^2/2, Ts], R = 0.1 I (covariance 0.01 I).
# Deviations:
#   * cfabs needs a bounded state set: X = the safe set [-10, 10]^2, widened by half a cell (cfabs' grids
#     are cell centres, IMPaCT's are points lb, lb + eta, ..., ub), so the same 41 x 41 representative
#     points. Mass leaving X goes to the sink, which every property here counts as failure, as the
#     benchmark does (leaving the safe set is failure): no probability is lost by the box.
#   * Input grid: IMPaCT's 5 values {-1, -0.5, 0, 0.5, 1} (cells of 0.5 on [-1.25, 1.25]).
#   * Properties run (bench/bench_arch.py): reach [-8, 8]^2 by k <= 5 staying in [-10, 10]^2
#     (IMPaCT IC_reach), x(5) in [-8, 8]^2 safe before (terminal-reach-avoid: SReachTools, Julia) and
#     safety in [-10, 10]^2 for 5 steps (IMPaCT IC_safe); see docs/arch-comp.md.
#   * A is not Schur: no certificate is shipped (check exits 1, "missing"); `cfabs certify` looks for one
#     with an interface gain K (bench/bench_arch.py).
version: 1
name: integrator-chain-2d
M: 1
horizon: 5
epsilon: 0.5
initial_state: [0.0, 0.0]
subsystems:
  - name: ic
    A: [[1.0, 0.1], [0.0, 1.0]]
    B: [[0.005], [0.1]]
    R: [[0.1, 0.0], [0.0, 0.1]]
    sets:
      state: [[-10.25, 10.25], [-10.25, 10.25]]
      input: [[-1.25, 1.25]]
    grid:
      state: 0.5
      input: 0.5
