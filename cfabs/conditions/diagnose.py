"""What to change when a result is a dead end: a vacuous ``Eq_25`` bound, an infeasible certify.

:func:`bound_terms` splits ``Eq_25`` into the initial-state term (V₀), the state-grid
term (ψ from δ), the internal-grid term (ψ_β from β) over the horizon;
:func:`vacuity_advice` names the dominant one and what to change. :func:`infeasible_advice`
finds the subsystems whose local LMI cannot hold together with ``Con_1a`` (one slack SDP per
scalar choice) and says what would help.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..network.lift import AuxSubsystem, LiftedNetwork, lift
from ..network.nonlinear import true_slope_range
from ..spec import Spec
from .lmi import loop_transform


@dataclass(frozen=True)
class BoundTerms:
    """The additive parts of ``Eq_25`` (before clamping to [0, 1])."""

    initial: float  # from V(a, â): V0/α(ε) (branch 1) or V0/α(ε)·(1 − κ̂)^T (branch 2)
    grid: float  # from ψ_local (state grids, δ) accumulated over the horizon
    internal: float  # from ψ_β (internal grids, β) accumulated over the horizon
    horizon: int
    branch: int


def bound_terms(V0: float, alpha_eps: float, psi_local: float, psi_beta: float, kappa: float, horizon: int,
                branch: int) -> BoundTerms:
    """The V₀ term and the ψ term of ``Eq_25`` (split by ψ_local : ψ_β) for either branch.

    Branch 1: 1 − (1 − V0/α)(1 − ψ/α)^T, the ψ term being 1 − (1 − ψ/α)^T;
    branch 2: (V0/α)(1 − κ̂)^T + ψ/(κ̂α)(1 − (1 − κ̂)^T).
    """
    psi = psi_local + psi_beta
    if branch == 1:
        initial = V0 / alpha_eps
        psi_term = 1.0 - (1.0 - min(psi / alpha_eps, 1.0)) ** horizon
    else:
        decay = (1.0 - kappa) ** horizon
        initial = V0 / alpha_eps * decay
        psi_term = psi / (kappa * alpha_eps) * (1.0 - decay)
    share = psi_local / psi if psi > 0 else 1.0
    return BoundTerms(initial, psi_term * share, psi_term * (1.0 - share), horizon, branch)


def vacuity_advice(t: BoundTerms, alpha_eps: float, source: str = "SPEC") -> str:
    """Why the theorem's bound is ≥ 1 (the dominant term) and what to change."""
    parts = {"V₀ (initial state vs its abstract cell)": t.initial, "ψ (state grids, δ)": t.grid,
             "ψ_β (internal grids, β)": t.internal}
    name, value = max(parts.items(), key=lambda kv: kv[1])
    shares = ", ".join(f"{k.split(' ')[0]} {v:.3g}" for k, v in parts.items())
    fix = {"V₀ (initial state vs its abstract cell)": "put the initial state on a grid point or refine the state grid",
           "ψ (state grids, δ)": "refine the state grids (smaller δ)",
           "ψ_β (internal grids, β)": "refine the internal grids (smaller β, or `internal: exact`)"}[name]
    horizon = (f"; the ψ terms accumulate over T_d = {t.horizon} steps: a shorter --horizon helps"
               if name != "V₀ (initial state vs its abstract cell)" and t.branch == 1 else "")
    return (f"vacuous: the theorem's bound is ≥ 1; its terms are {shares} (dominant: {name}) against α(ε) = "
            f"{alpha_eps:.3g}; {fix}{horizon} (a larger ε also lowers this bound, but every safe box a controller "
            "may use shrinks by ε: trade it, don't just raise it). "
            f"`cfabs bound {source} --sweep delta=... --sweep eps=...` shows where the bound becomes useful")


# ---------------------------------------------------------------------------
# certify found nothing: which local LMI cannot hold together with Con_1a

DIAG_KAPPAS = (0.999, 0.99, 0.9, 0.6)
DIAG_PIS = (0.01, 0.1, 1.0, 4.0)


def _local_gap(a: AuxSubsystem, kh: float, pi: float, Mt: Any, X11: Any, X12: Any, X22: Any, tau: Any) -> Any:
    """LHS − RHS of ``Eq_888a`` / ``Eq_88a`` with K = 0 (the S-procedure terms carry τ ≥ 0), as a cvxpy expression."""
    import cvxpy as cp

    A, D = a.A, a.D
    nl = a.nonlinear
    if nl is not None:
        A, b_eff = loop_transform(A, nl)
        if b_eff == 0.0:
            nl = None
    if nl is None:
        lhs = cp.bmat([[(1 + pi) * A.T @ Mt @ A, A.T @ Mt @ D], [D.T @ Mt @ A, (1 + pi) * D.T @ Mt @ D]])  # type: ignore[attr-defined]
        rhs = cp.bmat([[kh * Mt + X22, X12.T], [X12, X11]])  # type: ignore[attr-defined]
    else:
        E, F = nl.E, nl.F
        q, p = E.shape[1], D.shape[1]
        two_over_b = 0.0 if math.isinf(b_eff) else 2.0 / b_eff
        lhs = cp.bmat([[(1 + pi) * A.T @ Mt @ A, A.T @ Mt @ D, A.T @ Mt @ E],  # type: ignore[attr-defined]
                       [D.T @ Mt @ A, (1 + pi) * D.T @ Mt @ D, D.T @ Mt @ E],
                       [E.T @ Mt @ A, E.T @ Mt @ D, (1 + pi) * E.T @ Mt @ E]])
        rhs = cp.bmat([[kh * Mt + X22, X12.T, -tau * F.T], [X12, X11, np.zeros((p, q))],  # type: ignore[attr-defined]
                       [-tau * F, np.zeros((q, p)), tau * two_over_b * np.eye(q)]])
    gap = lhs - rhs
    return (gap + gap.T) / 2


def _slacks(net: LiftedNetwork, kh: float, pi: float) -> list[float] | None:
    """Smallest s_i ≥ 0 with LHS_i − RHS_i ⪯ s_i I for all i and ``Con_1a`` (μ = 1, M̃_i ⪰ I, K_i = 0); None if unsolved."""
    import cvxpy as cp

    s: list[Any]  # cvxpy Variables
    cons, s, X11s, X12s, X22s = [], [], [], [], []
    for a in net.subsystems:
        n, p = a.A.shape[0], a.D.shape[1]
        Mt, X11, X22 = (cp.Variable((k, k), symmetric=True) for k in (n, p, n))
        X12, tau, si = cp.Variable((p, n)), cp.Variable(nonneg=True), cp.Variable(nonneg=True)
        gap = _local_gap(a, kh, pi, Mt, X11, X12, X22, tau)
        cons += [Mt >> np.eye(n), si * np.eye(gap.shape[0]) - gap >> 0]
        s.append(si)
        X11s.append(X11)
        X12s.append(X12)
        X22s.append(X22)
    G = net.G_aux
    X11, X22 = cp.bmat(_diag(X11s)), cp.bmat(_diag(X22s))  # type: ignore[attr-defined]
    X12 = cp.bmat(_diag(X12s))  # type: ignore[attr-defined]
    S = G.T @ X11 @ G + G.T @ X12 + X12.T @ G + X22
    cons.append((S + S.T) / 2 << 0)
    prob = cp.Problem(cp.Minimize(cp.sum(cp.hstack(s))), cons)  # type: ignore[attr-defined]
    try:
        prob.solve(solver=cp.CLARABEL)  # type: ignore[no-untyped-call]
    except cp.SolverError:
        return None
    if prob.status != "optimal":
        return None
    return [float(v.value) for v in s]


def _diag(blocks: list[Any]) -> list[list[Any]]:
    """A block-diagonal layout of cvxpy variables (zeros off the diagonal) for ``cp.bmat``."""
    return [[b if i == j else np.zeros((b.shape[0], c.shape[1])) for j, c in enumerate(blocks)] for i, b in enumerate(blocks)]


def infeasible_advice(spec: Spec, M: int | None = None, *, max_subsystems: int = 60) -> list[str]:
    """Which subsystem's local LMI cannot hold together with ``Con_1a``, for which scalars, and what would help.

    For κ̂ ∈ DIAG_KAPPAS and a common π ∈ DIAG_PIS (K_i = 0), one SDP minimises Σ s_i subject to
    LHS_i − RHS_i ⪯ s_i I and ``Con_1a``; a subsystem with s_i > 0 at the best (κ̂, π) is one whose
    local LMI cannot be met. Empty for networks with more than ``max_subsystems`` subsystems.
    """
    net = lift(spec, M=M)
    if net.N > max_subsystems:
        return []
    best: tuple[float, float, float, list[float]] | None = None
    for kh in DIAG_KAPPAS:
        for pi in DIAG_PIS:
            sl = _slacks(net, kh, pi)
            if sl is not None and (best is None or sum(sl) < best[0]):
                best = (sum(sl), kh, pi, sl)
    if best is None:
        return []
    total, kh, pi, sl = best
    grid = f"κ̂ ∈ {{{', '.join(map(str, DIAG_KAPPAS))}}}, π ∈ {{{', '.join(map(str, DIAG_PIS))}}}, K = 0"
    if total <= 1e-6:
        return [f"the local LMIs and eq. (4.8) can hold together (κ̂ = {kh}, π = {pi}, K = 0) but not with the strict margins "
                "and μ̄ (eq. (4.6)) that certify needs: refine the internal grids (smaller β or `internal: exact`)"]
    out = []
    for a, v in zip(net.subsystems, sl):
        if v <= 1e-6:
            continue
        lmi = "eq. (5.7)" if a.nonlinear is not None else "eq. (5.8)"
        helps = []
        if a.B.shape[1] == 0:
            helps.append("an input (B, sets.input, grid.input) so that a gain K can be used")
        if a.nonlinear is not None:
            lo, hi = a.nonlinear.slope
            tlo, thi = true_slope_range(a.nonlinear.phi)
            if lo < tlo or hi > thi:
                helps.append(f"a slope range closer to {a.nonlinear.phi}'s true [{tlo:g}, {thi:g}] than [{lo:g}, {hi:g}]")
            helps.append("a smaller E·F (the nonlinearity's gain)")
        else:
            helps.append("a larger M (`M: auto`)")
        helps.append("a weaker coupling or a smaller D")
        out.append(f"{a.name}: its local LMI ({lmi}) is violated by {v:.3g} at the best κ̂ = {kh}, π = {pi}; "
                   f"would help: {'; '.join(helps)}")
    return [f"no κ̂, π of {grid} makes every local LMI hold together with eq. (4.8) (smallest total violation "
            f"{total:.3g}):", *out]
