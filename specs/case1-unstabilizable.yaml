# yaml-language-server: $schema=../docs/schema/spec-v1.json
# Case study 1 of Lavaei, Soudjani, Zamani (2020): four linear subsystems, the
# first two unstabilizable, lifted with M = 2. Certificates as printed in the
# paper (section "Network with Unstabilizable Subsystems").
version: 1
name: case1-unstabilizable
M: 2
horizon: 7
epsilon: 0.5
# The paper starts both networks at 1 (all ones), which lies outside X_i = [0, 0.5];
# 0.25 is the centre of a state cell inside X_i.
initial_state: 0.25
subsystems:
  - name: s1
    A: 1.02
    D: -0.07
    R: 1.0
    sets: {state: [[0.0, 0.5]], internal: [[0.0, 1.0]]}
    grid: {state: 0.004, internal: 0.0001}
    certificate: {Mtilde: 1, kappa_hat: 0.96, pi: 0.1, X11: 1.1, X12: 0.89, X22: -0.05}
  - name: s2
    A: 1.04
    D: -0.06
    R: 1.0
    sets: {state: [[0.0, 0.5]], internal: [[0.0, 1.0]]}
    grid: {state: 0.004, internal: 0.0001}
    certificate: {Mtilde: 1, kappa_hat: 0.99, pi: 0.05, X11: 1.05, X12: 0.95, X22: -0.03}
  - name: s3
    A: 0.5
    B: 1.0
    D: 0.04
    R: 1.0
    sets: {state: [[0.0, 0.5]], input: [[0.0, 0.45]], internal: [[0.0, 1.0]]}
    grid: {state: 0.004, input: 0.006, internal: 0.0001}
    certificate: {Mtilde: 1, K: 0, kappa_hat: 0.64, pi: 0.99, X11: 1.99, X12: 0.24, X22: -0.2}
  - name: s4
    A: 0.6
    B: 1.0
    D: 0.05
    R: 1.0
    sets: {state: [[0.0, 0.5]], input: [[0.0, 0.45]], internal: [[0.0, 1.0]]}
    grid: {state: 0.004, input: 0.006, internal: 0.0001}
    certificate: {Mtilde: 1, K: 0, kappa_hat: 0.63, pi: 0.99, X11: 1.99, X12: 0.35, X22: -0.03}
coupling:
  G: [[1, 0, 1, 0],
      [0, 1, 0, 1],
      [1, 1, 0, 0],
      [1, 1, 0, 0]]
network:
  mu: 1.0
  mu_bar: 0.005
