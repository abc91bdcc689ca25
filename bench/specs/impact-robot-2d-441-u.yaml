# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# IMPaCT's 2-D robot without its disturbance: Kiguli/IMPaCT examples/ex_2Drobot-R-U/robot2D.cpp (commit d10670a),
# the same model as specs/impact-robot-2d.yaml (ex_2Drobot-R-D) without w: 441 states, 121 inputs,
# noise std sqrt(1/1.3333) (that spec rounds it to sqrt(0.75)); reach [5, 8]^2 (IMPaCT's R-U has no avoid
# set, nor does bench_impact.py's robot-441-u run). No certificate (A = I, K = 0).
version: 1
name: impact-robot-2d-441-u
M: 1
horizon: 10
epsilon: 1.0
initial_state: [0.0, 0.0]
subsystems:
  - name: robot
    A: [[1.0, 0.0], [0.0, 1.0]]
    B: [[1.0, 0.0], [0.0, 1.0]]
    input_map: ["2 * u0 * cos(u1)", "2 * u0 * sin(u1)"]
    R: [[0.8660362293049649, 0.0], [0.0, 0.8660362293049649]]
    sets:
      state: [[-10.5, 10.5], [-10.5, 10.5]]
      input: [[-1.1, 1.1], [-1.1, 1.1]]
    grid:
      state: 1.0
      input: 0.2
