# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# expect: check 1
# ARCH-COMP stochastic category, "Building automation system" 7-D (ARCH-COMP19 case 2), in IMPaCT's
# verification form (no control input, coordinates as deviations from the set-point).
# Source: Kiguli/IMPaCT examples/ex_7DBAS-S/BAS7D.cpp (commit d10670a):
#   x+ = A x + noise, std_i = sqrt(1/p_i), p = (51.2821, 50, 21.7865, 23.5294, 25.1889, 26.5252,
#   91.7431) (diagonal covariance 1/p_i), states [-0.5, 0.5]^7 with steps (0.05, 0.05, 0.5, ..., 0.5)
#   -> 21*21*3^5 = 107163 points, infiniteHorizonSafeController(pessimistic): stay in the state set.
#   The same A is in sreachtools/ARCH2020 buildingAutomationSystem7D.m (loaded from case2_bas.mat: not
#   readable here, binary) and in ArchCompStochasticModels.jl cs2_bas, which add B = (0.0195, 0.02, 0, ...)
#   u, u in [15, 22], and noise Bw w with w ~ N(mu, diag(1, 1, 100, 100, 5, 5)), mu = (9, 15, 500, 500,
#   35, 35) (correlated: x3/x4 and x5/x6 share a noise component, x7 has none; its mean() also adds a
#   Q that cs2_bas never defines); property x1 in [19.5, 20.5] for 6 steps. That controlled variant is
#   not shipped: see docs/arch-comp.md.
# How it is split: the noise is diagonal, so the 7-D system is exactly a network of 7 scalar subsystems
#   x_i+ = a_ii x_i + w_i + noise_i with w = G x, G = A minus its diagonal (as specs/building-6.yaml),
#   each with its own independent noise. 107163 joint states would be a 1.1e10-entry kernel; the network
#   has 21 + 21 + 5*3 abstract states. Internal inputs: the `exact` lattice (beta = 0).
# Deviations: grid points -> cell centres (boxes widened by half a cell: the same 21/3 points per axis);
#   horizon 6 steps (the ARCH-COMP19 case-2 horizon), not IMPaCT's infinite horizon (cfabs' safety DP is
#   finite-horizon; the infinite-horizon safety value of this unbounded-noise model is 0 anyway);
#   initial state 0 (the set-point). No certificate shipped (check exits 1); `cfabs certify` finds one.
version: 1
name: bas-7d
M: 1
horizon: 6
epsilon: 0.5
initial_state: 0.0
subsystems:
  - {name: x1, A: 0.9678, D: 1.0, R: 0.13964233410759647, sets: {state: [[-0.525, 0.525]]}, grid: {state: 0.05, internal: exact}}
  - {name: x2, A: 0.9682, D: 1.0, R: 0.1414213562373095, sets: {state: [[-0.525, 0.525]]}, grid: {state: 0.05, internal: exact}}
  - {name: x3, A: 0.9494, D: 1.0, R: 0.21424281536379608, sets: {state: [[-0.75, 0.75]]}, grid: {state: 0.5, internal: exact}}
  - {name: x4, A: 0.9523, D: 1.0, R: 0.20615533281972268, sets: {state: [[-0.75, 0.75]]}, grid: {state: 0.5, internal: exact}}
  - {name: x5, A: 0.9494, D: 1.0, R: 0.1992486552000234, sets: {state: [[-0.75, 0.75]]}, grid: {state: 0.5, internal: exact}}
  - {name: x6, A: 0.9523, D: 1.0, R: 0.19416487450617853, sets: {state: [[-0.75, 0.75]]}, grid: {state: 0.5, internal: exact}}
  - {name: x7, A: 0.9794, D: 1.0, R: 0.10440307605142907, sets: {state: [[-0.75, 0.75]]}, grid: {state: 0.5, internal: exact}}
coupling:
  G:
    - [0.0, 0, 0.0036, 0, 0.0036, 0, 0.0036]
    - [0, 0.0, 0, 0.0034, 0, 0.0034, 0.0034]
    - [0.0106, 0, 0.0, 0, 0, 0, 0]
    - [0, 0.0097, 0, 0.0, 0, 0, 0]
    - [0.0106, 0, 0, 0, 0.0, 0, 0]
    - [0, 0.0097, 0, 0, 0, 0.0, 0]
    - [0.0106, 0.0097, 0, 0, 0, 0, 0.0]
