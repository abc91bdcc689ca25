# yaml-language-server: $schema=../docs/schema/spec-v1.json
# Road traffic network of Lavaei, Soudjani, Zamani (2020): a circular ring of
# 50 cells of 500 m, flow speed 100 km/h, sampling time 6.48 s, exit ratio
# q = 0.25, 6 vehicles per green light, noise gain 0.83.
#   tau * v / l = 6.48 s * 100 km/h / 0.5 km = 0.36,   a = 1 - 0.36 - 0.25 = 0.39.
# Certificate as printed (Eq_22) with pi = 1.47:
#   X11 = 0.36^2 * 2.47 = 0.320112, X12 = 0.39 * 0.36 = 0.1404, X22 = -1.9 * X11.
# The state set [0, 20] vehicles and the traffic-light input {0, 1} are cfabs' choice
# (the paper keeps densities below 20).
version: 1
name: traffic-ring-50
M: 1
horizon: 10
epsilon: 1.0
initial_state: 10.01
subsystems:
  - name: cell
    count: 50
    A: 0.39
    B: 6.0
    D: 0.36
    R: 0.83
    sets: {state: [[0.0, 20.0]], input: [[0.0, 1.0]]}
    grid: {state: 0.02, input: {points: [[0.0], [1.0]]}, internal: exact}
    certificate: {Mtilde: 1, K: 0, kappa_hat: 0.99, pi: 1.47, X11: 0.320112, X12: 0.1404, X22: -0.6082128}
coupling:
  G: {ring: {gain: 1.0}}
network:
  mu: 1.0
