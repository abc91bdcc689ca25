"""The local LMI with the interface gain as a decision variable (B_i square and invertible).

With N = M̃ (Ã + B K) as a variable, RHS − LHS of ``Eq_888a`` / ``Eq_88a`` is
R' − Wᵀ M̃⁻¹ W − π Vᵀ M̃⁻¹ V with W = [N, M̃D, M̃E], V = [N, 0, 0] and
R' = RHS − π blkdiag(0, DᵀM̃D, EᵀM̃E) (LHS = HᵀM̃H + π blkdiag(A_clᵀM̃A_cl, DᵀM̃D, EᵀM̃E),
H = [A_cl, D, E]). By Schur complements (M̃ ≻ 0) it is ⪰ 0 iff

    [[R', Wᵀ, √π Vᵀ], [W, M̃, 0], [√π V, 0, M̃]] ⪰ 0,

linear in (M̃, N, X̄, τ) for fixed (κ̂, π). K = B⁻¹(M̃⁻¹N − Ã) is recovered afterwards
(invariant under the 1/τ rescaling); the certificate is re-checked like any other.
"""

from __future__ import annotations

from typing import Any

import cvxpy as cp
import numpy as np


def gain_is_free(B: np.ndarray) -> bool:
    """Whether the change of variables applies: B square and well conditioned."""
    return B.shape[0] == B.shape[1] and B.size > 0 and float(np.linalg.cond(B)) < 1e8


def schur_local_lmi(Mt: cp.Variable, N: cp.Variable, D: np.ndarray, E: np.ndarray | None, rhs: Any,
                    pi: cp.Parameter, sqrt_pi: cp.Parameter) -> Any:
    """The symmetric block matrix above (``rhs`` is the RHS of the LMI, as cvxpy expression)."""
    n, p = D.shape
    q = 0 if E is None else E.shape[1]
    zn = np.zeros((n, n))
    blocks_R = [[zn, np.zeros((n, p))] + ([np.zeros((n, q))] if q else []),
                [np.zeros((p, n)), D.T @ Mt @ D] + ([D.T @ Mt @ E] if q else [])]
    if q:
        blocks_R.append([np.zeros((q, n)), E.T @ Mt @ D, E.T @ Mt @ E])
    # only the diagonal blocks carry π: blkdiag(0, DᵀMD, EᵀME)
    diag = cp.bmat([[blocks_R[i][j] if i == j else np.zeros((blocks_R[i][0].shape[0] if i else n,
                                                              blocks_R[0][j].shape[1] if j else n))
                     for j in range(len(blocks_R))] for i in range(len(blocks_R))])
    Rp = rhs - pi * diag
    W = cp.hstack([N, Mt @ D] + ([Mt @ E] if q else []))
    V = cp.hstack([N, np.zeros((n, p))] + ([np.zeros((n, q))] if q else []))
    d = n + p + q
    big = cp.bmat([[Rp, W.T, sqrt_pi * V.T],
                   [W, Mt, zn],
                   [sqrt_pi * V, zn, Mt]])
    assert big.shape == (d + 2 * n, d + 2 * n)
    return 0.5 * (big + big.T)


def recover_gain(Mt: np.ndarray, N: np.ndarray, A_eff: np.ndarray, B: np.ndarray) -> np.ndarray:
    """K = B⁻¹(M̃⁻¹N − Ã)."""
    return np.linalg.solve(B, np.linalg.solve(Mt, N) - A_eff)
