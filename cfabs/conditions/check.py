"""Verify every condition of the method for a spec (what ``cfabs check`` reports).

For each auxiliary subsystem: the local LMI (``Eq_888a`` or ``Eq_88a``) and the
constants its certificate implies (α_i, κ_i, ψ_i coefficient). For the network:
``Con_1a`` with the weights μ_i, ``Con111`` for μ̄ (needed only when some
β_i > 0), and well-posedness of the interconnection (checked when the spec is
loaded: a declared W_i contains (G)_i ∏X_j; the auxiliary internal grids cover
W̃_i by construction).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..network.grid import Quantization
from ..network.lift import AuxSubsystem, LiftedNetwork, lift, matrix_json
from ..spec import Spec, interval_image, state_box
from ..spec.network import declared_internal
from .lmi import (
    DEFAULT_TOL,
    Outcome,
    alpha_coefficient,
    certificate_of,
    local_key,
    local_lmi,
    network_lmi,
    psi_coefficient,
)
from .pitfalls import GridHint, grid_hints

if TYPE_CHECKING:  # cfabs.conditions.exact (rational arithmetic) is imported only by check(..., exact=True)
    from .exact import ExactOutcome, ExactReport


@dataclass(frozen=True)
class SubsystemCheck:
    """Local results for one auxiliary subsystem."""

    aux: AuxSubsystem
    local_lmi: Outcome | None  # None: no certificate
    alpha: float | None
    kappa: float | None
    psi_coefficient: float | None
    q_state: float
    beta: float
    quantization: Quantization = "radius"
    problem: str = ""
    q_disturbance: float = 0.0  # ‖E_d‖ γ_i: the disturbance's quantisation error, added to q_i in ψ_i (derivations §14)

    @property
    def q_effective(self) -> float:
        """q_i + ‖E_d‖ γ_i: the bound on the additive error term of ``Eq_555a`` (q_i without a disturbance)."""
        return self.q_state + self.q_disturbance

    @property
    def has_certificate(self) -> bool:
        return self.aux.certificate is not None

    def to_dict(self) -> dict[str, Any]:
        lmi = self.local_lmi.to_dict() if self.local_lmi is not None else {
            "holds": False, "status": "missing", "margin": None, "detail": self.problem or "no certificate"}
        out = self.aux.to_dict(self.quantization)
        out["local_lmi"] = lmi
        out["constants"] = {"alpha": self.alpha, "kappa": self.kappa, "psi_coefficient": self.psi_coefficient,
                            "psi": None if self.psi_coefficient is None else self.psi_coefficient * self.q_effective ** 2}
        return out


@dataclass(frozen=True)
class MuBarCheck:
    """``Con111`` with quadratic V_i: μ̄ <= min_i μ_i (1 − κ̂_i) λmin(M̃_i)."""

    needed: bool
    value: float | None
    required: float | None  # the largest admissible μ̄
    tol: float = DEFAULT_TOL  # relative, as for the LMI margins (1 − 0.9 < 0.1 in floating point)

    @property
    def status(self) -> str:
        if not self.needed:
            return "not needed"
        if self.value is None or self.required is None:
            return "missing"
        ok = 0 < self.value <= self.required + self.tol * max(1.0, abs(self.required))
        return "holds" if ok and self.value < 1 else "fails"

    @property
    def holds(self) -> bool:
        return self.status in ("holds", "not needed")

    def to_dict(self) -> dict[str, Any]:
        return {"holds": self.holds, "status": self.status, "needed": self.needed, "value": self.value,
                "required": self.required}


@dataclass(frozen=True)
class CheckReport:
    """Everything ``cfabs check`` reports for one spec."""

    spec: Spec
    lifted: LiftedNetwork
    subsystems: list[SubsystemCheck]
    compositional_lmi: Outcome | None
    mu: np.ndarray
    mu_bar: MuBarCheck
    well_posed: bool
    quantization: Quantization
    problems: list[str] = field(default_factory=list)
    exact: ExactReport | None = None  # with check(..., exact=True): the exact rational decisions

    def exact_outcome(self, i: int | None) -> ExactOutcome | None:
        """Exact outcome of subsystem i's local LMI (``None``: of ``Con_1a``), when computed."""
        if self.exact is None:
            return None
        return self.exact.network if i is None else self.exact.local[i]

    @functools.cached_property
    def hints(self) -> list[GridHint]:
        """Grid pitfalls (no zero input, the initial state off its cell centre; :mod:`.pitfalls`): advice, no verdict.

        Computed on first use, not by :func:`check` (certify checks every candidate)."""
        return grid_hints(self.spec, self.lifted)

    @property
    def passed(self) -> bool:
        return (all(s.local_lmi is not None and s.local_lmi.holds for s in self.subsystems)
                and self.compositional_lmi is not None and self.compositional_lmi.holds
                and self.mu_bar.holds and self.well_posed and not (self.exact is not None and self.exact.fails))

    @property
    def verdict(self) -> str:
        return "pass" if self.passed else "fail"

    def to_dict(self) -> dict[str, Any]:
        out = self._to_dict()
        if self.exact is not None:  # exact: {status: holds|fails|not_attempted, pivot, detail} per condition
            for i, sd in enumerate(out["subsystems"]):
                o = self.exact.local[i]
                sd["local_lmi"]["exact"] = o.to_dict() if o is not None else {"status": "not_attempted", "pivot": None,
                                                                              "detail": "no certificate"}
            o = self.exact.network
            out["network"]["compositional_lmi"]["exact"] = o.to_dict() if o is not None else {
                "status": "not_attempted", "pivot": None, "detail": "some certificate is missing"}
            out["exact"] = {"reading": self.exact.reading, "data": self.exact.data}
        return out

    def _to_dict(self) -> dict[str, Any]:
        net = self.compositional_lmi
        return {
            "spec": str(self.spec.source) if self.spec.source is not None else self.spec.name,
            "name": self.spec.name,
            "verdict": self.verdict,
            "M": self.lifted.M,
            "quantization": self.quantization,
            "subsystems": [s.to_dict() for s in self.subsystems],
            "network": {
                "G_aux": matrix_json(self.lifted.G_net),
                "mu": self.mu.tolist(),
                "compositional_lmi": net.to_dict() if net is not None else {"holds": False, "status": "missing",
                                                                             "margin": None, "detail": "some certificate is missing"},
                "mu_bar": self.mu_bar.to_dict(),
                "well_posed": self.well_posed,
            },
            "problems": list(self.problems),
            "hints": [h.to_dict() for h in self.hints],
        }


#: why a valid spec with ``M: auto`` is a missing condition (exit 1), not an invalid spec
UNCHOSEN_M = "M is \"auto\": no M has been chosen yet; run `cfabs certify` to choose M and the certificates"


def unchosen_m(spec: Spec) -> str | None:
    """Why ``spec`` cannot be checked yet (``M: auto``: certify chooses M), or None when it can."""
    return UNCHOSEN_M if spec.M == "auto" else None


def check(spec: Spec, *, tol: float = DEFAULT_TOL, M: int | None = None,
          quantization: Quantization = "radius", lifted: LiftedNetwork | None = None,
          exact: bool = False) -> CheckReport:
    """Verify every condition of ``spec``.

    Parameters
    ----------
    spec : Spec
    tol : float
        Relative tolerance of the margins (see :mod:`cfabs.conditions.lmi`).
    M : int, optional
        Lift with this M instead of the spec's.
    quantization : {"radius", "diameter"}
        Which quantization error q_i (and β_i) the reported constants use.
    exact : bool
        Also decide every LMI in exact rational arithmetic (:mod:`cfabs.conditions.exact`); an exact
        failure fails the report, ``not_attempted`` does not.

    Returns
    -------
    CheckReport
    """
    net = lifted if lifted is not None else lift(spec, M=M)
    results = []
    problems = []
    seen: dict[bytes, Outcome] = {}  # identical subsystems (e.g. from count:) are checked once
    for a in net.subsystems:
        q = a.state_grid.error(quantization)
        beta = a.internal_grid.error(quantization)
        qd = a.disturbance_error(quantization)
        c = a.certificate
        if c is None:
            results.append(SubsystemCheck(a, None, None, None, None, q, beta, quantization, "no certificate", qd))
            continue
        shape_problem = _certificate_shape_problem(a)
        if shape_problem:
            problems.append(f"{a.name}: {shape_problem}")
            results.append(SubsystemCheck(a, None, None, None, None, q, beta, quantization, shape_problem, qd))
            continue
        key = local_key(a)
        if key not in seen:
            seen[key] = local_lmi(a.A, a.B, a.D, c, a.nonlinear, tol)
        outcome = seen[key]
        results.append(SubsystemCheck(
            a, outcome, alpha_coefficient(c), 1.0 - c.kappa_hat, psi_coefficient(c, a.nonlinear is not None), q, beta,
            quantization, q_disturbance=qd))
    mu = spec.mu if spec.mu is not None else np.ones(net.N)
    have_all = all(r.local_lmi is not None for r in results)
    comp = network_lmi(net.G_net, [certificate_of(a) for a in net.subsystems], mu, tol) if have_all else None
    needed = any(r.beta > 0 for r in results)
    required = None
    if have_all:
        required = float(min(m_i * r.kappa * r.alpha for m_i, r in zip(mu, results)))
    mu_bar = MuBarCheck(needed=needed, value=spec.mu_bar, required=required, tol=tol)
    if needed and spec.mu_bar is None:
        problems.append("network.mu_bar is required because some internal grid has beta > 0 (eq. (4.6))")
    report = CheckReport(spec=spec, lifted=net, subsystems=results, compositional_lmi=comp, mu=mu, mu_bar=mu_bar,
                         well_posed=well_posed(net, problems), quantization=quantization, problems=problems)
    if not exact:
        return report
    from .exact import exact_check

    return dataclasses.replace(report, exact=exact_check(report))


def well_posed(net: LiftedNetwork, problems: list[str]) -> bool:
    """Whether the interconnection is well posed and every internal grid covers what it must.

    ``interconnection constraint original``: a declared W_i contains (G)_i ∏ X_j (interval
    arithmetic, 1e-12 relative). Convention 3: every grid of width β covers W̃_i within its
    per-dimension error bound, so ‖Π_w(w) − w‖ ≤ β_i on W̃_i (``eq:Pi_mu``); exact grids
    (convention 5) contain (G_a)_i X̂ by construction. Failures are appended to ``problems``.
    """
    spec = net.spec
    img = interval_image(spec.G, state_box(spec))
    W, owner = declared_internal(spec.subsystems)
    rowmax = np.zeros(spec.N)
    np.maximum.at(rowmax, owner, np.abs(img).max(axis=1) if img.size else np.zeros(0))
    tol = 1e-12 * np.maximum(1.0, rowmax)[owner]
    with np.errstate(invalid="ignore"):  # undeclared W_i are NaN rows: never flagged
        bad = (img[:, 0] < W[:, 0] - tol) | (img[:, 1] > W[:, 1] + tol)
    for i in sorted(set(owner[bad].tolist())):  # not np.unique: it imports numpy.ma (start-up)
        s, rows = spec.subsystems[i], owner == i
        problems.append(f"{s.name}: (G)_i * prod X_j = {img[rows].tolist()} is not inside the declared W_i = {W[rows].tolist()}")
    ok = not bool(bad.any())
    grids = [a for a in net.subsystems if a.internal_grid.dim > 0 and not a.internal_grid.exact]
    if not grids:
        return ok
    starts = np.concatenate([a.internal_grid.starts for a in grids])
    errors = np.concatenate([a.internal_grid.errors for a in grids])
    reach_lo = starts - errors
    reach_hi = starts + np.concatenate([a.internal_grid.steps * (a.internal_grid.counts - 1) for a in grids]) + errors
    Wt = np.concatenate([a.internal_set for a in grids], axis=0)
    gtol = 1e-9 * np.maximum(1.0, np.abs(Wt).max(axis=1))
    uncovered = (Wt[:, 0] < reach_lo - gtol) | (Wt[:, 1] > reach_hi + gtol)
    gowner = np.repeat(np.arange(len(grids)), [a.internal_grid.dim for a in grids])
    for k in sorted(set(gowner[uncovered].tolist())):
        a, rows = grids[k], gowner == k
        problems.append(f"{a.name}: the internal grid [{reach_lo[rows].tolist()}, {reach_hi[rows].tolist()}] (points ± error "
                        f"bound) does not cover W̃ = {a.internal_set.tolist()}")
    return ok and not bool(uncovered.any())




def _certificate_shape_problem(a: AuxSubsystem) -> str:
    c = a.certificate
    want = {"X11": (a.p, a.p), "X12": (a.p, a.n), "X22": (a.n, a.n)}
    for key, shape in want.items():
        got = getattr(c, key).shape
        if got != shape:
            return f"certificate {key} is {got[0]}x{got[1]} but the auxiliary subsystem needs {shape[0]}x{shape[1]}"
    return ""
