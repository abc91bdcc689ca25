# yaml-language-server: $schema=../docs/schema/spec-v1.json
# The motivating example (Example "Motivation Example") of Lavaei, Soudjani,
# Zamani (2020): subsystem 1 is unstable, the 2-step auxiliary subsystems are
# stable. The paper gives no sets, grids or certificates: the sets and grids
# below are cfabs' choice, and `cfabs certify` finds the certificates.
version: 1
name: motivating-example
M: 2
horizon: 5
epsilon: 0.5
initial_state: 0.01
subsystems:
  - name: x1
    A: 1.01
    D: 0.4
    R: 1.0
    sets: {state: [[-1.0, 1.0]]}
    grid: {state: 0.02, internal: 0.001}
  - name: x2
    A: 0.55
    D: -0.2
    R: 1.0
    sets: {state: [[-1.0, 1.0]]}
    grid: {state: 0.02, internal: 0.001}
coupling:
  G: [[-1, 1],
      [1, 1]]
