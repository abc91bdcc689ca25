# yaml-language-server: $schema=../docs/schema/spec-v1.json
# Case study 1 set up as in the paper's "Compositional Controller Synthesis": X_i = W_i = [-2, 2],
# U_i = [0, 1] (s3, s4), delta = 0.005, beta = 0.01, theta = 0.01, noise standard deviations 0.1 (s1, s2)
# and 0.6 (s3, s4), initial state (-0.35, -0.285, -1.705, -1.745), safe set [-2, 1.5] for
# T_d = 14 steps (7 two-step intervals). The paper prints no certificates for this set-up:
# `cfabs certify` finds them. The paper's W_i = [-2, 2] does not contain (G)_i * prod X_j = [-4, 4]
# (ill-posed); cfabs declares [-4, 4].
version: 1
name: case1-synthesis
M: 2
horizon: 7
epsilon: 0.5
initial_state: [-0.3525, -0.2875, -1.7025, -1.7425]   # the paper's values moved to the nearest cell centres
subsystems:
  - name: s1
    A: 1.02
    D: -0.07
    R: 0.1
    sets: {state: [[-2.0, 2.0]], internal: [[-4.0, 4.0]]}
    grid: {state: 0.005, internal: 0.01}
  - name: s2
    A: 1.04
    D: -0.06
    R: 0.1
    sets: {state: [[-2.0, 2.0]], internal: [[-4.0, 4.0]]}
    grid: {state: 0.005, internal: 0.01}
  - name: s3
    A: 0.5
    B: 1.0
    D: 0.04
    R: 0.6
    sets: {state: [[-2.0, 2.0]], input: [[0.0, 1.0]], internal: [[-4.0, 4.0]]}
    grid: {state: 0.005, input: 0.01, internal: 0.01}
  - name: s4
    A: 0.6
    B: 1.0
    D: 0.05
    R: 0.6
    sets: {state: [[-2.0, 2.0]], input: [[0.0, 1.0]], internal: [[-4.0, 4.0]]}
    grid: {state: 0.005, input: 0.01, internal: 0.01}
coupling:
  G: [[1, 0, 1, 0],
      [0, 1, 0, 1],
      [1, 1, 0, 0],
      [1, 1, 0, 0]]
