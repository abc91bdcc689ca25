"""Decomposed certification: one small SDP per class of identical subsystems (docs/derivations.md §5b).

The local SDP of class k constrains its supply rate by shared scalars (ξ, ζ):
X11_k ⪯ ξ I, −ξ I ⪯ X11_k, ‖X12_k‖ ≤ ζ and X22_k ⪯ ν I with ν = −(g²ξ + 2gζ) − δ,
g ≥ ‖G_a‖₂. Then λmax of the ``Con_1a`` matrix is ≤ g²ξ + 2gζ + ν < 0, so ``Con_1a``
holds whatever the other classes chose, and the local SDPs are independent. The
objective is the class's share of the ``Eq_25`` branch-2 form (M̃ ⪰ I, so α = 1).
A fixed grid of (κ̂, ξ, ζ) is scored by every class (in parallel: :mod:`cfabs.distributed`);
the best point is re-solved with a per-class search over π_k.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np

from .lmi import loop_transform

MARGIN = 1e-7  # strict margin of the local LMI
PI_FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)


@dataclass(frozen=True)
class LocalData:
    """What the local SDP of one class needs (picklable: sent to worker processes)."""

    A: np.ndarray  # Ã + B K (loop-transformed when nonlinear)
    D: np.ndarray
    E: np.ndarray | None
    F: np.ndarray | None
    two_over_b: float
    q: float
    beta: float
    ee: np.ndarray
    count: int
    pi0: float
    c_psi: float  # 3 (nonlinear) or 2: ψ_i = (1 + c/π_i) λmax(M̃_i) q_i²


@dataclass(frozen=True)
class Point:
    """Shared scalars of the decomposition and the objective weights at that point."""

    kappa_hat: float
    xi: float
    zeta: float
    nu: float
    w_psi: float  # (1 − (1 − κ)^T)/κ
    w_v: float  # (1 − κ)^T


@dataclass(frozen=True)
class LocalSolution:
    """Objective share and matrices of one class at one point (None: infeasible)."""

    value: float
    pi: float
    Mt: np.ndarray
    X11: np.ndarray
    X12: np.ndarray
    X22: np.ndarray


def local_data(A: np.ndarray, B: np.ndarray, K: np.ndarray, D: np.ndarray, nonlinear: Any, q: float, beta: float,
               ee: np.ndarray, count: int) -> LocalData:
    """The class data with the closed loop Ã + B K (convention 6 for nonlinear subsystems)."""
    E = F = None
    two_over_b = 0.0
    if nonlinear is not None:
        A, b_eff = loop_transform(A, nonlinear)
        E, F = nonlinear.E, nonlinear.F
        two_over_b = 0.0 if math.isinf(b_eff) else 2.0 / b_eff
    Acl = A + B @ K
    nrm = float(np.linalg.norm(Acl, 2))
    pi0 = float(np.clip(0.5 * (0.97 / max(nrm, 1e-6) ** 2 - 1.0), 1e-3, 8.0))
    return LocalData(Acl, D, E, F, two_over_b, q, beta, ee, count, pi0, 3.0 if nonlinear is not None else 2.0)


BATCH = 16  # classes per SDP: separable blocks solved together (fixed, so results do not depend on workers)


class _LocalSDP:
    """The local SDPs of a batch of classes as one separable, parametrised problem (DPP)."""

    def __init__(self, batch: list[LocalData]):
        self.kh = cp.Parameter(nonneg=True)
        self.xi, self.zeta, self.nu = cp.Parameter(nonneg=True), cp.Parameter(nonneg=True), cp.Parameter()
        self.wv = cp.Parameter(nonneg=True)
        self.batch = batch
        self.opp = [cp.Parameter(nonneg=True) for _ in batch]
        self.wt = [cp.Parameter(nonneg=True) for _ in batch]
        self.wr = [cp.Parameter(nonneg=True) for _ in batch]
        self.vars: list[tuple[cp.Variable, ...]] = []
        cons: list[Any] = []
        parts: list[Any] = []
        for k, d in enumerate(batch):
            c, obj, v = self._block(d, self.opp[k], self.wt[k], self.wr[k])
            cons += c
            parts.append(obj)
            self.vars.append(v)
        self.parts = parts
        self.problem = cp.Problem(cp.Minimize(cp.sum(cp.hstack(parts))), cons)

    def _block(self, d: LocalData, opp: Any, wt: Any, wr: Any) -> tuple[list[Any], Any, tuple[cp.Variable, ...]]:
        n, p = d.D.shape
        Mt = cp.Variable((n, n), symmetric=True)
        X11, X12, X22 = cp.Variable((p, p), symmetric=True), cp.Variable((p, n)), cp.Variable((n, n), symmetric=True)
        t, r = cp.Variable(nonneg=True), cp.Variable(nonneg=True)
        A, D = d.A, d.D
        if d.E is None:
            lhs = cp.bmat([[opp * (A.T @ Mt @ A), A.T @ Mt @ D], [D.T @ Mt @ A, opp * (D.T @ Mt @ D)]])
            rhs = cp.bmat([[self.kh * Mt + X22, X12.T], [X12, X11]])
        else:
            E, F = d.E, d.F
            assert F is not None
            qd = E.shape[1]
            lhs = cp.bmat([[opp * (A.T @ Mt @ A), A.T @ Mt @ D, A.T @ Mt @ E],
                           [D.T @ Mt @ A, opp * (D.T @ Mt @ D), D.T @ Mt @ E],
                           [E.T @ Mt @ A, E.T @ Mt @ D, opp * (E.T @ Mt @ E)]])
            rhs = cp.bmat([[self.kh * Mt + X22, X12.T, -F.T],
                           [X12, X11, np.zeros((p, qd))],
                           [-F, np.zeros((qd, p)), d.two_over_b * np.eye(qd)]])
        diff = rhs - lhs
        In, Ip = np.eye(n), np.eye(p)
        cons = [0.5 * (diff + diff.T) >> MARGIN * np.eye(diff.shape[0]), Mt >> In, Mt << t * In,
                X11 << self.xi * Ip, X11 >> -self.xi * Ip, X11 << r * Ip,
                cp.bmat([[self.zeta * Ip, X12], [X12.T, self.zeta * In]]) >> 0, X22 << self.nu * In]
        obj = wt * t + self.wv * cp.trace(Mt @ d.ee) + wr * r
        return cons, obj, (Mt, X11, X12, X22)

    def solve(self, pt: Point, pis: list[float]) -> list[LocalSolution] | None:
        """Solutions of every class of the batch at ``pt`` and π_k = ``pis[k]``; None when any is infeasible."""
        self.kh.value = pt.kappa_hat
        self.xi.value, self.zeta.value, self.nu.value = pt.xi, pt.zeta, pt.nu
        self.wv.value = pt.w_v
        for k, (d, pi) in enumerate(zip(self.batch, pis)):
            self.opp[k].value = 1.0 + pi
            self.wt[k].value = pt.w_psi * (1.0 + d.c_psi / pi) * d.q ** 2 * d.count
            self.wr[k].value = pt.w_psi * d.beta ** 2 * d.count
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            try:
                self.problem.solve(solver=cp.CLARABEL)
            except cp.error.SolverError:
                return None
        if self.problem.status != "optimal":  # inaccurate results are never certificates
            return None
        sym = lambda X: 0.5 * (X + X.T)  # noqa: E731
        return [LocalSolution(float(part.value), pi, sym(np.asarray(v[0].value)), sym(np.asarray(v[1].value)),
                              np.asarray(v[2].value), sym(np.asarray(v[3].value)))
                for part, pi, v in zip(self.parts, pis, self.vars)]


def batches(datas: list[LocalData]) -> list[list[LocalData]]:
    """``datas`` in batches of BATCH (the unit of work: independent of how many workers run them)."""
    return [datas[i:i + BATCH] for i in range(0, len(datas), BATCH)]


def score_chunk(chunk: list[list[LocalData]], points: list[Point]) -> np.ndarray:
    """Objective of every batch at every point (π = each class's start value); inf where infeasible."""
    out = np.full((len(chunk), len(points)), math.inf)
    for i, batch in enumerate(chunk):
        sdp = _LocalSDP(batch)
        for j, pt in enumerate(points):
            sols = sdp.solve(pt, [d.pi0 for d in batch])
            if sols is not None:
                out[i, j] = sum(s.value for s in sols)
    return out


def solve_chunk(chunk: list[list[LocalData]], pt: Point) -> list[LocalSolution | None]:
    """At the chosen point: per class, the best π over π0 · PI_FACTORS, then a refinement ×0.7 … ×1.4."""
    res: list[LocalSolution | None] = []
    for batch in chunk:
        sdp = _LocalSDP(batch)
        best: list[LocalSolution | None] = [None] * len(batch)
        for trial in [[d.pi0 * f for d in batch] for f in PI_FACTORS]:
            _keep_better(best, sdp.solve(pt, trial))
        for f in (0.7, 1.4, 0.85, 1.2):
            pis = [d.pi0 if b is None else b.pi * f for d, b in zip(batch, best)]
            _keep_better(best, sdp.solve(pt, pis))
        res += best
    return res


def _keep_better(best: list[LocalSolution | None], sols: list[LocalSolution] | None) -> None:
    if sols is None:
        return
    for k, s in enumerate(sols):
        b = best[k]
        if b is None or s.value < b.value:
            best[k] = s
