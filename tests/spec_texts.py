"""Small spec texts shared by several test modules (one copy each)."""

# one subsystem, no internal input (D = 0) and no memory (A = 0): x' = u + 0.3 ς
ONE_MEMORYLESS = """
version: 1
name: one
M: 1
horizon: 4
epsilon: 0.1
initial_state: 0.05
subsystems:
  - name: s
    A: 0.0
    B: 1.0
    D: 0.0
    R: 0.3
    sets: {state: [[-1.0, 1.0]], input: [[-0.4, 0.4]], internal: [[-1.0, 1.0]]}
    grid: {state: 0.1, input: 0.2, internal: 0.5}
coupling:
  G: [[0.0]]
"""

# two coupled subsystems lifted with M = 2 (correlated aggregated noise), one with an input
COUPLED_M2 = """
version: 1
name: small-linear
M: 2
horizon: 4
epsilon: 0.2
initial_state: 0.05
subsystems:
  - name: x1
    A: 0.6
    D: 0.2
    R: 0.3
    sets: {state: [[-1.0, 1.0]]}
    grid: {state: 0.1, internal: 0.1}
  - name: x2
    A: 0.9
    B: 1.0
    D: -0.2
    R: 0.3
    sets: {state: [[-1.0, 1.0]], input: [[-0.4, 0.4]]}
    grid: {state: 0.1, input: 0.2, internal: 0.1}
coupling:
  G: [[0, 1],
      [1, 0]]
"""

# a small traffic ring (3 cells, exact interconnection, the paper's certificate)
RING3 = """
version: 1
name: ring-3
M: 1
horizon: 6
epsilon: 3.0
initial_state: 10.25
subsystems:
  - name: cell
    count: 3
    A: 0.39
    B: 6.0
    D: 0.36
    R: 0.83
    sets: {state: [[0.0, 20.0]], input: [[0.0, 1.0]]}
    grid: {state: 0.5, input: {points: [[0.0], [1.0]]}, internal: exact}
    certificate: {Mtilde: 1, K: 0, kappa_hat: 0.99, pi: 1.47, X11: 0.320112, X12: 0.1404, X22: -0.6082128}
coupling:
  G: {ring: {gain: 1.0}}
network:
  mu: 1.0
"""

# two coupled subsystems lifted with M = 2 (x1 unstable, x2 with an input): the store's fixture
STORE_M2 = """
version: 1
name: small-linear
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
    grid: {state: 0.1, internal: 0.05}
  - name: x2
    A: 0.55
    B: 1.0
    D: -0.2
    R: 0.5
    sets: {state: [[-1.0, 1.0]], input: [[0.0, 0.3]]}
    grid: {state: 0.1, input: 0.1, internal: 0.05}
coupling:
  G: [[-1, 1],
      [1, 1]]
"""

# two lattice axes (diagonal noise in 2-D) with a coupled 1-D neighbour
PLANAR = """
version: 1
name: planar
M: 1
horizon: 3
epsilon: 1.0
initial_state: [0.1, -0.1, 0.0]
subsystems:
  - name: p
    A: [[0.6, 0.1], [-0.2, 0.5]]
    D: [[0.3], [0.1]]
    R: [[0.4, 0.0], [0.0, 0.25]]
    sets: {state: [[-1.0, 1.0], [-0.5, 0.5]]}
    grid: {state: [0.25, 0.125], internal: 0.5}
  - name: q
    A: 0.3
    D: [[0.2, 0.1]]
    R: 0.3
    sets: {state: [[-1.0, 1.0]]}
    grid: {state: 0.2, internal: 0.5}
coupling:
  G: [[0, 0, 1], [1, 0, 0], [0, 1, 0]]
"""

# one subsystem with an interface gain K (write it for @K@; controller tests, no guarantee needed)
GAIN = """
version: 1
name: gain
M: 1
horizon: 3
epsilon: 0.1
initial_state: 0.05
subsystems:
  - name: g
    A: 0.5
    B: 1.0
    D: 0.0
    R: 0.2
    sets: {state: [[-1.0, 1.0]], input: [[-0.4, 0.4]], internal: [[-1.0, 1.0]]}
    grid: {state: 0.1, input: 0.2, internal: 0.5}
    certificate: {Mtilde: 1, K: @K@, kappa_hat: 0.5, pi: 1.0, X11: 1.0, X12: 0.0, X22: 0.0}
coupling:
  G: [[0.0]]
"""
