"""Issue 25: certify in seconds for small problems.

Two levers are checked against independent computations:

* :class:`cfabs.certification.direct.DirectProblem` (the joint SDP assembled once, Clarabel called directly)
  against :class:`cfabs.certification.sdp._Problem` (the same SDP written in cvxpy): same solver status and
  optimal value at random scalars, on networks covering each branch of the SDP (zero, fixed and free gains,
  nonlinear classes, β > 0, the eigenvalue-reduced Con_1a, kept certificates); its certificates pass the
  independent :func:`cfabs.conditions.check.check`.
* the inner search's later rounds being local only (``GLOBAL_ROUNDS = 1``) against every round wide
  (``GLOBAL_ROUNDS = 3``, the search before issue 25): fewer SDP solves, a bound no worse.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

import cfabs
import cfabs.certification.search as search
from cfabs.certification.direct import DirectProblem
from cfabs.certification.sdp import _classes, _effective_A, _Problem
from cfabs.certification.search import _with_certificates, certify, lqr_gain
from cfabs.conditions.check import check
from cfabs.network.lift import lift
from cfabs.spec import parse_spec

ROOT = Path(__file__).resolve().parents[1]


def _scalar(name: str, a: float, d: float, *, b: float | None = None, internal: object = 0.05,
            nonlinear: bool = False) -> dict[str, object]:
    s: dict[str, object] = {"name": name, "A": a, "D": d, "R": 0.05, "sets": {"state": [[-1.0, 1.0]]},
                            "grid": {"state": 0.05, "internal": internal}}
    if b is not None:
        s["B"] = b
        s["sets"] = {"state": [[-1.0, 1.0]], "input": [[-0.2, 0.2]]}
        s["grid"] = {"state": 0.05, "internal": internal, "input": 0.1}
    if nonlinear:
        s["nonlinear"] = {"E": 0.1, "F": 0.3, "phi": "tanh", "slope": [0.0, 1.0]}
    return s


def _net(subs: list[dict[str, object]], G: list[list[float]], name: str) -> str:
    doc = {"version": 1, "name": name, "M": 1, "horizon": 8, "epsilon": 0.3, "initial_state": 0.02,
           "subsystems": subs, "coupling": {"G": G}}
    return yaml.safe_dump(doc, sort_keys=False)


PLANAR = {"name": "p", "A": [[0.5, 0.1], [0.0, 0.4]], "B": [[0.0], [1.0]], "D": [[0.1], [0.05]],
          "R": [[0.05, 0.0], [0.0, 0.05]], "sets": {"state": [[-1.0, 1.0], [-1.0, 1.0]], "input": [[-0.2, 0.2]]},
          "grid": {"state": [0.1, 0.1], "internal": 0.05, "input": 0.1}}

#: name → (spec text, gain kind): "zero", "lqr" or "free" (an SDP variable where B is square)
NETWORKS = {
    "beta-two-classes": (_net([_scalar("a", 0.5, 0.2), _scalar("b", 0.6, 0.3), PLANAR],
                              [[0.0, 0.8, 0.0, 0.0], [0.5, 0.0, 0.3, 0.0], [0.0, 0.4, 0.0, 0.2]], "beta"), "zero"),
    "lqr-gains": (_net([_scalar("a", 0.9, 0.2, b=1.0), PLANAR], [[0.0, 0.6, 0.0], [0.4, 0.0, 0.0]], "lqr"), "lqr"),
    "free-gain-exact": (_net([_scalar("a", 0.7, 0.1, b=0.5, internal="exact"),
                              _scalar("b", 0.6, 0.1, internal="exact")], [[0.0, 1.0], [1.0, 0.0]], "free"), "free"),
    "nonlinear": (_net([_scalar("a", 0.6, 0.2, nonlinear=True), _scalar("b", 0.5, 0.1)],
                       [[0.0, 0.7], [0.9, 0.0]], "nl"), "zero"),
    "reduced-ring": (_net([_scalar(f"r{i}", 0.5, 0.2) for i in range(4)],
                          [[0.0, 0.5, 0.0, 0.5], [0.5, 0.0, 0.5, 0.0], [0.0, 0.5, 0.0, 0.5], [0.5, 0.0, 0.5, 0.0]],
                          "ring"), "zero"),
}


def _gains(classes: list, kind: str) -> list[np.ndarray | None]:
    if kind == "lqr":
        return [lqr_gain(_effective_A(c.aux), c.aux.B) for c in classes]
    if kind == "free":
        return [None if c.aux.m and c.aux.m == c.aux.n else np.zeros((c.aux.m, c.aux.n)) for c in classes]
    return [np.zeros((c.aux.m, c.aux.n)) for c in classes]


def _draw(rng: np.random.Generator, n: int, need_beta: bool) -> dict[str, object]:
    kh = float(rng.uniform(0.8, 0.999))
    pis = rng.uniform(0.02, 0.8, n)
    vals = {"kh": kh, "pis": pis, "scale": float(rng.choice([1.0, 2.0])), "psi": rng.uniform(0.1, 2.0, n),
            "r": rng.uniform(0.0, 1.0, n), "w_v": float(rng.uniform(0.0, 1.0)),
            "beta": float(rng.uniform(0.01, 1.0)) if need_beta else 0.0}
    return vals


def _apply(prob: _Problem | DirectProblem, v: dict) -> None:
    prob.kappa_hat.value = v["kh"]
    prob.scale.value = v["scale"]
    for k in range(len(prob.classes)):
        prob.one_plus_pi[k].value = 1.0 + v["pis"][k]
        prob.sqrt_pi[k].value = math.sqrt(v["pis"][k])
        prob.psi_weight[k].value = v["psi"][k]
        prob.r_weight[k].value = v["r"][k]
    prob.w_v.value = v["w_v"]
    prob.beta_weight.value = v["beta"]


def _check(spec: cfabs.Spec, net: object, classes: list, certs: list, mu_bar: float | None) -> object:
    """The independent check of the candidate ``certs`` (as :meth:`cfabs.certification.search._Search.evaluate`)."""
    cand = _with_certificates(spec, net, classes, certs, mu_bar, 1)
    owner = {i: certs[k] for k, c in enumerate(classes) for i in c.members}
    lifted = dataclasses.replace(net, spec=cand, subsystems=[
        dataclasses.replace(a, certificate=owner[i]) for i, a in enumerate(net.subsystems)])
    return check(cand, lifted=lifted)


def _objective(prob: DirectProblem) -> float:
    """q(θ)ᵀx recomputed from the returned matrices (not from the solver's own objective)."""
    certs = prob.certificates()
    val = 0.0
    for k, (c, cert) in enumerate(zip(prob.classes, certs)):
        if k in prob.fixed:
            continue
        lam = float(np.linalg.eigvalsh(cert.Mtilde)[-1])  # t = λmax(M̃) at the optimum (t is minimised)
        val += float(prob.psi_weight[k].value) * lam + float(prob.w_v.value) * float(np.trace(cert.Mtilde @ c.ee))
        if c.beta > 0 and cert.X11 is not None and cert.X11.size:
            val += float(prob.r_weight[k].value) * max(0.0, float(np.linalg.eigvalsh(cert.X11)[-1]))
    if prob.s is not None and prob.s.value is not None:
        val += float(prob.beta_weight.value) * float(prob.s.value)
    return val


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_direct_problem_is_the_cvxpy_sdp(name: str) -> None:
    text, kind = NETWORKS[name]
    spec = parse_spec(text)
    net = lift(spec, M=1)
    classes = _classes(net, [a.state_grid.error("radius") for a in net.subsystems],
                       [a.internal_grid.error("radius") for a in net.subsystems])
    gains = _gains(classes, kind)
    ref = _Problem(net, classes, gains, spec.horizon)
    new = DirectProblem(net, classes, gains, spec.horizon)
    assert new.reduced == ref.reduced
    assert new.reduced == (name == "reduced-ring")
    need_beta = any(c.beta > 0 for c in classes)
    rng = np.random.default_rng(25)
    optimal = 0
    for _ in range(10):
        v = _draw(rng, len(classes), need_beta)
        _apply(ref, v)
        _apply(new, v)
        s_ref, s_new = ref.solve(), new.solve()
        assert (s_ref == "optimal") == (s_new == "optimal"), (s_ref, s_new)
        if s_ref != "optimal":
            continue
        optimal += 1
        ref_val = float(ref.problem.value)
        assert new.value == pytest.approx(ref_val, rel=1e-6, abs=1e-8)
        if name != "nonlinear":  # there the certificates are the variables over τ
            assert _objective(new) == pytest.approx(ref_val, rel=1e-5, abs=1e-7)
        # the certificates hold by the independent check (with μ̄ where β > 0, Con111 needs μ̄ < 1)
        mu_bar = 0.5 * (1.0 - v["kh"]) * v["scale"] if need_beta else None
        if mu_bar is not None and mu_bar >= 1.0:
            continue
        rep, rep_ref = (_check(spec, net, classes, p.certificates(), mu_bar) for p in (new, ref))
        assert all(s.local_lmi is not None and s.local_lmi.holds for s in rep.subsystems)
        assert rep.compositional_lmi is not None and rep_ref.compositional_lmi is not None
        if name == "nonlinear":
            # each class's certificate is divided by its own τ (a linear class's by 1), which Con_1a is not
            # invariant under: the search's check rejects such candidates. The same for both problems.
            assert rep.compositional_lmi.holds == rep_ref.compositional_lmi.holds
        else:
            assert rep.compositional_lmi.holds
    assert optimal >= 2  # the comparison saw solutions, not only infeasible draws


def test_direct_problem_keeps_given_certificates() -> None:
    """With one class fixed (``keep``) its matrices are constants of Con_1a in both problems."""
    spec = parse_spec(NETWORKS["beta-two-classes"][0])
    net = lift(spec, M=1)
    classes = _classes(net, [a.state_grid.error("radius") for a in net.subsystems],
                       [a.internal_grid.error("radius") for a in net.subsystems])
    gains = _gains(classes, "zero")
    free = DirectProblem(net, classes, gains, spec.horizon)
    rng = np.random.default_rng(3)
    for _ in range(20):
        v = _draw(rng, len(classes), True)
        v["kh"], v["scale"] = 0.9, 1.0
        _apply(free, v)
        if free.solve() == "optimal":
            break
    fixed = {0: free.certificates()[0]}
    ref = _Problem(net, classes, gains, spec.horizon, fixed)
    new = DirectProblem(net, classes, gains, spec.horizon, fixed)
    _apply(ref, v)
    _apply(new, v)
    assert ref.solve() == new.solve() == "optimal"
    assert _objective(new) == pytest.approx(float(ref.problem.value), rel=1e-5, abs=1e-7)
    assert new.certificates()[0] is fixed[0]


def test_direct_search_equals_the_cvxpy_search(monkeypatch: pytest.MonkeyPatch) -> None:
    """The whole search with DirectProblem and with the cvxpy problem (DIRECT_MAX_STATES = 0): same solves,
    same bound to 1e-6 (the two hand Clarabel the same SDP)."""
    spec = parse_spec(NETWORKS["lqr-gains"][0])
    new = certify(spec, method="joint")
    monkeypatch.setattr(search, "DIRECT_MAX_STATES", 0)
    ref = certify(spec, method="joint")
    assert new.status == ref.status == "certified"
    assert new.bound is not None and ref.bound is not None
    assert new.bound.raw_bound == pytest.approx(ref.bound.raw_bound, rel=1e-6)
    assert new.solves == ref.solves


def test_local_later_rounds_solve_less_and_bound_no_worse(monkeypatch: pytest.MonkeyPatch) -> None:
    """bench/specs/certify-integrator-2d.yaml (the ARCH-COMP 2-D integrator chain, LQR gain search):
    GLOBAL_ROUNDS = 1 against every round wide (3, the search before issue 25). Its one coordinate is below
    WIDE_MAX_COORDS, where every round stays wide by default, so the local rounds are forced here."""
    spec = cfabs.load_spec(ROOT / "bench" / "specs" / "certify-integrator-2d.yaml")
    monkeypatch.setattr(search, "WIDE_MAX_COORDS", 0)
    new = certify(spec)
    monkeypatch.setattr(search, "GLOBAL_ROUNDS", 3)
    wide = certify(spec)
    assert new.status == wide.status == "certified"
    assert new.check is not None and new.check.passed and new.bound is not None and wide.bound is not None
    assert new.bound.raw_bound <= wide.bound.raw_bound * (1 + 1e-6)
    assert new.solves < 0.95 * wide.solves
