"""Tests of ``cfabs abstract``: kernels against independent computations, formats, atomic output, CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from scipy.stats import multivariate_normal, norm
from spec_texts import PLANAR
from spec_texts import STORE_M2 as LINEAR
from typer.testing import CliRunner

import cfabs
from cfabs.abstraction.mdp import CorrelatedPlan, make_plan
from cfabs.cli.main import app
from cfabs.errors import AbstractionError
from cfabs.spec import parse_spec
from cfabs.store import (
    BASE_RSS,
    FORMATS,
    build_abstraction,
    estimate,
    load_abstraction,
    plan_abstraction,
    sharing_error,
    sink_reachability,
    subsystem_key,
    write_abstraction,
)

NONLINEAR = """
version: 1
name: small-nonlinear
M: 1
horizon: 3
epsilon: 1.0
initial_state: 0.55
subsystems:
  - name: a
    count: 2
    A: 0.5
    B: 1.0
    D: 0.3
    R: 0.2
    nonlinear: {E: 0.4, F: 2.0, phi: tanh, slope: [0.0, 1.0]}
    sets: {state: [[0.0, 1.0]], input: [[-0.2, 0.2]]}
    grid: {state: 0.1, input: 0.2, internal: 0.25}
coupling:
  G: [[0, 1], [1, 0]]
"""


def _lifted(text: str):
    return cfabs.lift(parse_spec(text))


def reference_entry(aux, ix: int, iw: int, iu: int) -> np.ndarray:
    """Independent eq:trans_prob: scipy.stats.norm CDF differences at the representative points."""
    x = aux.state_grid.centres()[ix]
    mu = aux.A @ x
    if aux.nonlinear is not None:
        f = {"tanh": np.tanh, "sin": np.sin}[aux.nonlinear.phi]
        mu = mu + aux.nonlinear.E @ f(aux.nonlinear.F @ x)
    if aux.m:
        mu = mu + aux.B @ aux.inputs[iu]
    if aux.p:
        mu = mu + aux.D @ aux.internal_grid.points()[iw]
    sd = np.sqrt(np.diag(aux.noise_cov))
    g = aux.state_grid
    per, inside = [], []
    for d in range(aux.n):
        e = g.lo[d] + g.widths[d] * np.arange(g.counts[d] + 1)
        c = norm.cdf(e, loc=mu[d], scale=sd[d])
        per.append(np.diff(c))
        inside.append(c[-1] - c[0])
    p = per[0]
    for m in per[1:]:
        p = np.outer(p, m).ravel()
    return np.concatenate([p, [1.0 - np.prod(inside)]])


def _sample_indices(shape, rng, k=15):
    return [tuple(int(rng.integers(s)) for s in shape[:3]) for _ in range(k)]


# ----------------------------------------------------------------------------- kernel against scipy


@pytest.mark.parametrize("text", [LINEAR, NONLINEAR, PLANAR])
def test_in_memory_entries_match_scipy(text):
    rng = np.random.default_rng(0)
    for aux in _lifted(text).subsystems:
        mdp = build_abstraction(aux, "dense")
        P = mdp.dense()
        assert P.shape == aux.mdp_shape()
        np.testing.assert_allclose(P.sum(axis=-1), 1.0, rtol=0, atol=1e-12)
        assert P.min() >= 0.0
        for ix, iw, iu in _sample_indices(P.shape, rng):
            np.testing.assert_allclose(P[ix, iw, iu], reference_entry(aux, ix, iw, iu), rtol=0, atol=1e-12)
        lat = build_abstraction(aux)  # default: lattice, bit-identical to dense
        np.testing.assert_array_equal(lat.dense(), P)
        ix, iw, iu = _sample_indices(P.shape, rng, 1)[0]
        np.testing.assert_array_equal(lat.transition(ix, iw, iu), P[ix, iw, iu])


def test_far_tail_entries_keep_relative_precision():
    """Cells many σ from the mean: the careful form keeps tiny probabilities (no 1 - 1 cancellation)."""
    text = NONLINEAR.replace("R: 0.2", "R: 0.01").replace("    nonlinear: {E: 0.4, F: 2.0, phi: tanh, slope: [0.0, 1.0]}\n", "")
    aux = _lifted(text).subsystems[0]
    P = build_abstraction(aux, "dense").dense()
    ix, iw, iu = 0, 0, 0
    row = P[ix, iw, iu]
    x = aux.state_grid.centres()[ix]
    mu = (aux.A @ x + aux.B @ aux.inputs[iu] + aux.D @ aux.internal_grid.points()[iw])[0]
    sd = float(np.sqrt(aux.noise_cov[0, 0]))
    e = aux.state_grid.lo[0] + aux.state_grid.widths[0] * np.arange(aux.state_grid.counts[0] + 1)
    # survival-function form is exact in the upper tail
    ref = norm.sf(e[:-1], mu, sd) - norm.sf(e[1:], mu, sd)
    far = e[:-1] > mu + 8 * sd
    assert far.any()
    np.testing.assert_allclose(row[:-1][far], ref[far], rtol=1e-9, atol=0)


CORRELATED = PLANAR.replace("R: [[0.4, 0.0], [0.0, 0.25]]", "R: [[0.4, 0.1], [0.0, 0.25]]")

SPATIAL = """
version: 1
name: spatial
M: 1
horizon: 2
epsilon: 1.0
initial_state: [0.0, 0.0, 0.0, 0.0]
subsystems:
  - name: s
    A: [[0.5, 0.1, 0.0], [0.0, 0.5, 0.1], [0.0, 0.0, 0.5]]
    D: [[0.3], [0.0], [0.0]]
    R: [[0.4, 0.0, 0.0], [0.1, 0.3, 0.0], [0.0, 0.0, 0.3]]
    sets: {state: [[-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]}
    grid: {state: 0.5, internal: 0.5}
  - name: q
    A: 0.3
    D: [[0.2, 0.0, 0.0]]
    R: 0.3
    sets: {state: [[-1.0, 1.0]]}
    grid: {state: 0.5, internal: 0.5}
coupling:
  G: [[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
"""


def _mean(aux, ix, iw, iu):
    mu = aux.A @ aux.state_grid.centres()[ix]
    if aux.m:
        mu = mu + aux.B @ aux.inputs[iu]
    if aux.p:
        mu = mu + aux.D @ aux.internal_grid.points()[iw]
    return mu


def _edges(aux):
    g = aux.state_grid
    return [g.lo[d] + g.widths[d] * np.arange(g.counts[d] + 1) for d in range(aux.n)]


def _quad_row(aux, mu):
    """Independent deterministic eq:trans_prob for 2-D correlated noise: adaptive QUADPACK over x₁ of
    conditional scipy.stats.norm masses (x₂ | x₁), tolerance 1e-15."""
    S = aux.noise_cov
    s1, c = np.sqrt(S[0, 0]), S[0, 1] / S[0, 0]
    tau = np.sqrt(S[1, 1] - S[0, 1] ** 2 / S[0, 0])
    e1, e2 = _edges(aux)
    out = []
    for i in range(e1.size - 1):
        for j in range(e2.size - 1):
            def f(t, j=j):
                m = mu[1] + c * (t - mu[0])
                return norm.pdf(t, mu[0], s1) * (norm.sf(e2[j], m, tau) - norm.sf(e2[j + 1], m, tau))
            out.append(quad(f, e1[i], e1[i + 1], epsabs=1e-16, epsrel=1e-13, limit=200)[0])
    inside = sum(out)
    return np.array(out + [1.0 - inside])


def test_correlated_noise_matches_independent_computations():
    aux = _lifted(CORRELATED).subsystems[0]
    assert np.any(aux.noise_cov - np.diag(np.diag(aux.noise_cov)))
    mdp = build_abstraction(aux)  # default lattice: correlated subsystems are held dense
    assert mdp.format == "dense" and isinstance(make_plan(aux), CorrelatedPlan)
    P = mdp.dense()
    eb = mdp.error_bound
    assert 0 < eb < 1e-13
    assert P.min() >= 0.0
    np.testing.assert_allclose(P.sum(-1), 1.0, rtol=0, atol=1e-12)
    rng = np.random.default_rng(5)
    for ix, iw, iu in _sample_indices(P.shape, rng, 4):
        mu = _mean(aux, ix, iw, iu)
        ref = _quad_row(aux, mu)
        # QUADPACK's own error (<= 1e-13 relative, 1e-16 absolute) on top of ours
        np.testing.assert_allclose(P[ix, iw, iu, :-1], ref[:-1], rtol=1e-12, atol=eb + 1e-15)
        np.testing.assert_allclose(P[ix, iw, iu, -1], ref[-1], rtol=0, atol=1e-12)
        # Genz (scipy.stats.multivariate_normal.cdf): a stochastic estimate, so a looser tolerance
        mvn = multivariate_normal(mean=mu, cov=aux.noise_cov, abseps=1e-12, releps=1e-12, maxpts=10**6)
        e1, e2 = _edges(aux)
        for i, j in [(0, 0), (3, 4), (5, 2)]:
            g = mvn.cdf(np.array([e1[i + 1], e2[j + 1]]), lower_limit=np.array([e1[i], e2[j]]))
            assert abs(P[ix, iw, iu, i * (e2.size - 1) + j] - g) <= 1e-9


def test_correlated_quadrature_bound_holds_when_loose():
    """With a loose target the rule has few nodes: the recorded bound must still cover the error."""
    aux = _lifted(CORRELATED).subsystems[0]
    plan = make_plan(aux, quad_tol=1e-4)
    assert plan.nodes < make_plan(aux).nodes
    tight = make_plan(aux).rows(0, aux.mdp_shape()[0])
    loose = plan.rows(0, aux.mdp_shape()[0])
    err = np.abs(loose - tight).max()
    assert err > 1e-12  # really inexact
    assert err <= plan.error_bound + make_plan(aux).error_bound


def test_correlated_monte_carlo():
    aux = _lifted(CORRELATED).subsystems[0]
    P = build_abstraction(aux).dense()
    rng = np.random.default_rng(11)
    n = 200_000
    g = aux.state_grid
    L = np.linalg.cholesky(aux.noise_cov)
    for ix, iw, iu in [(0, 0, 0), (27, 2, 0), (63, 3, 0)]:
        xs = _mean(aux, ix, iw, iu) + rng.standard_normal((n, 2)) @ L.T
        k = g.index_of(xs)
        counts = np.bincount(k[k >= 0], minlength=g.size)
        est = np.concatenate([counts, [np.count_nonzero(k < 0)]]) / n
        p = P[ix, iw, iu]
        half = 5.0 * np.sqrt(np.maximum(p * (1 - p), 1e-12) / n)
        assert np.all(np.abs(est - p) <= half + 1e-12), np.max(np.abs(est - p) / half)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.floats(-0.95, 0.95), st.floats(0.05, 1.5), st.floats(0.05, 1.5))
def test_correlated_rows_sum_to_one(rho, s1, s2):
    r21 = rho * s2
    r22 = s2 * np.sqrt(1 - rho**2)
    text = PLANAR.replace("R: [[0.4, 0.0], [0.0, 0.25]]", f"R: [[{s1:.6f}, 0.0], [{r21:.6f}, {r22:.6f}]]")
    aux = _lifted(text).subsystems[0]
    try:
        mdp = build_abstraction(aux)
    except AbstractionError as exc:  # only (nearly) singular covariances are refused
        assert "singular" in str(exc)
        return
    P = mdp.dense()
    assert P.min() >= 0.0 and mdp.error_bound < 1e-12
    np.testing.assert_allclose(P.sum(-1), 1.0, rtol=0, atol=1e-12)


def test_correlated_noise_in_three_dimensions_is_refused_with_a_reason():
    aux = _lifted(SPATIAL).subsystems[0]
    with pytest.raises(AbstractionError, match="only for two dimensions"):
        build_abstraction(aux)


def test_correlated_error_bound_is_recorded(tmp_path):
    spec = parse_spec(CORRELATED)
    write_abstraction(spec, tmp_path / "m", workers=1)
    ab = load_abstraction(tmp_path / "m")
    s = {e["name"]: e for e in ab.manifest["subsystems"]}
    assert s["p"]["format"] == "dense" and s["p"]["method"] == "conditional-gauss-legendre"
    assert s["q"]["format"] == "lattice" and s["q"]["method"] == "product"
    assert s["p"]["error_bound"] == ab["p"].error_bound > 0
    assert s["p"]["error_bound"] >= s["p"]["quadrature_error_bound"] > 0
    np.testing.assert_array_equal(ab["p"].dense(), build_abstraction(cfabs.lift(spec).subsystems[0]).dense())


# ----------------------------------------------------------------------------- sharing identical subsystems


def test_rounded_key_shares_with_a_recorded_bound():
    aux = _lifted(LINEAR).subsystems[0]
    ig = aux.internal_grid
    near = dataclasses.replace(aux, name="near", internal_grid=dataclasses.replace(ig, starts=ig.starts * (1 + 4e-16) + 1e-17))
    far = dataclasses.replace(aux, name="far", internal_grid=dataclasses.replace(ig, starts=ig.starts + 1e-6))
    assert subsystem_key(near) == subsystem_key(aux) != subsystem_key(far)
    b = sharing_error(aux, near)
    assert 0 < b < 1e-14 and sharing_error(aux, aux) == 0.0
    P, Q = build_abstraction(aux).dense(), build_abstraction(near).dense()
    rounding = 4 * np.finfo(float).eps  # both computations round (not part of the product path's bound)
    assert np.abs(P - Q).max() <= b + 2 * build_abstraction(aux).error_bound + rounding
    # a real difference gives a real (and valid) bound
    bf = sharing_error(aux, far)
    diff = np.abs(P - build_abstraction(far).dense()).max()
    assert 1e-9 < diff <= bf


def test_nonlinear_500_nodes_form_one_group():
    spec = cfabs.load_spec(Path(__file__).resolve().parents[1] / "specs" / "nonlinear-complete-500.yaml")
    plan = plan_abstraction(cfabs.lift(spec), workers=1)
    assert len(plan.groups) == 1 and len(plan.groups[0].members) == 500
    g = plan.groups[0]
    assert max(g.sharing.values()) < 1e-14
    d = plan.to_dict()["subsystems"]
    assert all(e["error_bound"] >= e["sharing_error_bound"] for e in d)


# ----------------------------------------------------------------------------- chunks within a row


def test_rows_split_over_internal_inputs_stay_within_the_budget(tmp_path):
    spec = parse_spec(LINEAR)
    lifted = cfabs.lift(spec)
    aux = lifted.subsystems[0]
    nw = aux.mdp_shape()[1]
    for fmt in ("dense", "sparse", "prism"):
        est = estimate(aux, fmt, chunk_bytes=2_000)
        assert est.chunk_rows == 1 and est.chunk_w < nw
        assert est.chunk_bytes <= est.row_bytes // 2
        big = estimate(aux, fmt, chunk_bytes=10**9)
        assert big.worker_peak - BASE_RSS >= est.worker_peak - BASE_RSS  # the estimate follows the budget
    ref = {a.name: build_abstraction(a, "dense").dense() for a in lifted.subsystems}
    for fmt in ("dense", "sparse", "prism"):
        for workers in (1, 2):
            write_abstraction(spec, tmp_path / fmt, format=fmt, workers=workers, chunk_bytes=2_000, force=True)
            ab = load_abstraction(tmp_path / fmt)
            for name, P in ref.items():
                if fmt == "prism":
                    np.testing.assert_allclose(ab[name].dense(), P, rtol=1e-15, atol=0)
                else:
                    np.testing.assert_array_equal(ab[name].dense(), P)


def test_nonlinear_monte_carlo():
    """Simulate f̃(x̂, ν̂, ŵ, ς̃) and count cells: each entry lies in its binomial confidence interval."""
    aux = _lifted(NONLINEAR).subsystems[0]
    mdp = build_abstraction(aux)
    rng = np.random.default_rng(42)
    n = 200_000
    g = aux.state_grid
    for ix, iw, iu in [(0, 0, 0), (5, 2, 1), (9, 3, 1)]:
        x = g.centres()[ix]
        mu = aux.A @ x + aux.nonlinear.E @ np.tanh(aux.nonlinear.F @ x) + aux.B @ aux.inputs[iu] + aux.D @ aux.internal_grid.points()[iw]
        xs = mu[0] + np.sqrt(aux.noise_cov[0, 0]) * rng.standard_normal(n)
        k = np.floor((xs - g.lo[0]) / g.widths[0]).astype(int)
        inside = (xs >= g.lo[0]) & (xs < g.hi[0])
        counts = np.bincount(k[inside], minlength=g.size)
        est = np.concatenate([counts, [np.count_nonzero(~inside)]]) / n
        p = mdp.transition(ix, iw, iu)
        half = 5.0 * np.sqrt(np.maximum(p * (1 - p), 1e-12) / n)  # 5σ: family-wise safe for ~30 entries
        assert np.all(np.abs(est - p) <= half + 1e-12), np.max(np.abs(est - p) / half)


@st.composite
def small_specs(draw):
    a1 = draw(st.floats(-1.2, 1.2))
    a2 = draw(st.floats(-1.0, 1.0))
    d1 = draw(st.floats(-0.8, 0.8).filter(lambda v: abs(v) > 1e-3))
    d2 = draw(st.floats(-0.8, 0.8).filter(lambda v: abs(v) > 1e-3))
    r1 = draw(st.floats(0.01, 2.0))
    r2 = draw(st.floats(0.01, 2.0))
    w1 = draw(st.sampled_from([0.1, 0.15, 0.2, 0.3, 0.4]))
    w2 = draw(st.sampled_from([0.05, 0.1, 0.17, 0.25]))
    b = draw(st.floats(-2.0, 2.0))
    return f"""
version: 1
name: h
M: 1
horizon: 2
epsilon: 1.0
initial_state: 0.0
subsystems:
  - name: x1
    A: {a1:.6f}
    D: {d1:.6f}
    R: {r1:.6f}
    sets: {{state: [[-0.6, 0.6]]}}
    grid: {{state: {w1}, internal: {w2}}}
  - name: x2
    A: {a2:.6f}
    B: {b:.6f}
    D: {d2:.6f}
    R: {r2:.6f}
    sets: {{state: [[-0.6, 0.6]], input: [[0.0, 0.6]]}}
    grid: {{state: {w1}, input: 0.2, internal: {w2}}}
coupling:
  G: [[0, 1], [1, 0]]
"""


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_specs())
def test_rows_sum_to_one_on_random_specs(text):
    try:
        lifted = _lifted(text)
    except cfabs.SpecError as exc:  # pragma: no cover - the strategy draws valid specs
        raise AssertionError(str(exc)) from None
    rng = np.random.default_rng(1)
    for aux in lifted.subsystems:
        P = build_abstraction(aux).dense()
        assert P.min() >= 0.0
        np.testing.assert_allclose(P.sum(axis=-1), 1.0, rtol=0, atol=1e-12)
        for ix, iw, iu in _sample_indices(P.shape, rng, 3):
            np.testing.assert_allclose(P[ix, iw, iu], reference_entry(aux, ix, iw, iu), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- formats on disk


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("workers", [1, 2])
def test_every_format_round_trips(tmp_path, fmt, workers):
    spec = parse_spec(LINEAR)
    lifted = cfabs.lift(spec)
    out = tmp_path / "mdps"
    res = write_abstraction(spec, out, format=fmt, workers=workers, chunk_bytes=20_000)
    ab = load_abstraction(out)
    m = json.loads((out / "manifest.json").read_text())
    assert m["spec"]["sha256"] == spec.text_hash and m["M"] == 2 and m["format"] == fmt
    assert res.manifest["entries"] == sum(a.mdp_entries() for a in lifted.subsystems)
    rng = np.random.default_rng(3)
    for aux in lifted.subsystems:
        mdp = ab[aux.name]
        assert mdp.shape == aux.mdp_shape()
        assert mdp.truncation == 0.0
        np.testing.assert_allclose(mdp.states, aux.state_grid.centres(), rtol=0, atol=0)
        np.testing.assert_allclose(mdp.internal_inputs, aux.internal_grid.points(), rtol=0, atol=0)
        np.testing.assert_allclose(mdp.inputs, aux.inputs, rtol=0, atol=0)
        for ix, iw, iu in _sample_indices(mdp.shape, rng):
            np.testing.assert_allclose(mdp.transition(ix, iw, iu), reference_entry(aux, ix, iw, iu), rtol=0, atol=1e-12)
        blocks = list(mdp.blocks(max_bytes=3 * mdp.row_bytes))
        assert [b[0] for b in blocks] == list(range(0, mdp.shape[0], 3))
        full = np.concatenate([b[2] for b in blocks])
        np.testing.assert_array_equal(full, mdp.dense())
        np.testing.assert_allclose(full.sum(-1), 1.0, rtol=0, atol=1e-12)
        sub = next(s for s in m["subsystems"] if s["name"] == aux.name)
        assert sub["shape"] == list(aux.mdp_shape()) and sub["bytes"] > 0
        assert np.allclose(sub["noise_cov"], aux.noise_cov)
    assert not list(tmp_path.glob(".mdps.*"))


def test_sparse_cutoff_moves_mass_to_the_sink(tmp_path):
    spec = parse_spec(LINEAR.replace("R: 0.5", "R: 0.1"))
    aux = cfabs.lift(spec).subsystems[1]
    exact = build_abstraction(aux, "dense").dense()
    cut = 1e-6
    write_abstraction(spec, tmp_path / "m", format="sparse", cutoff=cut, workers=1)
    mdp = load_abstraction(tmp_path / "m")[aux.name]
    P = mdp.dense()
    np.testing.assert_allclose(P.sum(-1), 1.0, rtol=0, atol=1e-12)
    body, ebody = P[..., :-1], exact[..., :-1]
    dropped = np.where(ebody >= cut, 0.0, ebody).sum(-1)
    assert mdp.truncation == pytest.approx(dropped.max(), rel=1e-12) and mdp.truncation > 0
    np.testing.assert_array_equal(body[ebody >= cut], ebody[ebody >= cut])
    assert np.all(body[ebody < cut] == 0)
    np.testing.assert_allclose(P[..., -1], exact[..., -1] + dropped, rtol=0, atol=1e-15)


def test_identical_subsystems_are_built_once(tmp_path):
    spec = parse_spec(NONLINEAR)
    write_abstraction(spec, tmp_path / "m", workers=1)
    m = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert [s["name"] for s in m["subsystems"]] == ["a_1", "a_2"]
    assert m["subsystems"][0]["files"] == m["subsystems"][1]["files"]
    assert m["entries_all_subsystems"] == 2 * m["entries"]
    ab = load_abstraction(tmp_path / "m")
    np.testing.assert_array_equal(ab["a_1"].dense(), ab["a_2"].dense())


def test_prism_files_are_well_formed(tmp_path):
    spec = parse_spec(LINEAR)
    write_abstraction(spec, tmp_path / "m", format="prism", workers=1)
    aux = cfabs.lift(spec).subsystems[0]
    nx, nw, nu, _ = aux.mdp_shape()
    stem = f"000-{aux.name}"
    lines = (tmp_path / "m" / f"{stem}.tra").read_text().splitlines()
    ns, nc, nt = (int(v) for v in lines[0].split())
    assert (ns, nc, nt - 1) == (nx + 1, nx * nw * nu + 1, len(lines) - 2)
    assert lines[-1] == f"{nx} 0 {nx} 1"
    lab = (tmp_path / "m" / f"{stem}.lab").read_text().splitlines()
    assert lab[0] == '0="init" 1="sink"' and lab[-1] == f"{nx}: 1"
    assert int(lab[1].split(":")[0]) == int(aux.state_grid.index_of(np.array([0.01]))[0])


def test_storm_bounded_reachability_agrees(tmp_path):
    stormpy = pytest.importorskip("stormpy", reason="stormpy (optional test dependency) is not installed")
    spec = parse_spec(LINEAR)
    write_abstraction(spec, tmp_path / "m", format="prism", workers=1)
    ab = load_abstraction(tmp_path / "m")
    for k, (name, mdp) in enumerate(ab.items()):
        stem = tmp_path / "m" / f"{k:03d}-{name}"
        model = stormpy.build_model_from_explicit(str(stem) + ".storm.tra", str(stem) + ".storm.lab")
        assert model.nr_states == mdp.shape[0] + 1
        assert model.nr_choices == mdp.shape[0] * mdp.shape[1] * mdp.shape[2] + 1
        for steps in (1, 4):
            for opt, maximize in (("Pmax", True), ("Pmin", False)):
                prop = stormpy.parse_properties(f'{opt}=? [F<={steps} "sink"]')[0]
                res = stormpy.model_checking(model, prop, only_initial_states=False)
                storm = np.array([res.get_value(s) for s in range(mdp.shape[0])])
                ours = sink_reachability(mdp, steps, maximize=maximize)
                np.testing.assert_allclose(storm, ours, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------- refusals and atomicity


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "spec.yaml"
    p.write_text(text)
    return p


def test_memory_refusal(tmp_path):
    spec = _write(tmp_path, LINEAR)
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(tmp_path / "m"), "--max-memory", "10M"])
    assert r.exit_code == 1
    assert "exceeds --max-memory" in r.output and "--workers" in r.output
    assert not (tmp_path / "m").exists()
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(tmp_path / "m"), "--max-memory", "10M", "--dry-run"])
    assert r.exit_code == 1 and "peak memory estimate" in r.output


def test_dry_run_prints_sizes_and_refuses_too_large(tmp_path):
    spec = _write(tmp_path, LINEAR)
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(tmp_path / "m"), "--dry-run"])
    assert r.exit_code == 0, r.output
    assert "monolithic" in r.output and "x1" in r.output and "nothing written" in r.output
    assert not (tmp_path / "m").exists()
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(tmp_path / "m"), "--dry-run", "--json"])
    assert r.exit_code == 0
    data = json.loads(r.stdout)
    assert data["verdict"] == "ok" and data["entries"] == sum(a.mdp_entries() for a in _lifted(LINEAR).subsystems)
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(tmp_path / "m"), "--dry-run", "--max-entries", "1000",
                                 "--format", "dense"])
    assert r.exit_code == 1 and "far too large" in r.output and "--format lattice" in r.output
    # under lattice, MDPs above --max-entries are stored implicitly; below even the plan's numbers they are refused
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(tmp_path / "m"), "--dry-run", "--max-entries", "1000"])
    assert r.exit_code == 0 and "implicit" in r.output, r.output
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(tmp_path / "m"), "--dry-run", "--max-entries", "10"])
    assert r.exit_code == 1 and "far too large" in r.output


def test_refuses_to_overwrite_without_force(tmp_path):
    spec = _write(tmp_path, LINEAR)
    out = tmp_path / "m"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(out)])
    assert r.exit_code == 2 and "--force" in r.output  # a usage error, as in certify (issue 22)
    assert (out / "keep.txt").read_text() == "mine"
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(out), "--force", "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert not (out / "keep.txt").exists() and (out / "manifest.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m", "spec.yaml"]


@pytest.mark.parametrize("workers", [1, 2])
def test_interrupted_run_leaves_nothing(tmp_path, workers):
    spec = parse_spec(LINEAR)
    calls = []

    def boom(done, total):
        calls.append(done)
        if len(calls) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_abstraction(spec, tmp_path / "m", format="dense", workers=workers, chunk_bytes=20_000, progress=boom)
    assert list(tmp_path.iterdir()) == []

    def fail(done, total):
        if done:
            raise RuntimeError("injected")

    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "old.txt").write_text("old")
    with pytest.raises(RuntimeError, match="injected"):
        write_abstraction(spec, tmp_path / "m", format="sparse", workers=workers, chunk_bytes=20_000, progress=fail, force=True)
    assert [p.name for p in tmp_path.iterdir()] == ["m"] and (tmp_path / "m" / "old.txt").exists()


def test_plan_estimates_and_errors():
    lifted = _lifted(LINEAR)
    plan = plan_abstraction(lifted, "dense", workers=1)
    assert plan.entries == sum(a.mdp_entries() for a in lifted.subsystems)
    assert plan.disk_bytes >= 8 * plan.entries
    est = cfabs.store.estimate(lifted.subsystems[0], "sparse")
    assert est.entries == lifted.subsystems[0].mdp_entries() and est.row_bytes > 0
    with pytest.raises(AbstractionError, match="unknown format"):
        plan_abstraction(lifted, "csv")
    with pytest.raises(AbstractionError, match="only to --format sparse"):
        write_abstraction(parse_spec(LINEAR), "/nonexistent/x", format="dense", cutoff=0.1)


def test_cli_builds_and_reports(tmp_path):
    spec = _write(tmp_path, LINEAR)
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(tmp_path / "m"), "--workers", "1", "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["manifest"]["format"] == "lattice"
    assert set(load_abstraction(tmp_path / "m")) == {"x1", "x2"}


# ----------------------------------------------------------------------------- direct I/O of dense files


def _direct_io_works(d: Path) -> bool:
    from cfabs.store.npyio import DIRECT_ALIGN, create_npy, probe_direct

    f = d / "probe.npy"
    h = create_npy(f, (1,), header_bytes=DIRECT_ALIGN)
    ok = probe_direct(f, h) is None
    f.unlink()
    return ok


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("chunk_bytes", [3_000, 20_000, 10**6])
def test_dense_direct_io_is_bit_identical_and_valid_npy(tmp_path, workers, chunk_bytes):
    from cfabs.store.npyio import DIRECT_ALIGN

    if not _direct_io_works(tmp_path):
        pytest.skip(f"no O_DIRECT on the file system of {tmp_path}")
    spec = parse_spec(LINEAR.replace("state: 0.1,", "state: 0.05,"))  # rows of unaligned byte length
    out = tmp_path / "d"
    res = write_abstraction(spec, out, format="dense", workers=workers, chunk_bytes=chunk_bytes)
    m = json.loads((out / "manifest.json").read_text())
    assert m["io"] == res.manifest["io"] == "direct"
    assert m["io_fallback"] is None and res.manifest["io_fallback"] is None
    ab = load_abstraction(out)
    for aux in cfabs.lift(spec).subsystems:
        ref = build_abstraction(aux, "dense").dense()
        sub = next(s for s in m["subsystems"] if s["name"] == aux.name)
        assert sub["io"] == "direct" and sub["format"] == "dense"
        path = out / sub["file"]
        with open(path, "rb") as f:
            assert np.lib.format.read_magic(f) == (1, 0)
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            assert f.tell() == DIRECT_ALIGN and f.tell() % 64 == 0
        assert shape == ref.shape and not fortran and dtype == np.dtype("<f8")
        assert path.stat().st_size == DIRECT_ALIGN + ref.nbytes
        mm = np.load(path, mmap_mode="r")
        assert mm.shape == ref.shape and mm.dtype == ref.dtype
        assert np.asarray(mm).tobytes() == ref.tobytes()
        assert np.load(path).tobytes() == ref.tobytes()
        assert ab[aux.name].dense().tobytes() == ref.tobytes()
        assert ab[aux.name].transition(3, 1, 0).tobytes() == ref[3, 1, 0].tobytes()


@pytest.mark.parametrize("workers", [1, 2])
def test_dense_falls_back_to_buffered_writes_and_says_so(tmp_path, monkeypatch, workers):
    import errno

    import cfabs.store.npyio as A

    def refuse(path):
        raise OSError(errno.EINVAL, "Invalid argument")

    spec = parse_spec(LINEAR)
    refs = {a.name: build_abstraction(a, "dense").dense() for a in cfabs.lift(spec).subsystems}
    monkeypatch.setattr(A, "open_direct", refuse)
    res = write_abstraction(spec, tmp_path / "b", format="dense", workers=workers, chunk_bytes=20_000)
    assert res.manifest["io"] == "buffered" and "O_DIRECT unavailable" in res.manifest["io_fallback"]
    assert all(s["io"] == "buffered" and "Invalid argument" in s["io_fallback"] for s in res.manifest["subsystems"])
    ab = load_abstraction(tmp_path / "b")
    for name, ref in refs.items():
        assert ab[name].dense().tobytes() == ref.tobytes()
    with pytest.raises(AbstractionError, match="direct I/O was required"):
        write_abstraction(spec, tmp_path / "c", format="dense", workers=workers, direct_io=True)
    assert not (tmp_path / "c").exists() and not list(tmp_path.glob(".c.*"))
    monkeypatch.undo()
    res = write_abstraction(spec, tmp_path / "e", format="dense", workers=workers, direct_io=False)
    assert res.manifest["io"] == "buffered" and res.manifest["io_fallback"] == "buffered I/O requested"
    assert load_abstraction(tmp_path / "e")["x2"].dense().tobytes() == refs["x2"].tobytes()


def test_a_failing_direct_write_falls_back_per_chunk_and_is_recorded(tmp_path, monkeypatch):
    import errno

    import cfabs.store.npyio as A

    if not _direct_io_works(tmp_path):
        pytest.skip(f"no O_DIRECT on the file system of {tmp_path}")
    real, calls = A.open_direct, []

    def flaky(path):  # the probe of each file succeeds; the third chunk's direct write does not
        calls.append(path)
        if len(calls) == 4:
            raise OSError(errno.EIO, "simulated")
        return real(path)

    spec = parse_spec(LINEAR.replace("state: 0.1,", "state: 0.05,"))
    monkeypatch.setattr(A, "open_direct", flaky)
    res = write_abstraction(spec, tmp_path / "f", format="dense", workers=1, chunk_bytes=20_000)
    subs = {s["name"]: s for s in res.manifest["subsystems"]}
    assert res.manifest["io"] == "buffered" and "O_DIRECT write failed" in res.manifest["io_fallback"]
    assert subs["x1"]["io"] == "buffered" and subs["x2"]["io"] == "direct"
    ab = load_abstraction(tmp_path / "f")
    for aux in cfabs.lift(spec).subsystems:
        assert ab[aux.name].dense().tobytes() == build_abstraction(aux, "dense").dense().tobytes()
