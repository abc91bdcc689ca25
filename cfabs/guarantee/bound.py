"""The guaranteed probabilistic error (``Thm_1a``, ``Eq_25``), honestly stated: :func:`bound`.

The *combined bound* is the theorem's bound (network constants and both branches: ``constants``) plus the
exit mass (the worst-case probability that some abstract subsystem reaches the sink: ``exit_mass``) and the
stored MDPs' per-row errors. Derivations: ``docs/derivations.md`` §2–4 and §10.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..conditions.check import CheckReport, check
from ..conditions.diagnose import bound_terms, vacuity_advice
from ..conditions.lmi import DEFAULT_TOL
from ..errors import SpecError
from ..network.grid import Quantization
from ..spec import Spec
from ..store.policies import PolicySet
from .closed_loop import ClosedLoopExit
from .constants import (
    NetworkConstants,
    initial_value,
    network_constants,
    require_certified,
    theorem_bound,
)
from .envelope import Envelope, network_eps_star, subsystem_envelopes
from .exit_mass import ON_THE_FLY_LIMIT, ExitMass, _closed_loop, exit_mass, open_exit_mdps


@dataclass(frozen=True)
class BoundReport:
    """Everything ``cfabs bound`` reports."""

    spec: Spec
    M: int
    epsilon: float
    horizon: int
    quantization: Quantization
    constants: NetworkConstants
    V0: float
    alpha_eps: float
    raw_bound: float
    branch: int
    exit: ExitMass | None
    notes: list[str] = field(default_factory=list)
    closed_loop: ClosedLoopExit | None = None
    envelope: Envelope | None = None  # per-subsystem sure envelopes (derivations §18.3)
    eps_star: float | None = None  # ε* of §18.2: sure distance for every j, before the first exit
    eps_star_T: float | None = None  # the same over j ≤ T_d
    e0: float = 0.0  # ‖a − Π_x(a)‖, the initial error (ε*_T is at least this)

    @property
    def sure_radius(self) -> float | None:
        """The smallest proved sure bound on sup_{j ≤ T_d} ‖x(jM) − x̂(jM)‖ before the first exit (§18)."""
        cands = [v for v in (self.eps_star_T, None if self.envelope is None else self.envelope.network_radius)
                 if v is not None and math.isfinite(v)]
        return min(cands) if cands else None

    @property
    def envelope_applies(self) -> bool:
        """ε exceeds the sure radius: the distance event cannot happen before the first exit (Theorem 18a)."""
        return self.sure_radius is not None and self.epsilon > self.sure_radius

    @property
    def envelope_bound(self) -> float | None:
        """Exit mass + MDP row error when the envelope applies (§18.2; no distance term), else None."""
        if not self.envelope_applies or self.exit is None:
            return None
        return min(1.0, self.exit.total + self.horizon * self.exit.truncation_total)

    @property
    def envelope_closed_loop(self) -> float | None:
        """The same with the closed-loop exit mass."""
        if not self.envelope_applies or self.exit is None or self.closed_loop is None:
            return None
        return min(1.0, self.closed_loop.total + self.horizon * self.exit.truncation_total)

    @property
    def bound(self) -> float:
        """The theorem's bound clamped to [0, 1]."""
        return min(1.0, max(0.0, self.raw_bound))

    @property
    def probability(self) -> float:
        """Closeness probability 1 − bound (ignoring the exit mass)."""
        return 1.0 - self.bound

    @property
    def combined_bound(self) -> float | None:
        """Theorem bound + exit mass + truncation terms, clamped to 1 (None without MDPs)."""
        if self.exit is None:
            return None
        return min(1.0, self.bound + self.exit.total + self.horizon * self.exit.truncation_total)

    @property
    def closed_loop_combined(self) -> float | None:
        """Theorem bound + closed-loop exit mass + truncation terms, clamped to 1 (None without policies/input)."""
        if self.exit is None or self.closed_loop is None:
            return None
        return min(1.0, self.bound + self.closed_loop.total + self.horizon * self.exit.truncation_total)

    @property
    def headline(self) -> float:
        """The tightest bound that covers the sink: closed loop where policies are given, else open loop, each the
        smaller of the eq. (3.4) route and the envelope route (§18); without MDPs the theorem's bound."""
        return self._best()[0]

    @property
    def route(self) -> str:
        """Which proof gave :attr:`headline`: ``"envelope"`` (§18, exit mass and row error only) or ``"eq. (3.4)"``."""
        return self._best()[1]

    def _best(self) -> tuple[float, str]:
        for eq25, env in ((self.closed_loop_combined, self.envelope_closed_loop), (self.combined_bound, self.envelope_bound)):
            if eq25 is not None:
                return (env, "envelope") if env is not None and env < eq25 else (eq25, "eq. (3.4)")
        return self.bound, "eq. (3.4)"

    @property
    def vacuous(self) -> bool:
        return self.headline >= 1.0

    def to_dict(self) -> dict[str, Any]:
        c = self.constants
        return {
            "spec": str(self.spec.source) if self.spec.source is not None else self.spec.name,
            "name": self.spec.name,
            "bound": self.bound,
            "raw_bound": self.raw_bound,
            "probability": self.probability,
            "combined_bound": self.combined_bound,
            "combined_probability": None if self.combined_bound is None else 1.0 - self.combined_bound,
            "exit_mass": None if self.exit is None else self.exit.total,
            "exit_mass_per_subsystem": None if self.exit is None else self.exit.per_subsystem,
            "exit_mass_source": None if self.exit is None else self.exit.source,
            "truncation": None if self.exit is None else self.exit.truncation_total,
            "closed_loop_exit_mass": None if self.closed_loop is None else self.closed_loop.total,
            "closed_loop": None if self.closed_loop is None else self.closed_loop.to_dict(),
            "closed_loop_combined_bound": self.closed_loop_combined,
            "closed_loop_combined_probability": (None if self.closed_loop_combined is None
                                                 else 1.0 - self.closed_loop_combined),
            "psi": c.psi,
            "psi_local": c.psi_local,
            "psi_beta": c.psi_beta,
            "kappa": c.kappa,
            "alpha": c.alpha,
            "alpha_eps": self.alpha_eps,
            "V0": self.V0,
            "branch": self.branch,
            "epsilon": self.epsilon,
            "horizon": self.horizon,
            "M": self.M,
            "quantization": self.quantization,
            "vacuous": self.vacuous,
            "guarantee_bound": self.headline,
            "guarantee_probability": 1.0 - self.headline,
            "route": self.route,
            "eps_star": self.eps_star,
            "eps_star_T": self.eps_star_T,
            "sure_radius": self.sure_radius,
            "envelope_applies": self.envelope_applies,
            "envelope_bound": self.envelope_bound,
            "envelope_closed_loop_bound": self.envelope_closed_loop,
            "envelope": None if self.envelope is None else self.envelope.to_dict(),
            "notes": list(self.notes),
        }




def bound(spec: Spec, eps: float | None = None, horizon: int | None = None, *,
          quantization: Quantization = "radius", mdps: str | Path | Mapping[str, Any] | None = None,
          on_the_fly_limit: int = ON_THE_FLY_LIMIT, tol: float = DEFAULT_TOL,
          report: CheckReport | None = None,
          progress: Callable[[str, int, int], None] | None = None,
          policies: str | Path | PolicySet | None = None, input: Any = None,
          adversary: str = "safe", envelope: bool = True, max_memory: int | None = None) -> BoundReport:
    """The ``Thm_1a`` bound for ``spec`` and, where MDPs are available, the combined bound.

    Parameters
    ----------
    spec : Spec
    eps : float, optional
        ε (default: the spec's ``epsilon``).
    horizon : int, optional
        T_d in M-steps (default: the spec's ``horizon``).
    quantization : {"radius", "diameter"}
        The quantization error convention (convention 4).
    mdps : path or mapping, optional
        MDPs for the exit mass (see :func:`exit_mass`).
    policies : path or PolicySet, optional
        Policies of ``cfabs synthesize``: also the closed-loop exit mass and its combined bound
        (:func:`cfabs.guarantee.closed_loop.closed_loop_exit_mass`, ``docs/derivations.md`` §16).
    input : number or array, optional
        A fixed ν̂ instead of policies (a representative input of every subsystem).
    adversary : {"safe", "full"}
        Internal inputs of the closed-loop adversary: produced by neighbours inside their assumed sets, or all of W̃.
    progress : callable, optional
        ``progress(message, done, total)``: the stage (``message``) and ``done`` of its ``total`` steps
        (subsystems of the exit masses, :func:`exit_mass`; ``total`` 0 for a stage without counted steps).
    max_memory : int, optional
        Bytes the exit-mass DPs may allocate (the lattice DP's memory plan; None: half the available memory);
        a programme whose smallest piece does not fit is refused before any work.
    envelope : bool
        Also the sure distances and the envelope route (docs/derivations.md §18; :func:`with_envelope`). The
        certificate search turns it off for its many candidates and adds it to the result.

    Raises
    ------
    CertificateError
        When some condition of ``cfabs check`` fails or a certificate is missing.
    """
    eps = spec.epsilon if eps is None else float(eps)
    T = spec.horizon if horizon is None else int(horizon)
    if not (eps > 0 and math.isfinite(eps)):
        raise SpecError(f"epsilon must be positive and finite, found {eps}")
    if T < 1:
        raise SpecError(f"horizon must be >= 1, found {T}")
    rep = report if report is not None else check(spec, tol=tol, quantization=quantization)
    require_certified(rep)
    const = network_constants(rep)
    V0, cells, e0 = initial_value(rep, spec.initial_state)
    alpha_eps = const.alpha * eps ** 2
    raw, branch = theorem_bound(V0, alpha_eps, const.psi, const.kappa, T)
    notes = [single_system_statement(rep, eps, T)] if is_single_system(rep) else []
    if progress is not None and mdps is not None:
        progress("opening the MDPs", 0, 0)
    opened = open_exit_mdps(rep, mdps, on_the_fly_limit)
    ex = None if opened is None else exit_mass(rep, cells, T, progress=progress, opened=opened, max_memory=max_memory)
    closed = _closed_loop(rep, cells, T, mdps, opened, policies, input, adversary, max_memory, progress)
    if ex is None:
        biggest = max(s.aux.mdp_entries() for s in rep.subsystems)
        notes.append(f"exit mass not accounted for: no --mdps given and the largest MDP has {biggest:,} entries "
                     f"(> {on_the_fly_limit:,} built in memory); the theorem's bound assumes the abstract states never "
                     "leave the state grid")
    report_ = BoundReport(spec=spec, M=rep.lifted.M, epsilon=eps, horizon=T, quantization=quantization, constants=const, V0=V0,
                          alpha_eps=alpha_eps, raw_bound=raw, branch=branch, exit=ex, notes=notes,
                          closed_loop=closed, e0=e0)
    if envelope:
        if progress is not None:
            progress("sure error envelopes", 0, 0)
        report_ = with_envelope(report_, rep)
    if report_.envelope_applies and ex is None:
        notes.append(f"ε = {eps:g} exceeds the sure distance {report_.sure_radius:.4g} (derivations §18): no distance "
                     "event before the first exit; give --mdps for the exit mass, which is then the whole guarantee")
    if report_.vacuous:
        notes.append(_why_vacuous(report_, rep))
    return report_


def with_envelope(b: BoundReport, rep: CheckReport) -> BoundReport:
    """``b`` with the per-subsystem envelopes and ε*, ε*_T of docs/derivations.md §18 (``rep``: its check)."""
    env = subsystem_envelopes(rep.lifted, b.horizon)
    c = b.constants
    star, star_T = network_eps_star(b.V0, c.psi, c.kappa, c.alpha, b.e0, b.horizon)
    return dataclasses.replace(b, envelope=env, eps_star=star, eps_star_T=star_T)


def is_single_system(rep: CheckReport) -> bool:
    """One subsystem without internal inputs: the network theorem reduces to the local LMI (derivations §13)."""
    return rep.lifted.N == 1 and rep.lifted.subsystems[0].p == 0


def single_system_statement(rep: CheckReport, eps: float, T: int) -> str:
    """What the bound guarantees for one system alone (``Thm_1a`` with N = 1, p = 0; derivations §13)."""
    a = rep.lifted.subsystems[0]
    M = rep.lifted.M
    return (f"single system ({a.name}, no internal inputs): V(x, x̂) = (x − x̂)ᵀM̃(x − x̂) is a simulation function by the "
            "local LMI alone (eq. (5.8)/eq. (5.7) with the w-blocks absent; eq. (4.8) has no X11-terms and holds with "
            "X22 ⪯ 0; no internal grid, so β = 0 and neither μ̄ nor eq. (4.6) enters): "
            f"P(sup_{{j ≤ {T}}} ‖x(jM) − x̂(jM)‖ ≥ {eps:g} | x(0) = a, x̂(0) = Π(a)) ≤ the bound (M = {M})")


def _why_vacuous(b: BoundReport, rep: CheckReport) -> str:
    if b.exit is not None and b.exit.total >= 0.5:
        worst = max(b.exit.per_subsystem, key=b.exit.per_subsystem.__getitem__)
        s = next(s for s in rep.subsystems if s.aux.name == worst)
        std = float(np.sqrt(np.max(np.diag(s.aux.noise_cov))))
        width = float(np.min(s.aux.state_set[:, 1] - s.aux.state_set[:, 0]))
        head = (f"vacuous: the abstract subsystem {worst!r} leaves its state set with probability "
                f"{b.exit.per_subsystem[worst]:.3g} within {b.horizon} steps in the worst case over its inputs")
        if std >= 0.25 * width:
            return (head + f" (its aggregated noise has standard deviation {std:.3g} against a state set of width "
                    f"{width:.3g}); enlarge the state sets or reduce the noise")
        return (head + " (some external or internal inputs drive it to the boundary of its state set); enlarge the "
                "state sets, restrict the input sets, or shrink the internal-input sets")
    c = b.constants
    terms = bound_terms(b.V0, b.alpha_eps, c.psi_local, c.psi_beta, c.kappa, b.horizon, b.branch)
    return vacuity_advice(terms, b.alpha_eps, str(b.spec.source) if b.spec.source is not None else "SPEC")
