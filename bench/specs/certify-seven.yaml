# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# Issue 25's 7-subsystem case: the network "seven-strong" of tests/test_robust_fallback.py (4 scalar and 3
# two-dimensional subsystems, 10 states, 7 classes, couplings so strong (‖G_a‖ = 2.36) that the decomposed
# method's norm condition has no feasible point). Certified with --method joint (auto: decomposed, then the
# joint fallback within its budget). Inputs are three points, so every gain is K = 0.
version: 1
name: certify-seven
M: 1
horizon: 10
epsilon: 2.117
initial_state: 0.0
subsystems:
  - {name: s0, A: 0.491, B: 1.0, D: 0.154, R: 0.05, sets: {state: [[-1.0, 1.0]], input: [[-0.1, 0.1]]}, grid: {state: 0.05, input: {points: [[-0.1], [0.0], [0.1]]}, internal: 0.05}}
  - {name: s1, A: [[0.312, 0.125], [0.0, 0.305]], B: [[0.0], [1.0]], D: [[0.187], [0.141]], R: [[0.05, 0.0], [0.0, 0.05]], sets: {state: [[-1.0, 1.0], [-1.0, 1.0]], input: [[-0.1, 0.1]]}, grid: {state: [0.1, 0.1], input: {points: [[-0.1], [0.0], [0.1]]}, internal: 0.05}}
  - {name: s2, A: 0.519, B: 1.0, D: 0.209, R: 0.05, sets: {state: [[-1.0, 1.0]], input: [[-0.1, 0.1]]}, grid: {state: 0.05, input: {points: [[-0.1], [0.0], [0.1]]}, internal: 0.05}}
  - {name: s3, A: [[0.581, -0.199], [0.0, 0.545]], B: [[0.0], [1.0]], D: [[0.179], [0.055]], R: [[0.05, 0.0], [0.0, 0.05]], sets: {state: [[-1.0, 1.0], [-1.0, 1.0]], input: [[-0.1, 0.1]]}, grid: {state: [0.1, 0.1], input: {points: [[-0.1], [0.0], [0.1]]}, internal: 0.05}}
  - {name: s4, A: 0.519, B: 1.0, D: 0.135, R: 0.05, sets: {state: [[-1.0, 1.0]], input: [[-0.1, 0.1]]}, grid: {state: 0.05, input: {points: [[-0.1], [0.0], [0.1]]}, internal: 0.05}}
  - {name: s5, A: [[0.559, -0.08], [0.0, 0.462]], B: [[0.0], [1.0]], D: [[0.113], [0.054]], R: [[0.05, 0.0], [0.0, 0.05]], sets: {state: [[-1.0, 1.0], [-1.0, 1.0]], input: [[-0.1, 0.1]]}, grid: {state: [0.1, 0.1], input: {points: [[-0.1], [0.0], [0.1]]}, internal: 0.05}}
  - {name: s6, A: 0.337, B: 1.0, D: 0.234, R: 0.05, sets: {state: [[-1.0, 1.0]], input: [[-0.1, 0.1]]}, grid: {state: 0.05, input: {points: [[-0.1], [0.0], [0.1]]}, internal: 0.05}}
coupling:
  G:
    - [0.0, 0.0, 0.0, 0.0, -0.279, 0.0, 0.0, 0.0, 0.0, 1.338]
    - [1.797, 0.0, 0.0, 0.0, 0.0, 0.0, 1.154, 0.0, 0.0, 0.0]
    - [0.0, 1.381, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 1.067, 0.0, 0.0, -0.876, 0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 1.23, 0.0, 0.0, 0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.183, 0.0, 0.0, 0.0]
    - [0.172, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.029, 0.0, 0.0]
