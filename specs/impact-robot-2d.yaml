# yaml-language-server: $schema=../docs/schema/spec-v1.json
# IMPaCT's 2-D robot, written from its published model: IMPaCT (Wooding, Lavaei),
# examples/ex_2Drobot-R-D/robot2D.cpp ("Code: Ben Wooding 4 Jan 2024"):
#   x1+ = x1 + 2 u0 cos(u1) + w + noise,   x2+ = x2 + 2 u0 sin(u1) + w + noise,
#   noise ~ N(0, I / 1.3333) (std sqrt(1/1.3333) = 0.866 per dimension),
#   states [-10, 10]² with step 1 -> 21·21 = 441 states, inputs [-1, 1]² with step 0.2 -> 11·11 = 121,
#   disturbance w in [-0.5, 0.5] with step 0.1 (11 values); target [5, 8]²; its reach-avoid
#   variant (ex_2Drobot-RA) avoids [-1.5, 1.5]².
# IMPaCT's grids are points lb, lb + eta, ..., ub; cfabs' are cell centres, so each box is widened
# by eta/2 (the same 441 states and 121 inputs). The input enters through input_map h(u) with B = I.
# The disturbance w enters both coordinates with gain [1, 1] (`disturbance:`), quantised to its 11 values.
# For reach-avoid synthesis: --reach "[[5, 8], [5, 8]]" --avoid "[[-1.5, 1.5], [-1.5, 1.5]]".
# No certificate: A = I is not Schur and an input map needs K = 0 (Eq_2555), so no simulation
# function of this form exists; `check` reports it missing, the MDP is still exact.
version: 1
name: impact-robot-2d
M: 1
horizon: 10
epsilon: 1.0
initial_state: [0.0, 0.0]
subsystems:
  - name: robot
    A: [[1.0, 0.0], [0.0, 1.0]]
    B: [[1.0, 0.0], [0.0, 1.0]]
    input_map: ["2 * u0 * cos(u1)", "2 * u0 * sin(u1)"]
    disturbance:                # w in [-0.5, 0.5], 11 values: cells of 0.1 centred on [-0.55, 0.55]
      gain: [[1.0], [1.0]]
      set: [[-0.55, 0.55]]
      grid: 0.1
    R: [[0.8660254037844386, 0.0], [0.0, 0.8660254037844386]]
    sets:
      state: [[-10.5, 10.5], [-10.5, 10.5]]
      input: [[-1.1, 1.1], [-1.1, 1.1]]
    grid:
      state: 1.0
      input: 0.2
