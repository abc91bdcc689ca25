# yaml-language-server: $schema=../docs/schema/spec-v1.json
# IMPaCT's 4-D building automation system (BAS) example, written from its published model:
# IMPaCT (Wooding, Lavaei), examples/ex_4DBAS/BAS4D.cpp ("Created by Ben Wooding 6 Jan 2024"):
#   x+ = A x + B u + Q + noise, noise ~ N(0, diag(0.0774, 0.0774, 0.3872, 0.3098)),
#   states [19, 21]² x [30, 36]² with steps (0.5, 0.5, 1, 1) -> 5·5·7·7 = 1225 states,
#   input u in {17, 18, 19, 20} (4 inputs), finite-horizon safety (10 steps).
# IMPaCT's states are grid points lb, lb + eta, ..., ub; cfabs' are cell centres, so each box
# is widened by eta/2 (the same 1225 representative points). Q is the constant term c.
# One system alone: no D, no coupling (issue 15). No certificate: `cfabs certify` finds one.
version: 1
name: impact-bas-4d
M: 1
horizon: 10
epsilon: 0.5
initial_state: [20.0, 20.0, 33.0, 33.0]
subsystems:
  - name: bas
    A: [[0.6682, 0.0, 0.02632, 0.0],
        [0.0, 0.6830, 0.0, 0.02096],
        [1.0005, 0.0, -0.000499, 0.0],
        [0.0, 0.8004, 0.0, 0.1996]]
    B: [[0.1320], [0.1402], [0.0], [0.0]]
    c: [3.4378, 2.9272, 13.0207, 10.4166]
    R: [[0.27820855486487113, 0.0, 0.0, 0.0],
        [0.0, 0.27820855486487113, 0.0, 0.0],
        [0.0, 0.0, 0.6222539674441618, 0.0],
        [0.0, 0.0, 0.0, 0.5565968020030299]]
    sets:
      state: [[18.75, 21.25], [18.75, 21.25], [29.5, 36.5], [29.5, 36.5]]
      input: [[16.5, 20.5]]
    grid:
      state: [0.5, 0.5, 1.0, 1.0]
      input: 1.0
