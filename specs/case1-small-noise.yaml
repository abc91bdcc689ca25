# yaml-language-server: $schema=../docs/schema/spec-v1.json
# A variant of case study 1 that is NOT in the paper: the same four subsystems and
# coupling, but noise gain 0.05 instead of 1 and state sets [-1, 1] centred on the
# equilibrium. With the paper's unit noise and X_i = [0, 0.5] every abstract subsystem
# leaves its state set almost surely (exit mass 1, PAPER-GUIDE convention 8), so no
# combined guarantee is possible; this variant shows a non-vacuous combined bound.
# No certificates: run `cfabs certify specs/case1-small-noise.yaml --out out/small.yaml`.
version: 1
name: case1-small-noise
M: 2
horizon: 7
epsilon: 0.5
initial_state: 0.25
subsystems:
  - name: s1
    A: 1.02
    D: -0.07
    R: 0.05
    sets: {state: [[-1.0, 1.0]]}
    grid: {state: 0.01, internal: 0.001}
  - name: s2
    A: 1.04
    D: -0.06
    R: 0.05
    sets: {state: [[-1.0, 1.0]]}
    grid: {state: 0.01, internal: 0.001}
  - name: s3
    A: 0.5
    B: 1.0
    D: 0.04
    R: 0.05
    sets: {state: [[-1.0, 1.0]], input: [[0.0, 0.27]]}
    grid: {state: 0.01, input: 0.045, internal: 0.001}
  - name: s4
    A: 0.6
    B: 1.0
    D: 0.05
    R: 0.05
    sets: {state: [[-1.0, 1.0]], input: [[0.0, 0.27]]}
    grid: {state: 0.01, input: 0.045, internal: 0.001}
coupling:
  G: [[1, 0, 1, 0],
      [0, 1, 0, 1],
      [1, 1, 0, 0],
      [1, 1, 0, 0]]
