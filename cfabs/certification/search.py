"""Find certificates that satisfy every condition and make the error bound small.

For fixed scalars (a common κ̂, π_i per class, μ̄ = θ(1 − κ̂)) and gains K_i, the local LMIs
(``Eq_888a``/``Eq_88a``), ``Con_1a`` and the epigraphs of λmax(M̃_i), σmax(C)² and λmax(X̄_i^{11})
form an SDP (:mod:`cfabs.certification.sdp`; assembled once and handed to Clarabel directly on networks of
at most DIRECT_MAX_STATES states, :mod:`cfabs.certification.direct`, else cvxpy + Clarabel) whose objective is
the branch-2 form of ``Eq_25``; outside, a coordinate search over the scalars, the gains (0, LQR, an SDP variable or a
pattern search, :mod:`cfabs.certification.gain`) and the scale, then κ̂ moved to the branch-1 edge of
``Eq_25``. Large networks use the decomposed method (:mod:`cfabs.certification.decomposed`). Every
candidate is re-checked by :func:`cfabs.conditions.check.check` and its bound recomputed; the best *verified*
bound wins, rounded so that it holds exactly (:mod:`cfabs.certification.rounding`).
Derivations: ``docs/derivations.md`` §5, §5b, §5d, §6a.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.linalg

from ..conditions.check import CheckReport, check
from ..conditions.lmi import DEFAULT_TOL, psi_factor
from ..errors import CertificateError, InternalError, SpecError, UsageError
from ..guarantee.bound import BoundReport, bound, with_envelope
from ..guarantee.constants import theorem_bound
from ..network.lift import AuxSubsystem, LiftedNetwork, lift
from ..spec import Certificate, InputPoints, Network, Spec
from .decomposed import decomposed_search
from .direct import DIRECT_MAX_STATES, DirectProblem
from .gain import pattern_search
from .rounding import exact_summary, rounded_exact
from .sdp import _Class, _classes, _effective_A, _is_normal, _Problem, gain_is_free, radius_classes

Status = Literal["certified", "infeasible", "inconclusive"]
Method = Literal["joint", "decomposed", "auto"]

#: auto: the joint SDP when its Con_1a has at most this many states and classes (its coordinate search
#: over π_i grows with the classes), or when it reduces to eigenvalues
JOINT_MAX_STATES = 40
JOINT_MAX_CLASSES = 6
#: auto: when the decomposed method finds nothing at some M, the joint SDP is tried on networks of at most this
#: many states and classes (where one SDP solve takes tens of milliseconds)
JOINT_FALLBACK_MAX_STATES = 40
JOINT_FALLBACK_MAX_CLASSES = 16
#: the fallback's budget: at most this many SDP solves per M (deterministic, unlike a time limit). The search stops
#: there with its best verified result: certificates found early hold, later solves only tighten the bound. A
#: 7-subsystem network (10 states, 7 classes; bench/specs/certify-seven.yaml) on the shared 2-core development
#: machine, load 5-6: certified after the first solve; 1500 solves take 15 s CPU (24 s wall) and reach 0.162, the
#: full joint search 2095 solves, 20 s CPU and 0.143 (issue 25; before it, with cvxpy rebuilding every SDP,
#: 1500 solves took 110 s and reached 0.167, the joint search 3304 solves and 0.144)
JOINT_FALLBACK_SOLVES = 1500

KAPPA_GRID = (0.999, 0.995, 0.99, 0.97, 0.9, 0.8, 0.6)
PI_GRID = (0.01, 0.1, 0.5, 1.0, 2.0, 4.0)
THETA_GRID = (0.1, 0.5, 0.9)
#: the inner coordinate search (:meth:`_Search.inner`): its first GLOBAL_ROUNDS rounds try, per π_i, PI_GRID and
#: the current value times PI_STEPS (per θ: THETA_GRID and the current value times THETA_STEPS); later rounds,
#: which start where the first one moved every coordinate, only the current value times PI_STEPS_LATER
#: (THETA_STEPS): 4 instead of about 12 SDP solves per π_i. Issue 25, bench/bench_certify_small.py, against
#: GLOBAL_ROUNDS = 3 (every round wide, as before): the 7-subsystem network 3304 -> 2095 solves, bound
#: 0.143822 -> 0.143476; the 2-D integrator chain (861 -> 765) and the six rooms (1970 -> 1336) end at the
#: same bounds
GLOBAL_ROUNDS = 1
#: ... except with at most this many coordinates, where every round stays wide (cheap, and the local rounds can
#: end elsewhere: case study 1, 4 π_i and θ, 0.00717 wide against 0.00720 local)
WIDE_MAX_COORDS = 5
PI_STEPS = (0.5, 0.8, 0.95, 1.05, 1.25, 2.0)
PI_STEPS_LATER = (0.8, 0.95, 1.05, 1.25)
THETA_STEPS = (0.8, 0.9, 1.1, 1.25)
#: the branch-1 edge of Eq_25 is approached up to this factor (κ = ψ/α(ε) · EDGE_SLACK²), so that rounding
#: κ̂ up to 6 digits keeps branch 1
EDGE_SLACK = 1.0005


@dataclass
class CertifyResult:
    """Outcome of :func:`certify`."""

    status: Status
    M: int | None
    certificates: dict[str, Certificate] = field(default_factory=dict)
    mu_bar: float | None = None
    bound: BoundReport | None = None
    check: CheckReport | None = None
    scalars: dict[str, Any] = field(default_factory=dict)
    messages: list[str] = field(default_factory=list)
    solves: int = 0

    def to_dict(self) -> dict[str, Any]:
        b = self.bound
        out = {"status": self.status, "M": self.M, "mu_bar": self.mu_bar, "scalars": self.scalars,
               "messages": self.messages, "solves": self.solves,
               "bound": None if b is None else b.bound, "probability": None if b is None else b.probability,
               "epsilon": None if b is None else b.epsilon, "horizon": None if b is None else b.horizon}
        if self.check is not None:
            out["margins"] = {
                "local": {s.aux.name: s.local_lmi.margin for s in self.check.subsystems if s.local_lmi is not None},
                "compositional": None if self.check.compositional_lmi is None else self.check.compositional_lmi.margin,
            }
        return out


# ---------------------------------------------------------------------------
# gains


def lqr_gain(A: np.ndarray, B: np.ndarray) -> np.ndarray | None:
    """Discrete LQR gain K (u = K x) with Q = I, R = I; None when the Riccati equation has no solution."""
    if B.shape[1] == 0:
        return np.zeros((0, A.shape[0]))
    try:
        P = scipy.linalg.solve_discrete_are(A, B, np.eye(A.shape[0]), np.eye(B.shape[1]))
    except (np.linalg.LinAlgError, ValueError):
        return None
    return -np.linalg.solve(B.T @ P @ B + np.eye(B.shape[1]), B.T @ P @ A)


def stabilisability_problem(a: AuxSubsystem) -> str:
    """A message when (Ã_i, B_i) has an uncontrollable mode with |λ| >= 1 (PBH test), else ''."""
    A, B = _effective_A(a), a.B
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if abs(lam) >= 1.0 - 1e-12:
            rank = np.linalg.matrix_rank(np.hstack([A - lam * np.eye(n), B.astype(complex)]), tol=1e-9)
            if rank < n:
                what = "is not Schur" if B.shape[1] == 0 else "has an unstable mode the input cannot reach"
                return f"{a.name}: Ã = {np.round(A, 4).tolist() if n > 1 else round(float(A[0, 0]), 4)} {what} (|λ| = {abs(lam):.4g})"
    return ""


def lifted_diagonal_blocks(net: LiftedNetwork, a: AuxSubsystem, max_M: int) -> Iterator[tuple[int, np.ndarray]]:
    """(M, Ã_i at lifting M) for M = 2..max_M: the diagonal blocks (Φ^M)_ii of the one-step network matrix
    (Lemma 1, docs/method.md convention 2), from one running product Φ^M[:, cols_i] of subsystem i's columns
    (an n × n_i block per M, never Φ^M)."""
    lo = int(net.state_offsets[a.index])
    cols = net.Phi_net[:, lo:lo + a.n]
    Y = cols.toarray() if hasattr(cols, "toarray") else np.asarray(cols, dtype=float)
    for m in range(2, max_M + 1):
        Y = np.asarray(net.Phi_net @ Y)
        yield m, np.asarray(Y[lo:lo + a.n], dtype=float)


def _lifting_hint(net: LiftedNetwork, a: AuxSubsystem, M: int, spec: Spec) -> str:
    """Whether another M (1..max_M) makes (Ã_i, B_i) stabilisable: the coupling can damp a mode over M steps
    (Lemma 1), but not always — then say so instead of sending the user through every M."""
    if a.nonlinear is not None or spec.M == "auto":
        return ""
    A1 = np.asarray(spec.subsystems[a.index].A, dtype=float)  # M = 1 keeps A_i (convention 2)
    for m, A_m in itertools.chain([(1, A1)], lifted_diagonal_blocks(net, a, spec.model.max_M)):
        if m != M and not stabilisability_problem(dataclasses.replace(a, A=A_m)):
            return f"; M = {m} makes it stabilisable (the coupling damps the mode over {m} steps): set M: {m} or M: auto"
    return (f"; no M ≤ {spec.model.max_M} helps (the lifted Ã_i keeps |λ| ≥ 1 at every M, so M: auto would fail at "
            "each): give the subsystem an input that reaches this mode, or change its dynamics")


# ---------------------------------------------------------------------------
# the search


def _with_certificates(spec: Spec, net: LiftedNetwork, classes: list[_Class], certs: list[Certificate],
                       mu_bar: float | None, M: int) -> Spec:
    """A copy of ``spec`` with lifted M and the found certificates (μ_i = 1)."""
    subs = list(spec.subsystems)
    for c, cert in zip(classes, certs):
        for i in c.members:
            subs[i] = subs[i].model_copy(update={"certificate": cert})
    network = Network(mu=1.0, mu_bar=mu_bar)
    model = spec.model.model_copy(update={"M": M, "network": network})
    return Spec(model=model, subsystems=subs, origin=list(spec.origin), G=spec.G, initial_state=spec.initial_state,
                source=spec.source, text_hash=spec.text_hash, source_map=spec.source_map)


def certify_M(spec: Spec, M: int, eps: float, horizon: int, *, tol: float = DEFAULT_TOL, keep: bool = False,
              progress: Callable[[str], None] | None = None, rounds: int = 3,
              net: LiftedNetwork | None = None, max_solves: int | None = None) -> CertifyResult:
    """Certify ``spec`` lifted with a fixed M (see the module docstring for the method).

    With ``keep``, subsystems that already have a certificate keep it (it is a
    constant of the network LMI) and only the others are searched. ``net``: ``lift(spec, M=M)``, when
    the caller has it already. ``max_solves``: stop after this many SDP solves with the best verified
    result so far (a message says so).
    """
    budget = None if max_solves is None else _Budget(int(max_solves))
    try:
        return _certify_M(spec, M, eps, horizon, tol=tol, keep=keep, progress=progress, rounds=rounds, net=net,
                          budget=budget)
    except _Spent as spent:
        found = spent.best
        note = (f"M = {M}: the joint search stopped after its budget of {max_solves} SDP solves; "
                "`--method joint` searches further")
        if found is None:
            return CertifyResult("infeasible", M, messages=[note + " (no certificate found within it)"],
                                 solves=spent.solves)
        found.messages = [*found.messages, note + " and may find a tighter bound"]
        found.solves = spent.solves
        return found


class _Spent(Exception):
    """The budget of :func:`certify_M` ran out: the best verified result so far, and the solves made."""

    def __init__(self, best: CertifyResult | None, solves: int):
        super().__init__("budget spent")
        self.best, self.solves = best, solves


def _certify_M(spec: Spec, M: int, eps: float, horizon: int, *, tol: float, keep: bool,
               progress: Callable[[str], None] | None, rounds: int, net: LiftedNetwork | None,
               budget: _Budget | None) -> CertifyResult:
    net = lift(spec, M=M) if net is None else net
    q = [a.state_grid.error("radius") for a in net.subsystems]
    b = [a.internal_grid.error("radius") for a in net.subsystems]
    classes = _classes(net, q, b, keep=keep)
    fixed = {k: c.aux.certificate for k, c in enumerate(classes) if keep and c.aux.certificate is not None}
    free = [k for k in range(len(classes)) if k not in fixed]
    problems = [(classes[k].aux, m) for k in free if (m := stabilisability_problem(classes[k].aux))]
    if problems:
        return CertifyResult("infeasible", M, messages=[f"M = {M}: {m}{_lifting_hint(net, a, M, spec)}"
                                                        for a, m in problems])
    gain_sets = [[fixed[k].K if k in fixed and fixed[k].K is not None else np.zeros((c.aux.m, c.aux.n))
                  for k, c in enumerate(classes)]]
    # K ≠ 0 makes the concrete input K(x − x̂) + ν̂ continuous: only for box input sets, not finite ones
    finite_inputs = any(isinstance(spec.subsystems[c.members[0]].grid.input, InputPoints)
                        or spec.subsystems[c.members[0]].input_map is not None for c in classes)  # input_map: K = 0 too
    sdp_gain = [k not in fixed and c.aux.m > 0 and gain_is_free(c.aux.B) for k, c in enumerate(classes)]
    if any(c.aux.m for c in classes) and not finite_inputs:
        lqr = [gain_sets[0][k] if k in fixed else lqr_gain(_effective_A(c.aux), c.aux.B) for k, c in enumerate(classes)]
        if any(sdp_gain):  # the gain as an SDP variable where B_i is invertible, LQR elsewhere
            lqr = [None if f else (g if g is not None else gain_sets[0][k]) for k, (f, g) in enumerate(zip(sdp_gain, lqr))]
            gain_sets.append(lqr)
        elif all(g is not None for g in lqr):
            gain_sets.append(lqr)
    best: CertifyResult | None = None
    solves = 0
    saw_inaccurate = False
    searches: dict[float, _Search] = {}
    made: list[_Search] = []

    def run(t: float, gains: list[np.ndarray | None], label: str, warm: dict[str, Any] | None) -> float:
        nonlocal best, solves, saw_inaccurate
        search = searches[t] = _Search(spec, net, classes, gains, fixed, free, M, eps, horizon, tol, rounds, progress,
                                       label, budget)
        made.append(search)
        try:
            res = search.run() if warm is None else search.polish(warm)
        except _OutOfBudget:
            found = [sr.best_res for sr in made if sr.best_res is not None]
            raise _Spent(min(found, key=_raw_bound) if found else None, solves + search.solves) from None
        solves += search.solves
        saw_inaccurate |= search.saw_inaccurate
        if res is not None and (best is None or _raw_bound(res) < _raw_bound(best)):
            best = res
        return math.inf if res is None else _raw_bound(res)

    labels = ("zero", "sdp" if any(sdp_gain) else "lqr")
    known = {float(t): run(float(t), gains, label, None) for t, label, gains in zip((0, 1), labels, gain_sets)}
    if len(gain_sets) == 2 and not fixed and best is not None and not any(sdp_gain):  # K = t K_lqr
        warm = searches[min(known, key=lambda t: known[t])].best_state
        lqr = gain_sets[1]
        if any(g is None for g in lqr):
            raise InternalError("certify: the LQR gain set has a missing gain")
        t = pattern_search(lambda t: run(t, [t * g for g in lqr if g is not None], f"{t:g}·lqr", warm), known)
        if t not in (0.0, 1.0):  # the full scalar search at the best scale
            run(-t, [t * g for g in lqr if g is not None], f"{t:g}·lqr", None)
    if best is not None:  # the branch-1 edge and fine bisections, once, for the search that found the best result
        owner = next(sr for sr in made if sr.best_res is best)
        before = owner.solves
        try:
            owner.finish()
        except _OutOfBudget:
            result = owner.best_res if owner.best_res is not None and _raw_bound(owner.best_res) < _raw_bound(best) \
                else best
            raise _Spent(result, solves + owner.solves - before) from None
        solves += owner.solves - before
        best = owner.best_res if owner.best_res is not None and _raw_bound(owner.best_res) < _raw_bound(best) else best
        best.solves = solves
        return best
    status: Status = "inconclusive" if saw_inaccurate else "infeasible"
    msg = (f"M = {M}: the solver reported inaccurate results; no certificate passed the independent check"
           if saw_inaccurate else f"M = {M}: no certificate found (every SDP was infeasible or failed the independent check)")
    return CertifyResult(status, M, messages=[msg], solves=solves)


class _OutOfBudget(Exception):
    """Raised by :meth:`_Search.evaluate` when the joint fallback's SDP solves are spent."""


@dataclass
class _Budget:
    """SDP solves left to a search (None: unlimited)."""

    left: int

    def take(self) -> None:
        if self.left <= 0:
            raise _OutOfBudget
        self.left -= 1


def _raw_bound(res: CertifyResult) -> float:
    if res.bound is None:
        raise InternalError("certify: a search result without its bound")
    return res.bound.raw_bound


class _Search:
    """Coordinate search over (κ̂, π_i, θ = μ̄/(1 − κ̂)) for one choice of gains."""

    def __init__(self, spec: Spec, net: LiftedNetwork, classes: list[_Class], gains: list[np.ndarray | None],
                 fixed: dict[int, Certificate], free: list[int], M: int, eps: float, horizon: int, tol: float,
                 rounds: int, progress: Callable[[str], None] | None, label: str, budget: _Budget | None = None):
        self.budget = budget
        self.spec, self.net, self.classes, self.gains = spec, net, classes, gains
        self.fixed, self.free, self.M, self.eps, self.horizon = fixed, free, M, eps, horizon
        self.tol, self.rounds, self.progress, self.label = tol, rounds, progress, label
        small = sum(a.n for a in net.subsystems) <= DIRECT_MAX_STATES  # the same SDP, assembled once
        self.prob: DirectProblem | _Problem = (DirectProblem if small else _Problem)(net, classes, gains, horizon, fixed)
        b = [c.beta for c in classes]
        self.need_beta = any(x > 0 for x in b)
        self.beta2 = float(sum(a.internal_grid.error("radius") ** 2 for a in net.subsystems))
        self.nonlinear = [c.aux.nonlinear is not None for c in classes]
        self.norms = [0.0 if g is None else float(np.linalg.norm(_effective_A(c.aux) + c.aux.B @ g, 2))
                      for c, g in zip(classes, gains)]
        self.cache: dict[tuple[Any, ...], tuple[float, CertifyResult | None]] = {}
        self.best_val = math.inf
        self.best_res: CertifyResult | None = None
        self.best_res_state: dict[str, Any] = {}  # the scalars of best_res
        self.solves = 0
        self.saw_inaccurate = False
        self.best_state: dict[str, Any] = self.start(0.99, 0.5)

    def evaluate(self, st: dict[str, Any]) -> tuple[float, CertifyResult | None]:
        """Solve the SDP at scalars ``st``; verify independently; the verified bound (inf if none)."""
        prob, classes = self.prob, self.classes
        kh = st["kappa"]
        c = st.get("scale", 1.0)
        mu_bar = st["theta"] * (1.0 - kh) * c if self.need_beta else None  # Con111 with λmin(M̃) >= c
        if mu_bar is not None and mu_bar >= 1.0:
            return math.inf, None
        prob.scale.value = c
        kappa = (1.0 - mu_bar) * (1.0 - kh) if mu_bar is not None else (1.0 - kh)  # None iff not need_beta
        decay = (1.0 - kappa) ** self.horizon
        w_psi = (1.0 - decay) / kappa
        pw = [w_psi * psi_factor(st["pi"][k], self.nonlinear[k]) * c.q ** 2 * len(c.members)
              for k, c in enumerate(classes)]
        rw = [w_psi * c.beta ** 2 * len(c.members) for c in classes]
        bw = w_psi * self.beta2 / mu_bar ** 2 if mu_bar is not None else 0.0
        scale = max(pw + rw + [bw, decay * max(float(np.abs(c.ee).max()) for c in classes), 1e-300])
        prob.kappa_hat.value = kh
        for k in range(len(classes)):
            prob.one_plus_pi[k].value = 1.0 + st["pi"][k]
            prob.sqrt_pi[k].value = math.sqrt(st["pi"][k])
            prob.psi_weight[k].value = pw[k] / scale
            prob.r_weight[k].value = rw[k] / scale
        prob.w_v.value = decay / scale
        prob.beta_weight.value = bw / scale
        if self.budget is not None:
            self.budget.take()
        status = prob.solve()
        self.solves += 1
        if status in ("optimal_inaccurate", "infeasible_inaccurate", "unbounded_inaccurate"):
            self.saw_inaccurate = True
        if status != "optimal":
            return math.inf, None
        certs = prob.certificates()
        screen = not (self.need_beta and any(self.nonlinear))  # 1/τ rescaling breaks the s-based estimate
        predicted = self.predicted_bound(certs, st, mu_bar, kappa) if screen else -math.inf
        if predicted >= self.best_val:
            return predicted, None  # cannot beat the best verified certificate: not worth verifying
        candidate = _with_certificates(self.spec, self.net, classes, certs, mu_bar, self.M)
        owner = {i: certs[k] for k, c in enumerate(classes) for i in c.members}
        lifted = dataclasses.replace(self.net, spec=candidate, subsystems=[
            dataclasses.replace(a, certificate=owner[i]) for i, a in enumerate(self.net.subsystems)])
        rep = check(candidate, tol=self.tol, lifted=lifted)
        if not rep.passed:
            return math.inf, None
        try:
            br = bound(candidate, self.eps, self.horizon, report=rep, on_the_fly_limit=0, envelope=False)
        except (CertificateError, SpecError):
            return math.inf, None
        names = self.net.subsystems
        res = CertifyResult("certified", self.M, {names[i].name: cert for i, cert in owner.items()},
                            mu_bar=mu_bar, bound=br, check=rep,
                            scalars={"kappa_hat": kh, "pi": {c.aux.name: st["pi"][k] for k, c in enumerate(classes)
                                                             if k not in self.fixed},
                                     "mu_bar": mu_bar, "reduced_network_lmi": prob.reduced, "gains": self.label,
                                     "scale": st.get("scale", 1.0)})
        if br.raw_bound < self.best_val:
            self.best_val, self.best_res, self.best_res_state = br.raw_bound, res, dict(st)
        return br.raw_bound, res

    def predicted_bound(self, certs: list[Certificate], st: dict[str, Any], mu_bar: float | None, kappa: float) -> float:
        """Screening estimate of the bound from the SDP solution (the final answer is always verified)."""
        lam = [np.linalg.eigvalsh(c.Mtilde) for c in certs]
        alpha = min(float(v[0]) for v in lam)
        if alpha <= 0:
            return math.inf
        psi = 0.0
        V0 = 0.0
        for k, (c, v) in enumerate(zip(self.classes, lam)):
            coef = psi_factor(certs[k].pi, self.nonlinear[k])
            psi += coef * float(v[-1]) * c.q ** 2 * len(c.members)
            V0 += float(np.trace(certs[k].Mtilde @ c.ee))
            if self.need_beta and c.beta > 0:
                X11 = certs[k].X11
                if X11 is None:
                    raise InternalError("certify: an SDP certificate without X11")
                psi += max(0.0, float(np.linalg.eigvalsh(X11)[-1])) * c.beta ** 2 * len(c.members)
        if self.need_beta:
            if mu_bar is None:
                raise InternalError("certify: predicted_bound with β > 0 needs μ̄")
            s_val = self.prob.s.value if self.prob.s is not None else None
            if s_val is None:
                return math.inf
            # s bounds σmax(C)² of the *unscaled* SDP variables; scale like the certificates (1/τ = 1 here)
            psi += self.beta2 * float(s_val) / mu_bar ** 2
        return theorem_bound(V0, alpha * self.eps ** 2, psi, kappa, self.horizon)[0]

    def score(self, st: dict[str, Any]) -> tuple[float, CertifyResult | None]:
        key = (round(st["kappa"], 12), tuple(round(x, 12) for x in st["pi"]), round(st["theta"], 12),
               round(st.get("scale", 1.0), 12))
        if key not in self.cache:
            self.cache[key] = self.evaluate(st)
            if self.progress is not None:
                val = self.cache[key][0]
                self.progress(f"M = {self.M}, gains {self.label}, κ̂ = {st['kappa']:.4g}: "
                              f"bound {'infeasible' if math.isinf(val) else f'{val:.4g}'}")
        return self.cache[key]

    def start(self, kh: float, shrink: float) -> dict[str, Any]:
        """(1 + π)‖Ã + BK‖² < κ̂ is necessary when the coupling is weak: start well inside it."""
        pis = [float(np.clip(shrink * (kh / max(nrm, 1e-6) ** 2 - 1.0), 1e-3, 8.0)) for nrm in self.norms]
        return {"kappa": kh, "pi": pis, "theta": 0.5}

    def inner(self, kh: float, pis: list[float], theta: float) -> tuple[float, CertifyResult | None, dict[str, Any]]:
        """Coordinate search over the free π_i (and θ) for a fixed κ̂ (every round wide for at most
        WIDE_MAX_COORDS coordinates, else the first GLOBAL_ROUNDS)."""
        state: dict[str, Any] = {"kappa": kh, "pi": list(pis), "theta": theta}
        val, res = self.score(state)
        if math.isinf(val):  # infeasible start: shrink every π towards the feasible side
            for shrink in (0.5, 0.2, 0.05, 0.01):
                st: dict[str, Any] = {"kappa": kh, "pi": [max(1e-3, x * shrink) for x in pis], "theta": theta}
                val, res = self.score(st)
                if not math.isinf(val):
                    state = st
                    break
            else:
                return math.inf, None, state
        coords: list[int | None] = list(self.free) + ([None] if self.need_beta else [])
        wide_rounds = self.rounds if len(coords) <= WIDE_MAX_COORDS else GLOBAL_ROUNDS
        for rnd in range(self.rounds):
            improved = False
            for k in coords:
                cur = state["theta"] if k is None else state["pi"][k]
                wide = rnd < wide_rounds
                grid = (sorted(({*THETA_GRID} if wide else set()) | {min(0.99, cur * f) for f in THETA_STEPS})
                        if k is None else
                        sorted({*PI_GRID, *(cur * f for f in PI_STEPS)} if wide else
                               {cur * f for f in PI_STEPS_LATER}))
                for v in grid:
                    st = {"kappa": kh, "pi": list(state["pi"]), "theta": state["theta"]}
                    if k is None:
                        st["theta"] = v
                    else:
                        st["pi"][k] = v
                    sv, sr = self.score(st)
                    if sv < val * (1 - 1e-9):
                        val, res, state, improved = sv, sr, st, True
            if not improved:
                break
        return val, res, state

    def run(self) -> CertifyResult | None:
        """Outer search over κ̂ on a grid, then a refinement on the 1 − κ̂ scale.

        Moves use verified bounds or, where a candidate cannot beat the best
        verified one, its screening estimate; the answer is the best verified result.
        """
        cur_val, cur_state = math.inf, self.start(0.99, 0.5)
        tried: set[float] = set()
        for kh in KAPPA_GRID:
            st0 = (self.start(kh, 0.5) if math.isinf(cur_val)
                   else {"kappa": kh, "pi": cur_state["pi"], "theta": cur_state["theta"]})
            v, _, st = self.inner(kh, st0["pi"], st0["theta"])
            tried.add(round(kh, 12))
            if v < cur_val:
                cur_val, cur_state = v, st
        if self.best_res is None:
            return None
        for f in (0.7, 1.4, 0.85, 1.2):
            kh = 1.0 - (1.0 - cur_state["kappa"]) * f
            if not 0.0 < kh < 1.0 or round(kh, 12) in tried:
                continue
            v, _, st = self.inner(kh, cur_state["pi"], cur_state["theta"])
            tried.add(round(kh, 12))
            if v < cur_val:
                cur_val, cur_state = v, st
        self.best_state = self.refine(cur_state, cur_val)
        if self.need_beta:
            self.best_state = self.scale_search(self.best_state)
        return self.best_res

    def scale_search(self, state: dict[str, Any]) -> dict[str, Any]:
        """The overall scale c (M̃_i ⪰ c I, μ̄ = θ c (1 − κ̂)): ψ_β/α is not scale-invariant (docs §5)."""
        val = self.score(state)[0]
        for c in (2.0, 4.0, 8.0, 16.0, 32.0, 64.0):
            here = math.inf
            for th in sorted({state["theta"], 0.5 * state["theta"], min(0.99, 2.0 * state["theta"])}):
                st = dict(state, scale=c, theta=th)
                sv, _ = self.score(st)
                here = min(here, sv)
                if sv < val * (1 - 1e-9):
                    val, state = sv, st
            if here > val * (1 + 1e-9) and c > 2.0 * state.get("scale", 1.0):
                break
        return state

    def finish(self) -> None:
        """The last polish of the best result: :meth:`edge`, then finer bisections (8 steps) of each π_i, θ and
        1 − κ̂, and of π_i, θ once more."""
        self.edge()
        if self.best_res is None:
            return
        st = dict(self.best_res_state)
        st = self.refine(st, self.score(st)[0], steps=8, kappa=True)
        self.refine(st, self.score(st)[0], steps=8)

    def edge(self) -> None:
        """Branch 1 of ``Eq_25`` does not depend on κ as long as κ ≥ ψ/α(ε): move κ̂ of the best result up to
        that edge (a looser ``Eq_888a``/``Eq_88a``) and bisect each π_i (and θ) finely there (derivations §5d)."""
        res, state = self.best_res, self.best_res_state
        if res is None or res.bound is None or res.bound.branch != 1:
            return
        b = res.bound.constants.psi / res.bound.alpha_eps * EDGE_SLACK  # the κ to aim at
        mu = res.mu_bar or 0.0
        if res.bound.constants.kappa <= b * EDGE_SLACK:
            return
        # κ = (1 − μ̄)(1 − κ̂) with μ̄ = θ c (1 − κ̂) (β > 0), else κ = 1 − κ̂
        tc = mu / (1.0 - float(state["kappa"])) if mu > 0 else 0.0
        y = b if tc == 0.0 else (1.0 - math.sqrt(max(0.0, 1.0 - 4.0 * tc * b))) / (2.0 * tc)
        st = dict(state, kappa=1.0 - y)
        if not float(state["kappa"]) < st["kappa"] < 1.0:
            return
        val = self.score(st)[0]
        if not math.isinf(val):
            self.refine(st, val, steps=8)

    def refine(self, state: dict[str, Any], val: float, steps: int = 4, kappa: bool = False) -> dict[str, Any]:
        """Bisection of each π_i (and θ; with ``kappa``, then 1 − κ̂) between its best value and the neighbours
        ×0.95, ×1.05 that lost."""
        coords: list[int | str | None] = [*self.free, *([None] if self.need_beta else []), *(["kappa"] if kappa else [])]
        for k in coords:
            for out in (1.05, 0.95):
                cur = (state["theta"] if k is None else 1.0 - state["kappa"] if k == "kappa"
                       else state["pi"][k])
                lo, hi = 1.0, out
                for _ in range(steps):
                    mid = 0.5 * (lo + hi)
                    st = dict(state, pi=list(state["pi"]))  # keeps the scale, if any
                    if k is None:
                        st["theta"] = min(0.99, cur * mid)
                    elif isinstance(k, str):  # the only string coordinate is "kappa"
                        st["kappa"] = 1.0 - cur * mid
                    else:
                        st["pi"][k] = cur * mid
                    sv, _ = self.score(st)
                    if sv < val * (1 - 1e-9):
                        val, state, lo = sv, st, mid
                    else:
                        hi = mid
        return state

    def polish(self, state: dict[str, Any]) -> CertifyResult | None:
        """Short search warm-started from ``state``: κ̂ of ``state`` and two neighbours on the 1 − κ̂ scale."""
        for f in (1.0, 0.8, 1.25):
            kh = 1.0 - (1.0 - state["kappa"]) * f
            if 0.0 < kh < 1.0:
                self.inner(kh, state["pi"], state["theta"])
        return self.best_res


def certify(spec: Spec, eps: float | None = None, horizon: int | None = None, *, tol: float = DEFAULT_TOL,
            reoptimise_all: bool = False, progress: Callable[[str], None] | None = None,
            method: Method = "auto", scheduler: str | None = None) -> CertifyResult:
    """Find certificates for ``spec`` (``M: auto`` tries M = 1..max_M and keeps the smallest that works).

    Subsystems that already have a certificate keep it unless ``reoptimise_all``;
    when every subsystem has one, the spec is only verified. ``method``: ``joint`` (one SDP with
    ``Con_1a``, tightest), ``decomposed`` (local SDPs tied by a norm condition, :mod:`cfabs.certification.decomposed`;
    on ``scheduler``, a dask.distributed address, when given) or ``auto`` (:func:`choose_method`).

    ``auto`` falls back to the joint SDP at an M where the decomposed method finds nothing, on networks of
    at most ``JOINT_FALLBACK_MAX_STATES`` (40) states and ``JOINT_FALLBACK_MAX_CLASSES`` (16) classes, within a
    budget of ``JOINT_FALLBACK_SOLVES`` (1500) SDP solves per M: it returns the best verified result found by
    then, and its messages say when the budget stopped the search (``--method joint`` has no budget).

    Returns
    -------
    CertifyResult
        ``certified`` only when the solver was optimal *and* the independent check passes.
    """
    eps = spec.epsilon if eps is None else float(eps)
    T = spec.horizon if horizon is None else int(horizon)
    if spec.M == "auto":
        Ms = list(range(1, spec.model.max_M + 1))
        if any(s.nonlinear is not None for s in spec.subsystems):
            Ms = [1]
    else:
        Ms = [int(spec.M)]
    messages: list[str] = []
    last: CertifyResult | None = None
    total = 0
    keep = not reoptimise_all
    if keep and spec.M != "auto" and all(s.certificate is not None for s in spec.subsystems):
        return _verify_only(spec, eps, T, tol)
    if keep and any(s.certificate is not None for s in spec.subsystems) and spec.mu is not None \
            and not np.allclose(spec.mu, 1.0):
        raise CertificateError("keeping the given certificates needs network.mu = 1 (certify absorbs the weights "
                               "into the certificates); pass --all to re-optimise every certificate")
    kept = keep and any(s.certificate is not None for s in spec.subsystems)
    for M in Ms:
        net = lift(spec, M=M)  # once per M: lifting a large network with exact internal grids takes seconds
        classes = radius_classes(net) if method != "joint" and not kept else None  # once: seconds at N = 10⁵
        if choose_method(spec, M, method, keep, net=net, classes=classes) == "decomposed":
            res = certify_decomposed_M(spec, M, eps, T, tol=tol, scheduler=scheduler, progress=progress, net=net,
                                       classes=classes)
            if res.status != "certified" and method == "auto" and joint_fallback(net, classes):
                if progress is not None:
                    progress(f"M = {M}: decomposed found nothing; the joint SDP (at most {JOINT_FALLBACK_SOLVES} solves)")
                total += res.solves
                messages += res.messages
                res = certify_M(spec, M, eps, T, tol=tol, keep=False, progress=progress, net=net,
                                max_solves=JOINT_FALLBACK_SOLVES)
                res.messages.insert(0, f"M = {M}: the decomposed method found nothing; --method auto fell back to "
                                       f"the joint SDP (a network of at most {JOINT_FALLBACK_MAX_STATES} states and "
                                       f"{JOINT_FALLBACK_MAX_CLASSES} classes, at most {JOINT_FALLBACK_SOLVES} solves)")
        else:
            res = certify_M(spec, M, eps, T, tol=tol, keep=keep and M == spec.M, progress=progress, net=net)
        total += res.solves
        if res.status == "certified":  # what is written: short decimals that hold exactly
            if progress is not None:
                progress("rounding the certificates and verifying them exactly, then the bound")
            res = rounded_exact(res, spec, eps, T, tol)
        if res.status == "certified":
            res.messages = messages + res.messages
            res.solves = total
            if res.bound is not None and res.check is not None and res.bound.envelope is None:
                res.bound = with_envelope(res.bound, res.check)  # the search skipped it for its candidates
            return res
        messages += res.messages
        last = res
    assert last is not None
    status: Status = "inconclusive" if any(r == "inconclusive" for r in [last.status]) else "infeasible"
    if spec.M == "auto":
        messages.append(f"no M in 1..{Ms[-1]} could be certified")
    return CertifyResult(status, last.M, messages=messages, solves=total)


def joint_fallback(net: LiftedNetwork, classes: list[_Class] | None) -> bool:
    """Whether ``auto`` tries the joint SDP after the decomposed method found nothing: networks of at most
    JOINT_FALLBACK_MAX_STATES states and JOINT_FALLBACK_MAX_CLASSES classes (within JOINT_FALLBACK_SOLVES solves)."""
    n_classes = len(classes if classes is not None else radius_classes(net))
    return sum(a.n for a in net.subsystems) <= JOINT_FALLBACK_MAX_STATES and n_classes <= JOINT_FALLBACK_MAX_CLASSES


def choose_method(spec: Spec, M: int, method: Method, keep: bool, net: LiftedNetwork | None = None,
                  classes: list[_Class] | None = None) -> Literal["joint", "decomposed"]:
    """``auto``: joint when Con_1a reduces to eigenvalues (one scalar class, normal G_a), has <= JOINT_MAX_STATES
    states and <= JOINT_MAX_CLASSES classes, or when given certificates are kept; else decomposed.
    ``net``, ``classes``: ``lift(spec, M=M)`` and ``radius_classes(net)`` when the caller has them."""
    kept = keep and any(s.certificate is not None for s in spec.subsystems)
    if method == "decomposed":
        if kept:
            raise UsageError("--method decomposed re-optimises every certificate; pass --all as well, or use "
                             "--method joint to keep the given ones")
        return "decomposed"
    if method == "joint" or kept:
        return "joint"
    net = lift(spec, M=M) if net is None else net
    classes = radius_classes(net) if classes is None else classes
    if len(classes) == 1 and classes[0].aux.n == 1 and classes[0].aux.p == 1 and _is_normal(net.G_sparse):
        return "joint"
    if sum(a.n for a in net.subsystems) <= JOINT_MAX_STATES and len(classes) <= JOINT_MAX_CLASSES:
        return "joint"
    return "decomposed"


def certify_decomposed_M(spec: Spec, M: int, eps: float, horizon: int, *, tol: float = DEFAULT_TOL,
                         scheduler: str | None = None, progress: Callable[[str], None] | None = None,
                         net: LiftedNetwork | None = None, classes: list[_Class] | None = None) -> CertifyResult:
    """The decomposed search at a fixed M, verified by the independent :func:`cfabs.conditions.check.check` and bound.
    ``classes``: ``radius_classes(net)`` when the caller has it (both norm attempts use them)."""
    net = lift(spec, M=M) if net is None else net
    messages: list[str] = []
    solves = 0
    for cheap in (False, True):  # ARPACK's ‖G_a‖ first; the cheap upper bound when its result fails check
        found = decomposed_search(net, horizon, eps, scheduler=scheduler, cheap_norm=cheap, progress=progress,
                                  classes=classes)
        classes = found.classes
        solves += found.solves
        certs = found.certificates
        if certs is None:
            return CertifyResult("infeasible", M, messages=[found.message], solves=solves)
        candidate = _with_certificates(spec, net, found.classes, certs, found.mu_bar, M)
        owner = {i: certs[k] for k, c in enumerate(found.classes) for i in c.members}
        lifted = dataclasses.replace(net, spec=candidate, subsystems=[
            dataclasses.replace(a, certificate=owner[i]) for i, a in enumerate(net.subsystems)])
        if progress is not None:
            progress(f"decomposed: checking the {len(found.classes)} classes' certificates (independent check)")
        rep = check(candidate, tol=tol, lifted=lifted)
        if rep.passed:  # the bound is computed by certify() from the rounded certificates (certify_exact)
            names = net.subsystems
            return CertifyResult("certified", M, {names[i].name: c for i, c in owner.items()}, mu_bar=found.mu_bar,
                                 check=rep, scalars=found.scalars, solves=solves)
        messages.append(f"M = {M}: the decomposed certificates fail the independent check"
                        f"{' with the estimated ‖G_a‖' if not cheap else ''}")
    return CertifyResult("infeasible", M, messages=messages, solves=solves)


def _verify_only(spec: Spec, eps: float, T: int, tol: float) -> CertifyResult:
    rep = check(spec, tol=tol, exact=True)
    M = rep.lifted.M
    if not rep.passed:
        return CertifyResult("infeasible", M, check=rep, messages=[
            "every subsystem already has a certificate and they do not all hold (in floating point or exactly); "
            "pass --all to re-optimise them"])
    br = bound(spec, eps, T, report=rep, on_the_fly_limit=0)  # the result as printed: with the sure distances
    certs: dict[str, Certificate] = {}
    for s in spec.subsystems:
        if s.certificate is None:
            raise InternalError(f"certify: subsystem {s.name} has no certificate after a passing check")
        certs[s.name] = s.certificate
    return CertifyResult("certified", M, certs, mu_bar=spec.mu_bar, bound=br, check=rep,
                         scalars={"exact": exact_summary(rep)}, messages=["every subsystem already has a certificate; verified them"])


def apply_certificates(spec: Spec, result: CertifyResult) -> Spec:
    """``spec`` with the certificates, M and network block of a certified result."""
    if result.status != "certified" or result.M is None:
        raise CertificateError(f"cannot apply a {result.status} result")
    subs = [s.model_copy(update={"certificate": result.certificates[s.name]}) for s in spec.subsystems]
    model = spec.model.model_copy(update={"M": result.M, "network": Network(mu=1.0, mu_bar=result.mu_bar)})
    return Spec(model=model, subsystems=subs, origin=list(spec.origin), G=spec.G, initial_state=spec.initial_state,
                source=spec.source, text_hash=spec.text_hash, source_map=spec.source_map)
