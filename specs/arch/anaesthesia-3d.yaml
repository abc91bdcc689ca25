# yaml-language-server: $schema=../../docs/schema/spec-v1.json
# expect: check 1
# ARCH-COMP stochastic category, "Automated anaesthesia delivery" (AS), base 3-compartment model in the
# 2025 simplified form (the anaesthesiologist's bolus as a second input instead of a hybrid mode).
# Source: Kiguli/IMPaCT examples/ARCH-COMP/2025/AS/AS.cpp (commit 8aa5706f):
#   x+ = A x + b (u0 + u1) + noise, A = [[0.8192, 0.03412, 0.01265], [0.01646, 0.9822, 0.0001],
#   [0.0009, 0.00002, 0.9989]], b = (0.01883, 0.0002, 0.00001), std sqrt(0.001) per axis,
#   states [1, 6] x [0, 10] x [0, 10] with steps (0.25, 1, 1) -> 21*11*11 = 2541 points,
#   u0 in {0, 1, ..., 7}, u1 in {0, 30}, finiteHorizonReachControllerSorted(pessimistic, 10):
#   reach [4, 6] x [8, 10] x [8, 10] within 10 steps, staying in the state set.
#   The same A, b and variance 1e-3 per axis: ArchCompStochasticModels.jl
#   src/benchmarks/automated_anaesthesia.jl (commit 1757c967; there the bolus of 30 is a hybrid mode q,
#   and the file is unfinished: its mode kernel A_q is empty).
#   SReachTools' base model (sreachtools/ARCH2020 automatedAnesthesiaDelivery3D.m) differs: noise b w,
#   w ~ N(0, 5) (rank-one, correlated across the 3 axes), u in [0, 7], safety in [1, 6] x [0, 10]^2 for
#   10 steps: cfabs refuses correlated noise above dimension 2, so that variant is not shipped.
# Deviations: grid points -> cell centres (boxes widened by half a cell: the same 2541 points and 16
#   inputs: B = [b, b] with u1's cells of 30 centred on 0 and 30). Initial state (3, 9, 9): the sources
#   name none (IMPaCT reports every state's value; SReachTools a set). Leaving the state set is failure
#   in the source too. No certificate shipped (check exits 1); `cfabs certify` finds one.
version: 1
name: anaesthesia-3d
M: 1
horizon: 10
epsilon: 0.5
initial_state: [3.0, 9.0, 9.0]
subsystems:
  - name: patient
    A: [[0.8192, 0.03412, 0.01265],
        [0.01646, 0.9822, 0.0001],
        [0.0009, 0.00002, 0.9989]]
    B: [[0.01883, 0.01883], [0.0002, 0.0002], [0.00001, 0.00001]]
    R: [[0.03162277660168379, 0.0, 0.0],
        [0.0, 0.03162277660168379, 0.0],
        [0.0, 0.0, 0.03162277660168379]]
    sets:
      state: [[0.875, 6.125], [-0.5, 10.5], [-0.5, 10.5]]
      input: [[-0.5, 7.5], [-15.0, 45.0]]
    grid:
      state: [0.25, 1.0, 1.0]
      input: [1.0, 30.0]
