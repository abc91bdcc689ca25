"""What to change when a result is a dead end: a vacuous ``Eq_25`` bound, an infeasible certify.

:func:`bound_terms` splits ``Eq_25`` into the initial-state term (V₀), the state-grid
term (ψ from δ), the internal-grid term (ψ_β from β) over the horizon;
:func:`vacuity_advice` names the dominant one and what to change.
"""

from __future__ import annotations

from dataclasses import dataclass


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
            f"{alpha_eps:.3g}; {fix}, or increase ε{horizon}. "
            f"`cfabs bound {source} --sweep delta=... --sweep eps=...` shows where the bound becomes useful")
