"""The SDP of ``cfabs certify`` for fixed scalars, and its free-gain local LMI.

Free gain (B_i square and invertible):
With N = M̃ (Ã + B K) as a variable, RHS − LHS of ``Eq_888a`` / ``Eq_88a`` is
R' − Wᵀ M̃⁻¹ W − π Vᵀ M̃⁻¹ V with W = [N, M̃D, M̃E], V = [N, 0, 0] and
R' = RHS − π blkdiag(0, DᵀM̃D, EᵀM̃E) (LHS = HᵀM̃H + π blkdiag(A_clᵀM̃A_cl, DᵀM̃D, EᵀM̃E),
H = [A_cl, D, E]). By Schur complements (M̃ ≻ 0) it is ⪰ 0 iff

    [[R', Wᵀ, √π Vᵀ], [W, M̃, 0], [√π V, 0, M̃]] ⪰ 0,

linear in (M̃, N, X̄, τ) for fixed (κ̂, π). K = B⁻¹(M̃⁻¹N − Ã) is recovered afterwards
(invariant under the 1/τ rescaling); the certificate is re-checked like any other.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np

from ..conditions.lmi import loop_transform
from ..errors import InternalError
from ..network.lift import AuxSubsystem, LiftedNetwork
from ..spec import Certificate
from ..store.identity import class_key

MARGIN = 1e-7  # strict margin of every LMI in the SDP


def gain_is_free(B: np.ndarray) -> bool:
    """Whether the change of variables applies: B square and well conditioned."""
    return B.shape[0] == B.shape[1] and B.size > 0 and float(np.linalg.cond(B)) < 1e8


def schur_local_lmi(Mt: cp.Variable, N: cp.Variable, D: np.ndarray, E: np.ndarray | None, rhs: Any,
                    pi: cp.Parameter, sqrt_pi: cp.Parameter) -> Any:
    """The symmetric block matrix above (``rhs`` is the RHS of the LMI, as cvxpy expression)."""
    n, p = D.shape
    q = 0 if E is None else E.shape[1]
    E = np.zeros((n, 0)) if E is None else E  # only read where q > 0
    zn = np.zeros((n, n))
    blocks_R = [[zn, np.zeros((n, p))] + ([np.zeros((n, q))] if q else []),
                [np.zeros((p, n)), D.T @ Mt @ D] + ([D.T @ Mt @ E] if q else [])]
    if q:
        blocks_R.append([np.zeros((q, n)), E.T @ Mt @ D, E.T @ Mt @ E])
    # only the diagonal blocks carry π: blkdiag(0, DᵀMD, EᵀME)
    diag = cp.bmat([[blocks_R[i][j] if i == j else np.zeros((blocks_R[i][0].shape[0] if i else n,  # type: ignore[attr-defined]
                                                              blocks_R[0][j].shape[1] if j else n))
                     for j in range(len(blocks_R))] for i in range(len(blocks_R))])
    Rp = rhs - pi * diag
    W = cp.hstack([N, Mt @ D] + ([Mt @ E] if q else []))  # type: ignore[attr-defined]
    V = cp.hstack([N, np.zeros((n, p))] + ([np.zeros((n, q))] if q else []))  # type: ignore[attr-defined]
    d = n + p + q
    big = cp.bmat([[Rp, W.T, sqrt_pi * V.T],  # type: ignore[attr-defined]
                   [W, Mt, zn],
                   [sqrt_pi * V, zn, Mt]])
    assert big.shape == (d + 2 * n, d + 2 * n)
    return 0.5 * (big + big.T)


def recover_gain(Mt: np.ndarray, N: np.ndarray, A_eff: np.ndarray, B: np.ndarray) -> np.ndarray:
    """K = B⁻¹(M̃⁻¹N − Ã)."""
    return np.linalg.solve(B, np.linalg.solve(Mt, N) - A_eff)


def _effective_A(a: AuxSubsystem) -> np.ndarray:
    return loop_transform(a.A, a.nonlinear)[0] if a.nonlinear is not None else a.A


# ---------------------------------------------------------------------------
# the SDP for fixed scalars


@dataclass
class _Class:
    """Identical auxiliary subsystems sharing one certificate."""

    members: list[int]
    aux: AuxSubsystem
    q: float
    beta: float
    ee: np.ndarray  # Σ over members of e eᵀ, e = a_i − Π(a_i)


def _classes(net: LiftedNetwork, report_q: list[float], report_b: list[float], keep: bool = False) -> list[_Class]:
    x0 = net.spec.initial_state
    groups: dict[bytes, _Class] = {}
    for i, a in enumerate(net.subsystems):
        key = class_key(a) + np.float64(report_q[i]).tobytes() + np.float64(report_b[i]).tobytes()
        if keep and a.certificate is not None:
            key += b"cert" + repr(a.certificate.model_dump()).encode()
        e = x0[net.state_offsets[i]:net.state_offsets[i + 1]]
        if a.state_grid.index_of(e)[0] >= 0:
            e = e - a.state_grid.quantize(e)[0]
        else:
            e = np.zeros_like(e)
        if key not in groups:
            groups[key] = _Class([i], a, report_q[i], report_b[i], np.outer(e, e))
        else:
            groups[key].members.append(i)
            groups[key].ee = groups[key].ee + np.outer(e, e)
    return list(groups.values())


def radius_classes(net: LiftedNetwork) -> list[_Class]:
    """:func:`_classes` with the state and internal grids' radius errors (what auto and decomposed certify use)."""
    return _classes(net, [a.state_grid.error("radius") for a in net.subsystems],
                    [a.internal_grid.error("radius") for a in net.subsystems])


def _is_normal(G: Any) -> bool:
    """GᵀG = GGᵀ to 1e-12 relative (dense or sparse G: no dense copy of a sparse one)."""
    if G.size == 0:
        return True
    D = G.T @ G - G @ G.T
    scale = max(1.0, float(abs(G).max()) ** 2)
    worst = float(abs(D).max()) if D.size else 0.0
    return worst <= 1e-12 * scale


class _Problem:
    """A parametrised cvxpy problem for one choice of gains; scalars are cvxpy Parameters."""

    def __init__(self, net: LiftedNetwork, classes: list[_Class], gains: list[np.ndarray | None], horizon: int,
                 fixed: dict[int, Certificate] | None = None):
        self.net = net
        self.classes = classes
        self.gains = gains
        self.fixed = fixed or {}
        self.kappa_hat: Any = cp.Parameter(nonneg=True, value=0.9)
        self.one_plus_pi: list[Any] = [cp.Parameter(nonneg=True, value=2.0) for _ in classes]
        self.sqrt_pi = [cp.Parameter(nonneg=True, value=1.0) for _ in classes]
        self.scale = cp.Parameter(pos=True, value=1.0)  # M̃_i ⪰ c I: the overall scale (matters when β > 0)  # √π of the free-gain Schur form
        # objective weights (already multiplied by the Eq_25 branch-2 factors and normalised)
        self.psi_weight = [cp.Parameter(nonneg=True, value=1.0) for _ in classes]  # (1 + c/π) q² per member
        self.r_weight = [cp.Parameter(nonneg=True, value=0.0) for _ in classes]  # β_i² per member
        self.w_v = cp.Parameter(nonneg=True, value=1.0)
        self.beta_weight = cp.Parameter(nonneg=True, value=0.0)  # ‖β‖² / μ̄²
        self.vars: list[dict[str, Any]] = []
        cons: list[Any] = []
        obj_psi = 0
        obj_v = 0
        need_beta = any(c.beta > 0 for c in classes)
        for k, c in enumerate(classes):
            a = c.aux
            n, p = a.n, a.p
            if k in self.fixed:  # a given certificate: constants in the network LMI, already checked locally
                fc = self.fixed[k]
                self.vars.append({"Mt": fc.Mtilde, "X11": fc.X11, "X12": fc.X12, "X22": fc.X22, "tau": None, "r": None})
                continue
            Mt = cp.Variable((n, n), symmetric=True)
            X11 = cp.Variable((p, p), symmetric=True)
            X12 = cp.Variable((p, n))
            X22 = cp.Variable((n, n), symmetric=True)
            t = cp.Variable(nonneg=True)
            tau = cp.Variable(nonneg=True) if a.nonlinear is not None else None
            A = _effective_A(a)
            free_gain = gains[k] is None  # K_i is a decision variable (cfabs.certification.sdp)
            Acl = A + a.B @ (np.zeros((a.m, n)) if free_gain else gains[k])
            D = a.D
            opp = self.one_plus_pi[k]
            if a.nonlinear is None:
                lhs = cp.bmat([[opp * (Acl.T @ Mt @ Acl), Acl.T @ Mt @ D],  # type: ignore[attr-defined]
                               [D.T @ Mt @ Acl, opp * (D.T @ Mt @ D)]])
                rhs = cp.bmat([[self.kappa_hat * Mt + X22, X12.T], [X12, X11]])  # type: ignore[attr-defined]
                dim = n + p
            else:
                E, F = a.nonlinear.E, a.nonlinear.F
                if tau is None:
                    raise InternalError("certify_sdp: a nonlinear class has no multiplier τ")
                q = E.shape[1]
                b_eff = loop_transform(a.A, a.nonlinear)[1]
                two_b = 0.0 if math.isinf(b_eff) else 2.0 / b_eff
                lhs = cp.bmat([  # type: ignore[attr-defined]
                    [opp * (Acl.T @ Mt @ Acl), Acl.T @ Mt @ D, Acl.T @ Mt @ E],
                    [D.T @ Mt @ Acl, opp * (D.T @ Mt @ D), D.T @ Mt @ E],
                    [E.T @ Mt @ Acl, E.T @ Mt @ D, opp * (E.T @ Mt @ E)],
                ])
                rhs = cp.bmat([  # type: ignore[attr-defined]
                    [self.kappa_hat * Mt + X22, X12.T, -tau * F.T],
                    [X12, X11, np.zeros((p, q))],
                    [-tau * F, np.zeros((q, p)), tau * two_b * np.eye(q)],
                ])
                dim = n + p + q
                # with fixed neighbours the scale is pinned: rescaling by 1/τ would change Con_1a
                cons.append(tau == 1.0 if self.fixed else tau >= 1e-6)
            Nv = cp.Variable((n, n)) if free_gain else None
            if Nv is not None:
                big = schur_local_lmi(Mt, Nv, D, a.nonlinear.E if a.nonlinear is not None else None, rhs, opp - 1,
                                      self.sqrt_pi[k])
                cons.append(big >> MARGIN * np.eye(big.shape[0]))
            else:
                diff = rhs - lhs
                cons.append(0.5 * (diff + diff.T) >> MARGIN * np.eye(dim))
            cons += [Mt >> self.scale * np.eye(n), Mt << t * np.eye(n)]
            obj_psi = obj_psi + self.psi_weight[k] * t
            obj_v = obj_v + self.w_v * cp.trace(Mt @ c.ee)  # type: ignore[attr-defined]
            r = None
            if need_beta and c.beta > 0:
                r = cp.Variable(nonneg=True)
                cons.append(X11 << r * np.eye(p))
                obj_psi = obj_psi + self.r_weight[k] * r
            self.vars.append({"Mt": Mt, "X11": X11, "X12": X12, "X22": X22, "tau": tau, "r": r, "N": Nv})
        obj_psi = self._network_constraints(cons, obj_psi, need_beta)
        self.problem = cp.Problem(cp.Minimize(obj_psi + obj_v), cons)

    def _network_constraints(self, cons: list[Any], obj_psi: Any, need_beta: bool) -> Any:
        """``Con_1a`` (exactly per eigenvalue of G_a for one scalar class with a normal G_a) and the σmax(C)² epigraph."""
        net, classes = self.net, self.classes
        self.s: Any = None
        G = net.G_aux
        reduced = (len(classes) == 1 and classes[0].aux.n == 1 and classes[0].aux.p == 1 and _is_normal(G))
        self.reduced = reduced
        if reduced:
            lam = np.linalg.eigvals(G)
            pts = np.unique(np.round(np.stack([np.abs(lam) ** 2, lam.real, lam.imag], axis=1), 12), axis=0)
            v = self.vars[0]
            x1, x2, x3 = v["X11"][0, 0], v["X12"][0, 0], v["X22"][0, 0]
            cons.append(x1 * pts[:, 0] + 2 * x2 * pts[:, 1] + x3 <= -MARGIN)
            if need_beta:
                s = self.s = cp.Variable(nonneg=True)
                for _, re, im in pts:
                    cons.append(cp.square(x1 * re + x2) + cp.square(x1 * im) <= s)  # type: ignore[attr-defined]
                obj_psi = obj_psi + self.beta_weight * s
        else:
            idx = [0] * net.N
            for k, c in enumerate(classes):
                for i in c.members:
                    idx[i] = k
            X11b = _bdiag([self.vars[idx[i]]["X11"] for i in range(net.N)],
                          [(net.subsystems[i].p, net.subsystems[i].p) for i in range(net.N)])
            X12b = _bdiag([self.vars[idx[i]]["X12"] for i in range(net.N)],
                          [(net.subsystems[i].p, net.subsystems[i].n) for i in range(net.N)])
            X22b = _bdiag([self.vars[idx[i]]["X22"] for i in range(net.N)],
                          [(net.subsystems[i].n, net.subsystems[i].n) for i in range(net.N)])
            S = G.T @ X11b @ G + G.T @ X12b + X12b.T @ G + X22b
            ntot = G.shape[1]
            cons.append(0.5 * (S + S.T) << -MARGIN * np.eye(ntot))
            if need_beta:
                s = self.s = cp.Variable(nonneg=True)
                C = G.T @ X11b + X12b.T  # n_tot x p_tot
                ptot = G.shape[0]
                cons.append(cp.bmat([[s * np.eye(ptot), C.T], [C, np.eye(ntot)]]) >> 0)  # type: ignore[attr-defined]
                obj_psi = obj_psi + self.beta_weight * s
        return obj_psi

    def solve(self) -> str:
        """Solve with Clarabel; the status is returned (inaccurate results are never used as certificates)."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "solution may be inaccurate": reported via the status
            try:
                self.problem.solve(solver=cp.CLARABEL)  # type: ignore[no-untyped-call]
            except cp.error.SolverError:
                return "solver_error"
        return self.problem.status

    def certificates(self) -> list[Certificate]:
        out = []
        for k, c in enumerate(self.classes):
            if k in self.fixed:
                out.append(self.fixed[k])
                continue
            values = {nm: None if var is None else np.asarray(var.value) for nm, var in self.vars[k].items()}
            out.append(class_certificate(c, values, self.gains[k], float(self.kappa_hat.value),
                                         float(self.one_plus_pi[k].value) - 1.0))
        return out


def class_certificate(c: _Class, values: Mapping[str, np.ndarray | None], gain: np.ndarray | None, kappa_hat: float,
                      pi: float) -> Certificate:
    """The certificate of class ``c`` from one solve's variable values (``Mt``, ``X11``, ``X12``, ``X22``, optional
    ``tau`` and ``N``): symmetrised, divided by τ, with K recovered from N where the gain was a variable, else ``gain``.
    Shared by the cvxpy problem and :class:`cfabs.certification.direct.DirectProblem`."""
    def sym(X: np.ndarray) -> np.ndarray:
        return 0.5 * (X + X.T)

    def get(name: str) -> np.ndarray:
        v = values.get(name)
        if v is None:
            raise InternalError(f"certify: the solve returned no value of {name}")
        return v

    tau, N = values.get("tau"), values.get("N")
    scale = 1.0 / float(np.asarray(tau).reshape(-1)[0]) if tau is not None else 1.0
    Mt = sym(get("Mt"))
    K = gain if N is None else recover_gain(Mt, N, _effective_A(c.aux), c.aux.B)
    return Certificate(Mtilde=Mt * scale, K=K if c.aux.m else None, kappa_hat=kappa_hat, pi=pi,
                       X11=sym(get("X11")) * scale, X12=get("X12") * scale, X22=sym(get("X22")) * scale)


def _bdiag(blocks: list[Any], shapes: list[tuple[int, int]]) -> Any:
    N = len(blocks)
    rows = []
    for i in range(N):
        row = []
        for j in range(N):
            row.append(blocks[i] if i == j else np.zeros((shapes[i][0], shapes[j][1])))
        rows.append(row)
    return cp.bmat(rows)  # type: ignore[attr-defined]


