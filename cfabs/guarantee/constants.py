"""The network constants α, κ, ψ of the simulation function (eq. (8.8) with quadratic V_i, the tighter ψ_β
term) and the two branches of Theorem 3.2's bound (eq. (3.4)). Derivations: docs/derivations.md §2–3, §6, §10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..conditions.blocks import block_lambda_max
from ..conditions.check import CheckReport, SubsystemCheck
from ..conditions.exact import exact_check
from ..conditions.lmi import Outcome, certificate_of, network_lmi_matrix, x_blocks
from ..errors import CertificateError, InternalError, SpecError
from ..network.lift import block_diag_csr
from ..report.members import describe_members
from ..spec import Certificate, Spec

#: ‖G_aᵀX11 + X12ᵀ‖₂ by a dense SVD up to this many entries, else a proved sparse upper bound (_psi_beta)
DENSE_BOUND_MAX = 250_000  # the shipped specs (≤ 500 x 500) keep the SVD; 1500 x 1000 takes ~20 s on a loaded machine

#: network matrices of Con_1a up to this many states are re-evaluated densely (effective_certificates)
DENSE_NETWORK_MAX = 1000


@dataclass(frozen=True)
class NetworkConstants:
    """α, κ and ψ of the network simulation function (``overall-error``)."""

    alpha: float
    kappa: float
    psi_local: float
    psi_beta: float
    q: np.ndarray
    beta: np.ndarray

    @property
    def psi(self) -> float:
        return self.psi_local + self.psi_beta


def _checked(o: Outcome | None, what: str) -> Outcome:
    """The outcome of a condition that :func:`require_certified` has seen hold (None: it was never evaluated)."""
    if o is None:
        raise CertificateError(f"{what}: not evaluated (some certificate is missing)")
    return o


def _psi_coefficient(s: SubsystemCheck) -> float:
    """c_i of a certified subsystem (None only without a certificate, which require_certified refuses)."""
    if s.psi_coefficient is None:
        raise CertificateError(f"{s.aux.name}: no certificate")
    return s.psi_coefficient


def effective_certificates(report: CheckReport) -> tuple[list[Certificate], float]:
    """Certificates that hold *exactly*, and the network LMI's remaining slack.

    ``check`` accepts a margin down to −tol·scale; the bound must not. A local
    margin η_i < 0 means LHS ⪯ RHS + |η_i| I, i.e. the LMI holds exactly with
    κ̂_i' = κ̂_i + |η_i|/λmin(M̃_i) (since |η_i| I ⪯ (|η_i|/λmin) M̃_i) and
    X̄_i^{11}' = X̄_i^{11} + |η_i| I. ``Con_1a`` is then re-evaluated with these
    X̄^{11}; a remaining λmax > 0 is returned as slack and charged to κ by
    :func:`network_constants` (e^T S e ≤ slack ‖e‖² ≤ slack · V / α).
    A condition whose float margin is negative but which holds in exact rational
    arithmetic (:mod:`cfabs.conditions.exact`, computed only when needed) needs no absorption.

    Raises
    ------
    CertificateError
        When absorbing a violation pushes some κ̂_i' to 1 or beyond, or when a nonlinear subsystem's local LMI
        holds only within the tolerance (its slope block cannot be absorbed).
    """

    exact = report.exact

    def holds_exactly(i: int | None) -> bool:  # i = None: Con_1a
        nonlocal exact
        if exact is None:
            exact = exact_check(report)
        o = exact.network if i is None else exact.local[i]
        return o is not None and o.status == "holds"

    out: list[Certificate] = []
    changed = False
    for i, s in enumerate(report.subsystems):
        c = certificate_of(s.aux)
        eta = max(0.0, -float(_checked(s.local_lmi, s.aux.name).margin))
        if eta > 0.0 and holds_exactly(i):
            eta = 0.0
        if eta > 0.0 and s.aux.nonlinear is not None:
            # LHS ⪯ RHS + η I covers the slope block of eq. (5.7) too; κ̂ and X̄11 absorb only the state and
            # internal-input blocks, so the adjusted certificate would still fail there (issue 22)
            raise CertificateError(
                f"no guarantee: the local LMI (eq. (5.7)) of the nonlinear subsystem {s.aux.name!r} holds only within "
                f"the tolerance (margin {-eta:.3g}) and not exactly, and its slope block cannot be absorbed into κ̂; "
                "tighten the certificate (e.g. `cfabs certify --all`)")
        if eta > 0.0:
            changed = True
            kh = c.kappa_hat + eta / float(np.linalg.eigvalsh(c.Mtilde)[0])
            if kh >= 1.0:
                raise CertificateError(
                    f"no guarantee: the local LMI of {s.aux.name!r} holds only within the tolerance (margin {-eta:.3g}); "
                    f"absorbing it needs κ̂ = {kh:.3g} >= 1. Tighten the certificate (e.g. `cfabs certify --all`)")
            X11 = x_blocks(c)[0]
            c = c.model_copy(update={"kappa_hat": kh, "X11": X11 + eta * np.eye(X11.shape[0])})
        out.append(c)
    if not changed:  # the certificates are the checked ones: reuse check's Con_1a margin (−λmax)
        slack = max(0.0, -float(_checked(report.compositional_lmi, "network").margin))
        return out, 0.0 if slack > 0.0 and holds_exactly(None) else slack
    G = report.lifted.G_sparse
    if G.shape[1] > DENSE_NETWORK_MAX:  # a proved upper bound on λmax of the sparse Con_1a matrix (sparse_lmi)
        from ..conditions.sparse_lmi import block_norm_bound, lambda_max_upper, network_matrix_sparse

        if block_norm_bound(G, out, report.mu)[0] <= 0.0:  # no factorisation of S needed (derivations §5c)
            return out, 0.0
        return out, max(0.0, lambda_max_upper(network_matrix_sparse(G, out, report.mu))[0])
    S = network_lmi_matrix(report.lifted.G_aux, out, report.mu)
    slack = max(0.0, float(np.linalg.eigvalsh(S)[-1])) if S.size else 0.0
    return out, slack


def network_constants(report: CheckReport) -> NetworkConstants:
    """Constants of ``overall-error`` from a passing :class:`CheckReport` (convention 7).

    Uses :func:`effective_certificates`, so margins that ``check`` accepts within
    its tolerance are absorbed rigorously (nothing changes when every margin is >= 0).
    μ̄ is capped at the largest value ``Con111`` admits for the effective κ̂_i
    (a smaller μ̄ is always admissible).
    """
    subs = report.subsystems
    mu = report.mu
    certs, slack = effective_certificates(report)
    lmins = [float(np.linalg.eigvalsh(c.Mtilde)[0]) for c in certs]
    alpha = float(min(m * lm for m, lm in zip(mu, lmins)))
    beta = np.array([s.beta for s in subs])
    q = np.array([s.q_state for s in subs])
    base_kappa = float(min(1.0 - c.kappa_hat for c in certs))
    psi_local = float(sum(m * _psi_coefficient(s) * s.q_effective ** 2 for m, s in zip(mu, subs)))  # q + ‖E_d‖γ (§14)
    if np.any(beta > 0):
        admissible = float(min(m * (1.0 - c.kappa_hat) * lm for m, c, lm in zip(mu, certs, lmins)))
        spec_mu_bar = report.spec.mu_bar
        if spec_mu_bar is None:  # Con111 needs mu_bar when β > 0: require_certified refuses this
            raise InternalError("internal inputs with β > 0 but no mu_bar passed the certification check")
        mu_bar = min(spec_mu_bar, admissible)
        kappa = (1.0 - mu_bar) * base_kappa
        psi_beta = _psi_beta(report, certs, beta, mu_bar)
    else:
        kappa = base_kappa
        psi_beta = 0.0
    kappa -= slack / alpha
    if not kappa > 0.0:
        raise CertificateError(f"no guarantee: the compositional LMI holds only within the tolerance (λmax = {slack:.3g}), "
                               "which leaves no decay rate κ > 0. Tighten the certificates (e.g. `cfabs certify --all`)")
    return NetworkConstants(alpha=alpha, kappa=kappa, psi_local=psi_local, psi_beta=psi_beta, q=q, beta=beta)


def _psi_beta(report: CheckReport, certs: list[Certificate], beta: np.ndarray, mu_bar: float) -> float:
    """ψ_β = ‖β‖² σ²/μ̄² + Σ μ_i λmax(X11_i)⁺ β_i² with σ >= ‖G_aᵀ X11 + X12ᵀ‖₂ (derivations §3).

    σ is the dense SVD's value up to DENSE_BOUND_MAX entries of C, else a proved upper bound
    (:func:`cfabs.conditions.sparse_lmi.norm_upper`): an upper bound keeps ψ_β, hence the bound, sound.
    """
    mu = np.asarray(report.mu, dtype=float)
    blocks = [x_blocks(c) for c in certs]
    X11 = block_diag_csr([b[0] for b in blocks], [b[0].shape[0] for b in blocks], [b[0].shape[1] for b in blocks], mu)
    X12 = block_diag_csr([b[1] for b in blocks], [b[1].shape[0] for b in blocks], [b[1].shape[1] for b in blocks], mu)
    G = report.lifted.G_sparse
    C = (G.T @ X11 + X12.T).tocsr()  # C = G_aᵀ X11 + X12ᵀ
    if C.shape[0] * C.shape[1] <= DENSE_BOUND_MAX:
        sigma = float(np.linalg.norm(C.toarray(), 2)) if C.shape[0] * C.shape[1] else 0.0
    else:
        from ..conditions.sparse_lmi import norm_upper

        sigma = norm_upper(C)[0]
    lam = block_lambda_max([b[0] for b in blocks])
    local = float(np.sum(mu * np.maximum(0.0, lam) * beta ** 2))
    return float(beta @ beta) * sigma ** 2 / mu_bar ** 2 + local


def theorem_bound(V0: float, alpha_eps: float, psi: float, kappa: float, horizon: int) -> tuple[float, int]:
    """Right-hand side of ``Eq_25`` (unclamped) and the branch that applies (1 or 2).

    Branch 1 (α(ε) ≥ ψ/κ̂): 1 − (1 − V0/α(ε)) (1 − ψ/α(ε))^T;
    branch 2 (α(ε) < ψ/κ̂): (V0/α(ε)) (1 − κ̂)^T + ψ/(κ̂ α(ε)) (1 − (1 − κ̂)^T).
    """
    if alpha_eps >= psi / kappa:
        return 1.0 - (1.0 - V0 / alpha_eps) * (1.0 - psi / alpha_eps) ** horizon, 1
    decay = (1.0 - kappa) ** horizon
    return (V0 / alpha_eps) * decay + psi / (kappa * alpha_eps) * (1.0 - decay), 2


def initial_value(report: CheckReport, x0: np.ndarray) -> tuple[float, list[int], float]:
    """V(a, â) with â = Π_x(a), the abstract initial cell of each subsystem, and ‖a − â‖ (Euclidean, stacked).

    Raises
    ------
    SpecError
        When the initial state lies outside the state set.
    """
    spec = report.spec
    offs = report.lifted.state_offsets
    V0 = e2 = 0.0
    cells = []
    for i, (s, m) in enumerate(zip(report.subsystems, report.mu)):
        a = x0[offs[i]:offs[i + 1]]
        grid = s.aux.state_grid
        idx = int(grid.index_of(a)[0])
        if idx < 0:
            raise SpecError([spec.issue(("initial_state",),
                                        f"initial state {a.tolist()} of {s.aux.name!r} lies outside its state set "
                                        f"{s.aux.state_set.tolist()}; the guarantee needs a ∈ X")], _src(spec))
        a_hat = grid.quantize(a)[0]
        e = a - a_hat
        V0 += float(m * e @ certificate_of(s.aux).Mtilde @ e)
        e2 += float(e @ e)
        cells.append(idx)
    return V0, cells, math.sqrt(e2)


def _src(spec: Spec) -> str | None:
    return str(spec.source) if spec.source is not None else None


def require_certified(report: CheckReport) -> None:
    """Raise :class:`CertificateError` naming every failing or missing condition."""
    if report.passed:
        return
    missing = [s.aux.name for s in report.subsystems if s.local_lmi is None and not s.problem]
    lines = [f"{describe_members(missing)}: no certificate"] if missing else []
    for s in report.subsystems:
        if s.local_lmi is None and s.problem:
            lines.append(f"{s.aux.name}: {s.problem}")
        elif s.local_lmi is not None and not s.local_lmi.holds:
            lines.append(f"{s.aux.name}: local LMI {s.local_lmi.status} (margin {s.local_lmi.margin:.3g})")
    comp = report.compositional_lmi
    if comp is not None and not comp.holds:
        lines.append(f"network: compositional LMI eq. (4.8) {comp.status} (margin {comp.margin:.3g})")
    if not report.mu_bar.holds:
        lines.append(f"network: mu_bar (eq. (4.6)) {report.mu_bar.status}"
                     + (f" (largest admissible {report.mu_bar.required:.3g})" if report.mu_bar.required is not None else ""))
    shown = lines[:10] + ([f"... and {len(lines) - 10} more"] if len(lines) > 10 else [])
    raise CertificateError("no guarantee: some condition of the method does not hold:\n  "
                           + "\n  ".join(shown) + "\nrun `cfabs certify` to find valid certificates")
