# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# expect: check 1
# ARCH-COMP25 stochastic category, simplified "Patrol robot" (PR_minimal) instance: the 2-D robot of
# IMPaCT's examples without the disturbance, on a finer grid (1681 states).
# Source: Kiguli/IMPaCT examples/ARCH-COMP/2025/PR_minimal/PR_minimal.cpp (commit 8aa5706f):
#   x1+ = x1 + 2 u1 cos(u2),  x2+ = x2 + 2 u1 sin(u2), std sqrt(1/1.3333) per axis,
#   states [-10, 10]^2 step 0.5 (41*41 = 1681 points), inputs [-1, 1]^2 step 0.1 (21*21 = 441),
#   infiniteHorizonReachControllerSorted(pessimistic): reach [5, 8]^2 avoiding [-1.5, 1.5]^2.
# Deviations: grid points -> cell centres (boxes widened by half a cell, same 1681 states, 441 inputs);
#   the input enters through input_map h(u) with B = I (as specs/impact-robot-2d.yaml); cfabs runs
#   --horizon inf (interval iteration to 1e-6). Initial state (-5, -5) is ours (IMPaCT reports the
#   value function). A = I is not Schur and an input map forces K = 0: no certificate of cfabs' form
#   exists (check exits 1, missing); the MDP value is exact, the concrete guarantee is not available.
version: 1
name: patrol-robot-2d
M: 1
horizon: 10
epsilon: 1.0
initial_state: [-5.0, -5.0]
subsystems:
  - name: robot
    A: [[1.0, 0.0], [0.0, 1.0]]
    B: [[1.0, 0.0], [0.0, 1.0]]
    input_map: ["2 * u0 * cos(u1)", "2 * u0 * sin(u1)"]
    R: [[0.8660362293049649, 0.0], [0.0, 0.8660362293049649]]
    sets:
      state: [[-10.25, 10.25], [-10.25, 10.25]]
      input: [[-1.05, 1.05], [-1.05, 1.05]]
    grid:
      state: 0.5
      input: 0.1
