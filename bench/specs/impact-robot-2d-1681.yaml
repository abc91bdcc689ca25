# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# IMPaCT's 2-D robot on its fine grid (1681 states), written from its published model: IMPaCT (Wooding,
# Lavaei), Kiguli/IMPaCT examples/ex_2Drobot-RA-D/robot2D.cpp (commit d10670a):
#   x1+ = x1 + 2 u0 cos(u1) + w + noise,   x2+ = x2 + 2 u0 sin(u1) + w + noise,
#   noise ~ N(0, I / 1.3333), states [-10, 10]² with step 0.5 -> 41·41 = 1681 states,
#   inputs [-1, 1]² with step 0.1 -> 21·21 = 441, disturbance w in [-1, 1] with step 0.2 (11 values);
#   reach-avoid: target [5, 8]², avoid [-1.5, 1.5]², infiniteHorizonReachController.
#   IMPaCT's paper (QEST+FORMATS 2024, Table 1) lists this case as "2D Robot R-A 1,681 441 11".
# As specs/impact-robot-2d.yaml: grid points -> cell centres (boxes widened by eta/2), input map with
# B = I, the disturbance with gain [1, 1] quantised to its 11 values; noise std sqrt(1/1.3333) (the
# 441-state spec rounds it to sqrt(0.75)). No certificate (A = I, K = 0).
version: 1
name: impact-robot-2d-1681
M: 1
horizon: 10
epsilon: 1.0
initial_state: [-5.0, -5.0]
subsystems:
  - name: robot
    A: [[1.0, 0.0], [0.0, 1.0]]
    B: [[1.0, 0.0], [0.0, 1.0]]
    input_map: ["2 * u0 * cos(u1)", "2 * u0 * sin(u1)"]
    disturbance:                # w in [-1, 1], 11 values: cells of 0.2 centred on [-1.1, 1.1]
      gain: [[1.0], [1.0]]
      set: [[-1.1, 1.1]]
      grid: 0.2
    R: [[0.8660362293049649, 0.0], [0.0, 0.8660362293049649]]
    sets:
      state: [[-10.25, 10.25], [-10.25, 10.25]]
      input: [[-1.05, 1.05], [-1.05, 1.05]]
    grid:
      state: 0.5
      input: 0.1
