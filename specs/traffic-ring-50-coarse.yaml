# yaml-language-server: $schema=../docs/schema/spec-v1.json
# Road traffic ring of Lavaei, Soudjani, Zamani (2020) on a coarse grid, for `cfabs synthesize`
# (the paper keeps every cell's density below 20 vehicles). Dynamics, sets, inputs, noise and the
# certificate are those of specs/traffic-ring-50.yaml:
#   tau * v / l = 6.48 s * 100 km/h / 0.5 km = 0.36,   a = 1 - 0.36 - 0.25 = 0.39.
# Certificate as printed (Eq_22) with pi = 1.47:
#   X11 = 0.36^2 * 2.47 = 0.320112, X12 = 0.1404, X22 = -1.9 * X11.
# What changes against traffic-ring-50.yaml:
#   * grid.state 0.1 instead of 0.02: n_x = 200 and (exact interconnection w_i = x_(i-1))
#     n_w = 200, so one MDP of 200 * 200 * 2 * 201 = 1.6e7 probabilities instead of 2e9;
#   * initial_state 10.05, the centre of the cell [10.0, 10.1] (10.01 is a centre of the fine grid),
#     so that V(a, a_hat) = 0;
#   * epsilon 3.0 instead of 1.0: with delta = 0.1, psi / kappa_hat = 29.5 and the bound of Eq_25 is
#     2.82 / epsilon^2 (vacuous at epsilon = 1); at epsilon = 3 it is 0.31, and `cfabs synthesize`
#     on the safe box shrunk by 3 gives a non-vacuous guarantee for the concrete ring.
version: 1
name: traffic-ring-50-coarse
M: 1
horizon: 10
epsilon: 3.0
initial_state: 10.05
subsystems:
  - name: cell
    count: 50
    A: 0.39
    B: 6.0
    D: 0.36
    R: 0.83
    sets: {state: [[0.0, 20.0]], input: [[0.0, 1.0]]}
    grid: {state: 0.1, input: {points: [[0.0], [1.0]]}, internal: exact}
    certificate: {Mtilde: 1, K: 0, kappa_hat: 0.99, pi: 1.47, X11: 0.320112, X12: 0.1404, X22: -0.6082128}
coupling:
  G: {ring: {gain: 1.0}}
network:
  mu: 1.0
