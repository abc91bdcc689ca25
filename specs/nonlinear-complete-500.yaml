# yaml-language-server: $schema=../docs/schema/spec-v1.json
# Nonlinear fully interconnected network of Lavaei, Soudjani, Zamani (2020):
# 500 subsystems x+ = x + 0.1 sin(0.1 x) + u + w + noise, w = -tau L x with L
# the Laplacian of the complete graph and tau = 0.4 / (n - 1).
# Certificate as printed: Mtilde = 1, K = -0.5, b = 1, X11 = 1 + pi = 2,
# X12 = 1 + K = 0.5, X22 = 0, kappa_hat = 0.99, pi = 1. The paper uses the slope
# range [0, 1] for sin; its true range is [-1, 1] (PAPER-GUIDE convention 6).
# The state set [0, 2] and input set [-1, 1] are cfabs' choice (the paper gives none).
version: 1
name: nonlinear-complete-500
M: 1
horizon: 10
epsilon: 1.0
initial_state: 1.0
subsystems:
  - name: node
    count: 500
    A: 1.0
    B: 1.0
    D: 1.0
    R: 1.0
    nonlinear: {E: 0.1, F: 0.1, phi: sin, slope: [-1.0, 1.0]}
    sets: {state: [[0.0, 2.0]], input: [[-1.0, 1.0]]}
    grid: {state: 0.005, input: 0.5, internal: exact}
    certificate: {Mtilde: 1, K: -0.5, kappa_hat: 0.99, pi: 1.0, X11: 2.0, X12: 0.5, X22: 0.0}
coupling:
  G: {laplacian: {graph: complete, tau: 0.000801603206412826}}
network:
  mu: 1.0
