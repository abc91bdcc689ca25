"""Write -> parse round trip of certified specs, and parsing invariants under hypothesis (issue 10).

The round trip compares every array bit for bit (``np.array_equal``): the writer
must emit full float precision in a form PyYAML reads back as floats. The
invariants compare the parsed spec with the data it came from, entry by entry.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from conftest import SpecKit, dump_yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cfabs
from cfabs.spec import Certificate, Network, dump_spec, load_spec, parse_spec, write_spec_atomic

SPECS = Path(__file__).resolve().parents[1] / "specs"

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
positive = st.floats(min_value=1e-300, max_value=1e300, allow_nan=False)


def _with_certificates(spec: cfabs.Spec, values: list[float], kappa: float, pi: float) -> cfabs.Spec:
    """Every subsystem gets a certificate whose entries are drawn from ``values`` (cycled)."""
    it = iter(values * 100)
    subs = []
    for s in spec.subsystems:
        n, p = s.n, (s.p if spec.model.M == 1 else s.n)

        def mat(r: int, c: int) -> np.ndarray:
            return np.array([[next(it) for _ in range(c)] for _ in range(r)])

        sym = mat(n, n)
        c = Certificate(Mtilde=sym @ sym.T + np.eye(n), K=mat(s.m, n) if s.m else None, kappa_hat=kappa, pi=pi,
                        X11=np.eye(p) * next(it), X12=mat(p, n), X22=np.eye(n) * next(it))
        subs.append(s.model_copy(update={"certificate": c}))
    model = spec.model.model_copy(update={"network": Network(mu=[1.0 + i for i in range(len(subs))], mu_bar=0.5)})
    return cfabs.Spec(model=model, subsystems=subs, origin=list(spec.origin), G=spec.G, initial_state=spec.initial_state,
                      source=spec.source, text_hash=spec.text_hash, source_map=spec.source_map)


def _assert_same_certificates(a: cfabs.Spec, b: cfabs.Spec) -> None:
    assert [s.name for s in a.subsystems] == [s.name for s in b.subsystems]
    for x, y in zip(a.subsystems, b.subsystems):
        cx, cy = x.certificate, y.certificate
        assert cx is not None and cy is not None
        for key in ("Mtilde", "K", "X11", "X12", "X22"):
            u, v = getattr(cx, key), getattr(cy, key)
            assert (u is None and v is None) or np.array_equal(u, v), (x.name, key, u, v)
        assert (cx.kappa_hat, cx.pi) == (cy.kappa_hat, cy.pi)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(values=st.lists(finite.filter(lambda v: abs(v) < 1e150), min_size=1, max_size=12),
       kappa=st.floats(min_value=1e-12, max_value=1 - 1e-12), pi=positive)
def test_write_parse_round_trip_is_exact(tmp_path_factory, values, kappa, pi):
    src = SPECS / "case1-small-noise.yaml"
    spec = load_spec(src)
    certified = _with_certificates(spec, values, kappa, pi)
    out = write_spec_atomic(certified, tmp_path_factory.mktemp("rt") / "c.yaml", lambda p: load_spec(p))
    back = load_spec(out)
    _assert_same_certificates(back, certified)
    assert back.model.network == certified.model.network and back.model.M == spec.model.M
    assert np.array_equal(back.G, spec.G) and np.array_equal(back.initial_state, spec.initial_state)


def test_replicas_with_different_certificates_are_split(tmp_path):
    spec = load_spec(SPECS / "traffic-ring-50-coarse.yaml")
    certified = _with_certificates(spec, [0.1 * k for k in range(1, 8)], 0.5, 1.5)
    text = dump_spec(certified, tmp_path)
    back = parse_spec(text, source=tmp_path / "x.yaml")
    assert back.N == 50 and len(back.model.subsystems) == 50 and back.origin == list(range(50))
    _assert_same_certificates(back, certified)


# --- parsing invariants --------------------------------------------------------------------------------

box_lo = st.integers(min_value=-8, max_value=8).map(float)
width_steps = st.integers(min_value=1, max_value=16)


@st.composite
def scalar_networks(draw: st.DrawFn) -> dict:
    """Valid specs of N scalar subsystems (some replicated) with dense coupling and random data."""
    d = SpecKit.base()
    k = draw(st.integers(min_value=1, max_value=3))
    counts = [draw(st.integers(min_value=1, max_value=4)) for _ in range(k)]
    subs = []
    for j, c in enumerate(counts):
        lo = draw(box_lo)
        cells = draw(width_steps)
        w = draw(st.sampled_from([0.25, 0.5, 1.0]))
        subs.append({"name": f"s{j}", "count": c, "A": draw(finite.filter(lambda v: abs(v) < 1e6)),
                     "D": draw(finite.filter(lambda v: abs(v) < 1e6)), "R": draw(positive.filter(lambda v: v < 1e6)),
                     "sets": {"state": [[lo, lo + cells * w]]}, "grid": {"state": w, "internal": "exact"}})
    N = sum(counts)
    G = [[draw(st.sampled_from([0.0, 0.5, -1.0, 2.0])) for _ in range(N)] for _ in range(N)]
    x0 = []
    for s, c in zip(subs, counts):
        (lo, hi), = s["sets"]["state"]
        x0 += [lo + draw(st.floats(min_value=0.0, max_value=1.0)) * (hi - lo) for _ in range(c)]
    d.update(subsystems=subs, coupling={"G": G}, M=1, horizon=draw(st.integers(1, 1000)), epsilon=draw(positive),
             initial_state=x0)
    d.pop("network")
    return d


@settings(max_examples=60, deadline=None)
@given(scalar_networks())
def test_parse_invariants(d):
    spec = parse_spec(dump_yaml(d), source="h.yaml")
    counts = [s["count"] for s in d["subsystems"]]
    assert spec.N == sum(counts) and spec.origin == [k for k, c in enumerate(counts) for _ in range(c)]
    names = [s.name for s in spec.subsystems]
    assert len(set(names)) == len(names)
    for i, s in enumerate(spec.subsystems):
        raw = d["subsystems"][spec.origin[i]]
        assert s.A[0, 0] == raw["A"] and s.R[0, 0] == raw["R"] and s.count == 1
        assert np.array_equal(s.sets.state, np.array(raw["sets"]["state"]))
    assert np.array_equal(spec.G, np.array(d["coupling"]["G"]))
    assert np.array_equal(spec.initial_state, np.array(d["initial_state"]))
    assert spec.horizon == d["horizon"] and spec.epsilon == d["epsilon"]
    # the text hash is a function of the text only, and the source map points at real keys
    assert spec.text_hash == parse_spec(dump_yaml(d)).text_hash
    line, col = spec.source_map.locate(("coupling", "G"))
    assert line is not None and dump_yaml(d).splitlines()[line - 1][col - 1] == "["


@settings(max_examples=60, deadline=None)
@given(scalar_networks(), st.sampled_from(["A", "R", "epsilon", "horizon", "initial_state"]),
       st.one_of(st.text(max_size=5), st.booleans(), st.none(), st.just(math.nan)))
def test_one_bad_field_is_one_located_issue(d, key, bad):
    target = d if key in ("epsilon", "horizon", "initial_state") else d["subsystems"][0]
    target[key] = bad
    text = dump_yaml(d)
    try:
        parse_spec(text, source="h.yaml")
    except cfabs.SpecError as exc:
        assert exc.issues and all(i.line is not None for i in exc.issues)
        assert any(key in i.path for i in exc.issues), [i.format() for i in exc.issues]
    else:
        raise AssertionError(f"{key}: {bad!r} was accepted")
