# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# Issue 25's one-system case: the ARCH-COMP (stochastic category) 2-D integrator chain, sampled with Ts = 0.1:
#   x(k+1) = [[1, Ts], [0, 1]] x + [Ts²/2, Ts]ᵀ u + w,   w ~ N(0, Σ),  Σ = 0.01 I  (R = 0.1 I, so Σ = R Rᵀ),
# X = [-10, 10]², U = [-1, 1]. The open loop is not Schur (a double eigenvalue 1), so certify needs its
# interface gain K (LQR, scaled by the pattern search). Cells 0.5 wide, inputs on a 0.5 grid; horizon 10.
version: 1
name: certify-integrator-2d
M: 1
horizon: 5
epsilon: 2.5
initial_state: [0.0, 0.0]
subsystems:
  - name: chain
    A: [[1.0, 0.1],
        [0.0, 1.0]]
    B: [[0.005], [0.1]]
    R: [[0.1, 0.0], [0.0, 0.1]]
    sets: {state: [[-10.0, 10.0], [-10.0, 10.0]], input: [[-1.0, 1.0]]}
    grid: {state: 0.2, input: 0.5}
