# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# expect: check 1
# ARCH-COMP25 stochastic category, simplified "Package delivery" (PD) instance, continuous part only.
# Source: Kiguli/IMPaCT examples/ARCH-COMP/2025/PD/PD_target_p1.cpp and PD_target_p3.cpp (commit 8aa5706f):
#   x1+ = 0.9 x1 + 1.4 u1,  x2+ = 0.8 x2 + 1.4 u2, std sqrt(0.02) per axis,
#   states [-6, 6]^2 step 0.5 (25*25 = 625 points), inputs [-1, 1]^2 step 0.1 (21*21 = 441),
#   infiniteHorizonReachController(pessimistic): reach-avoid, avoid [0, 1] x [-5, 1];
#   target p1: [5, 6] x [-1, 1]; target p3: [-4, -2] x [-4, -3].
#   (The full benchmark is hybrid: a package picked up / delivered mode; IMPaCT splits it into these
#   target phases. The ArchCompStochasticModels.jl file package_delivery.jl was not read in full.)
# Deviations: grid points -> cell centres (boxes widened by half a cell, same 625 states and 441 inputs);
#   cfabs runs the reach-avoid with --horizon inf (interval iteration to 1e-6), as IMPaCT does; the
#   initial state (-3, 3) is ours (the sources report the whole value function). Leaving the state set
#   is failure in both. No certificate shipped (check exits 1); `cfabs certify` finds one (A is Schur).
version: 1
name: package-delivery-2d
M: 1
horizon: 10
epsilon: 0.5
initial_state: [-3.0, 3.0]
subsystems:
  - name: pd
    A: [[0.9, 0.0], [0.0, 0.8]]
    B: [[1.4, 0.0], [0.0, 1.4]]
    R: [[0.1414213562373095, 0.0], [0.0, 0.1414213562373095]]
    sets:
      state: [[-6.25, 6.25], [-6.25, 6.25]]
      input: [[-1.05, 1.05], [-1.05, 1.05]]
    grid:
      state: 0.5
      input: 0.1
