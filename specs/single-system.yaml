# yaml-language-server: $schema=../docs/schema/spec-v1.json
# One system alone (issue 15): a 2-D stable linear system with a constant term and an
# input, no internal input (no D), no coupling and no network block. Its guarantee is the
# local LMI alone: Con_1a has no X11-terms (G_a is 0 x n) and holds with X22 = 0, and no
# internal grid means beta = 0, so neither mu_bar nor Con111 is needed (docs/derivations.md §13).
version: 1
name: single-system
M: 1
horizon: 5
epsilon: 0.5
initial_state: [0.0, 0.0]
subsystems:
  - name: plant
    A: [[0.6, 0.1],
        [0.0, 0.5]]
    B: [[1.0], [0.5]]
    c: [0.05, -0.02]
    R: [[0.05, 0.0], [0.0, 0.05]]
    sets: {state: [[-1.0, 1.0], [-1.0, 1.0]], input: [[-0.2, 0.2]]}
    grid: {state: 0.1, input: 0.1}
    certificate:                # hand-checkable: (1 + pi) λmax(AᵀA) = 2 · 0.3881 = 0.776 <= kappa_hat = 0.8
      Mtilde: [[1.0, 0.0], [0.0, 1.0]]
      kappa_hat: 0.8
      pi: 1.0
