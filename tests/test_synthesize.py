"""Tests of ``cfabs synthesize``: the max-min programme against independent computations, Storm, the refined
controller, the policies contract and the CLI."""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import norm
from spec_texts import COUPLED_M2 as LINEAR
from spec_texts import GAIN
from spec_texts import ONE_MEMORYLESS as ONE
from spec_texts import RING3 as RING
from typer.testing import CliRunner

import cfabs
from cfabs.cli.main import app
from cfabs.control.controller import Controller
from cfabs.control.synthesize import noise_independent, synthesize
from cfabs.dp.safety import internal_mask, parse_safe
from cfabs.dp.streamed import safety_dp, stream_q_values
from cfabs.errors import InputError, SynthesisError
from cfabs.guarantee.bound import bound
from cfabs.spec import parse_spec
from cfabs.store import build_abstraction, load_abstraction, write_abstraction
from cfabs.store.policies import read_policies

REPO = Path(__file__).resolve().parents[1]


def _in_memory(spec):
    lifted = cfabs.lift(spec)
    return {a.name: build_abstraction(a) for a in lifted.subsystems}


# ----------------------------------------------------------------------------- the programme


def test_closed_form_constant_input():
    """A = 0, no internal input: V_t = p*^(T−t) on safe cells, p* = max_u P(u + σς ∈ safe cells)."""
    spec = parse_spec(ONE)
    T = 4
    r = synthesize(spec, _in_memory(spec), "[-0.6, 0.8]", horizon=T, epsilon=0.0, guarantee=False)
    g = r.groups[0]
    sigma = 0.3
    us = np.array([-0.3, -0.1, 0.1, 0.3])  # centres of the input cells of width 0.2 on [-0.4, 0.4]
    stay = norm.cdf((0.8 - us) / sigma) - norm.cdf((-0.6 - us) / sigma)  # safe cells = [-0.6, 0.8]
    p_star = stay.max()
    centres = -0.95 + 0.1 * np.arange(20)
    safe = (centres >= -0.6) & (centres <= 0.8)
    for t in range(T + 1):
        np.testing.assert_allclose(g.value[t], np.where(safe, p_star ** (T - t), 0.0), rtol=0, atol=1e-12)
    assert np.all(g.policy[:, safe] == int(np.argmax(stay)))
    np.testing.assert_allclose(g.inputs[:, 0], us, rtol=0, atol=1e-12)
    # the reported value is lowered by T (n_x + 1) e for the MDP's per-entry error bound e (rounding only here)
    e = _in_memory(spec)["s"].error_bound
    assert 0.0 < e < 1e-12 and g.error_correction == pytest.approx(T * 21 * e, rel=1e-12)
    assert r.subsystems["s"].initial_value == pytest.approx(p_star ** T - T * 21 * e, abs=1e-12)
    assert r.network_value == pytest.approx(p_star ** T - T * 21 * e, abs=1e-12)


class _Fake:
    """A dense random MDP with the MDP protocol of cfabs.dp.streamed, streamed one row at a time."""

    format, error_bound, truncation = "dense", 0.0, 0.0

    def __init__(self, P):
        self.P, self.shape = P, P.shape

    def dense(self):
        return self.P

    def q_values(self, v_ext, max_bytes=0):
        return stream_q_values(self, v_ext, max_bytes)

    def blocks(self, max_bytes=0):
        for x in range(self.shape[0]):
            yield x, x + 1, self.P[x:x + 1]


def _brute_force(P, safe, T, w_allowed):
    """max over deterministic Markov policies π(t, x) of min over adversaries σ(t, x) of P(safe at 0..T), per start."""
    nx, nw, nu, _ = P.shape
    ws = np.nonzero(w_allowed)[0]
    best = np.zeros(nx)
    for pi in itertools.product(range(nu), repeat=nx * T):
        pi = np.array(pi).reshape(T, nx)
        worst = np.ones(nx)
        for sg in itertools.product(ws, repeat=nx * T):
            sg = np.array(sg).reshape(T, nx)
            dist = np.diag(safe.astype(float))  # row = start state, mass on safe states only
            for t in range(T):
                step = P[np.arange(nx), sg[t], pi[t], :nx]  # (nx, nx); the sink column is dropped (unsafe)
                dist = (dist @ step) * safe
            worst = np.minimum(worst, dist.sum(axis=1))
        best = np.maximum(best, worst)
    return best


@pytest.mark.parametrize("seed", range(4))
def test_dp_equals_brute_force_max_min(seed):
    rng = np.random.default_rng(seed)
    nx, nw, nu, T = 3, 2, 2, 2
    P = rng.random((nx, nw, nu, nx + 1)) ** 3
    P /= P.sum(axis=-1, keepdims=True)
    safe = rng.random(nx) < 0.8
    safe[0] = True
    w_allowed = np.array([True, seed % 2 == 0])
    policy, value = safety_dp(_Fake(P), safe, T, internal_mask=None if seed % 2 == 0 else w_allowed)
    np.testing.assert_allclose(value[0], _brute_force(P, safe, T, w_allowed), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(value[T], safe.astype(float))


def test_every_format_streamed_from_disk_gives_the_same_values(tmp_path):
    spec = parse_spec(LINEAR)
    ref = synthesize(spec, _in_memory(spec), "[-0.8, 0.8]", guarantee=False)
    for fmt in ("lattice", "dense", "sparse", "prism"):
        write_abstraction(spec, tmp_path / fmt, format=fmt, workers=1)
        # cache_bytes=0: every step streams the MDP from disk, two x-rows per block
        r = synthesize(spec, tmp_path / fmt, "[-0.8, 0.8]", guarantee=False, cache_bytes=0, max_bytes=2 * 8 * 21 * 10 * 5)
        for a, b in zip(ref.groups, r.groups):
            np.testing.assert_allclose(b.value, a.value, rtol=0, atol=1e-12, err_msg=fmt)
        assert r.mdp_manifest_hash is not None


def test_storm_min_over_internal_inputs_equals_value(tmp_path):
    """The synthesized time-varying policy fixed on a time-expanded model: Storm's Pmax of reaching 'unsafe'."""
    stormpy = pytest.importorskip("stormpy", reason="stormpy (optional test dependency) is not installed")
    spec = parse_spec(LINEAR)
    mdps = _in_memory(spec)
    for adversary in ("full", "safe"):
        r = synthesize(spec, mdps, "[-0.8, 0.8]", adversary=adversary, guarantee=False)
        g = r.group_of("x2")
        P = mdps["x2"].dense()
        nx, nw, nu, _ = P.shape
        T = g.horizon
        ws = np.nonzero(g.internal_mask)[0]
        assert 0 < ws.size <= nw and (adversary == "full") == (ws.size == nw)
        sink = (T + 1) * nx
        lines, labels = ["mdp"], ["#DECLARATION", "init unsafe", "#END"]
        for t in range(T + 1):
            for x in range(nx):
                s = t * nx + x
                if not g.safe_mask[x]:
                    lines.append(f"{s} 0 {s} 1")
                    labels.append(f"{s} unsafe" if t else f"{s} init unsafe")
                    continue
                if t == 0:
                    labels.append(f"{s} init")
                if t == T:
                    lines.append(f"{s} 0 {s} 1")
                    continue
                for c, w in enumerate(ws):
                    row = P[x, w, g.policy[t, x]]
                    for xp in np.nonzero(row[:nx] > 0)[0]:
                        lines.append(f"{s} {c} {(t + 1) * nx + xp} {float(row[xp])!r}")
                    if row[nx] > 0:
                        lines.append(f"{s} {c} {sink} {float(row[nx])!r}")
        lines.append(f"{sink} 0 {sink} 1")
        labels.append(f"{sink} unsafe")
        tra, lab = tmp_path / f"{adversary}.tra", tmp_path / f"{adversary}.lab"
        tra.write_text("\n".join(lines) + "\n")
        lab.write_text("\n".join(labels) + "\n")
        model = stormpy.build_model_from_explicit(str(tra), str(lab))
        prop = stormpy.parse_properties(f'Pmax=? [F<={T} "unsafe"]')[0]
        res = stormpy.model_checking(model, prop, only_initial_states=False)
        storm = np.array([1.0 - res.get_value(x) for x in range(nx)])
        np.testing.assert_allclose(storm, g.value[0], rtol=0, atol=1e-9)


def test_restricted_adversary_is_tighter_and_masks_follow_safe_neighbours():
    spec = parse_spec(RING)
    mdps = _in_memory(spec)
    # the eq. (3.4) route: boxes shrunk by the spec's ε = 3
    safe = synthesize(spec, mdps, "[-inf, 20]", adversary="safe", guarantee=False, epsilon=3.0)
    full = synthesize(spec, mdps, "[-inf, 20]", adversary="full", guarantee=False, epsilon=3.0)
    g = safe.groups[0]
    # w_i = x_(i-1) on the exact grid: the adversary's points are the centres of the safe cells (≤ 17)
    pts = cfabs.lift(spec).subsystems[0].internal_grid.points()[:, 0]
    np.testing.assert_array_equal(g.internal_mask, pts <= 17.0)
    assert np.all(g.value >= full.groups[0].value - 1e-15)
    assert len(safe.groups) == 1 and len(safe.groups[0].members) == 3  # identical cells share one policy


def test_internal_mask_nearest_point_cells():
    spec = parse_spec(LINEAR)
    a = cfabs.lift(spec).subsystems[0]
    pts = a.internal_grid.points()[:, 0]
    step = a.internal_grid.steps[0]
    m = internal_mask(a, np.array([[0.0, 0.3]]))
    # point g receives [g − s/2, g + s/2] (ties included); -0.05 touches the box at 0
    expected = (pts + step / 2 >= 0.0 - 1e-12) & (pts - step / 2 <= 0.3 + 1e-12)
    assert expected.tolist() == [False, False, True, True, True, True]
    expected[0] |= pts[0] > 0.3  # end points take everything beyond them
    expected[-1] |= pts[-1] < 0.0
    np.testing.assert_array_equal(m, expected)


# ----------------------------------------------------------------------------- network value and guarantee


def test_network_value_product_or_union_and_guarantee_arithmetic():
    spec = parse_spec(RING)
    mdps = _in_memory(spec)
    assert noise_independent(cfabs.lift(spec)) is True
    r = synthesize(spec, mdps, "[-inf, 20]", epsilon=3.0)  # the eq. (3.4) route
    g = r.groups[0]
    # initial state 10.25 = centre of [10.0, 10.5]: cell 20
    assert 0 <= g.error_correction < 1e-9  # T (n_x + 1) e for the MDP's per-entry error bound e
    v0 = g.value[0, 20] - g.error_correction
    assert all(s.initial_cell == 20 for s in r.subsystems.values())
    assert r.network_rule == "product"
    assert r.network_value == pytest.approx(v0 ** 3, abs=1e-12)
    assert r.union_value == pytest.approx(max(0.0, 1 - 3 * (1 - v0)), abs=1e-12)
    b = bound(spec, 3.0, 6)  # independent call, exit mass built in memory
    assert r.guarantee is not None
    assert r.guarantee.theorem_bound == pytest.approx(b.bound, abs=1e-12)
    assert r.guarantee.lower == pytest.approx(max(0.0, v0 ** 3 - b.bound), abs=1e-12)
    assert r.guarantee.lower_combined == pytest.approx(max(0.0, v0 ** 3 - b.combined_bound), abs=1e-12)
    # abstract safe box is the requested one shrunk by ε = 3
    np.testing.assert_array_equal(g.safe_abstract, [[-np.inf, 17.0]])
    centres = 0.25 + 0.5 * np.arange(40)
    np.testing.assert_array_equal(g.safe_mask, centres <= 17.0)


def test_correlated_noise_uses_the_union_bound():
    spec = parse_spec(LINEAR)
    assert noise_independent(cfabs.lift(spec)) is False
    r = synthesize(spec, _in_memory(spec), "[-0.8, 0.8]", guarantee=False)
    vals = [s.initial_value for s in r.subsystems.values()]
    assert r.network_rule == "union bound"
    assert r.network_value == pytest.approx(max(0.0, 1 - sum(1 - v for v in vals)), abs=1e-12)


def test_failing_certificates_give_no_guarantee():
    spec = parse_spec(LINEAR)  # no certificates
    r = synthesize(spec, _in_memory(spec), "[-0.8, 0.8]", epsilon=0.2)  # the eq. (3.4) route needs certificates
    assert r.guarantee is None
    assert any("no concrete guarantee" in n for n in r.notes)
    # the envelope route (derivations §18.3) needs none: the guarantee is the network value itself
    r = synthesize(spec, _in_memory(spec), "[-0.8, 0.8]")
    assert r.guarantee is not None and r.guarantee.route == "envelope" and r.guarantee.theorem_bound is None
    assert r.guarantee.lower == pytest.approx(r.network_value, abs=0)


# ----------------------------------------------------------------------------- safe sets


def test_parse_safe_forms(tmp_path):
    lifted = cfabs.lift(parse_spec(LINEAR))
    one = parse_safe("[-0.5, inf]", lifted)
    assert set(one) == {"x1", "x2"} and one["x1"].tolist() == [[-0.5, np.inf]]
    f = tmp_path / "safe.json"
    f.write_text(json.dumps({"x1": [[-0.5, 0.5]], "*": [-0.9, 0.9]}))
    per = parse_safe(str(f), lifted)
    assert per["x1"].tolist() == [[-0.5, 0.5]] and per["x2"].tolist() == [[-0.9, 0.9]]
    for bad, msg in (("[1, 0]", "lo < hi"), ("[a, b]", "expected a number"), ("nope.yaml", "neither a box"),
                     ("[[0, 1], [0, 1]]", "1 pair"), ("[0, 1, 2]", "two bounds")):
        with pytest.raises(InputError, match=msg):
            parse_safe(bad, lifted)
    f.write_text(json.dumps({"x1": [0, 1]}))
    with pytest.raises(InputError, match="no safe box for subsystem"):
        parse_safe(str(f), lifted)
    f.write_text(json.dumps({"x9": [0, 1], "*": [0, 1]}))
    with pytest.raises(InputError, match="unknown subsystem"):
        parse_safe(str(f), lifted)


def test_empty_shrunk_box_is_refused():
    spec = parse_spec(ONE)
    with pytest.raises(InputError, match="shrunk by"):
        synthesize(spec, _in_memory(spec), "[0, 0.15]", epsilon=0.1, guarantee=False)


# ----------------------------------------------------------------------------- the refined controller


def test_controller_interface_and_coupled_abstract_state():
    spec = parse_spec(GAIN.replace("@K@", "-0.3"))
    r = synthesize(spec, _in_memory(spec), "[-0.8, 0.8]", epsilon=0.0, guarantee=False)
    g = r.groups[0]
    ctrl = Controller(spec, r)
    x0 = np.array([0.07])
    ctrl.reset(x0)
    xh0 = np.array([0.05])  # centre of [0.0, 0.1]
    np.testing.assert_allclose(ctrl.x_hat, xh0, atol=1e-15)
    nu0 = ctrl(x0)
    nu_hat0 = g.inputs[g.policy[0, 10], 0]
    np.testing.assert_allclose(nu0, [-0.3 * (0.07 - 0.05) + nu_hat0], atol=1e-15)  # Eq_2555
    # concrete step with a known noise sample
    x1 = 0.5 * x0 + nu0 + 0.2 * 0.37
    ctrl(x1)
    # x̂1 = Π(0.5 x̂0 + ν̂0 + ς̃) with ς̃ = x1 − 0.5 x0 − ν0 = x1 − (A + BK)(x0 − x̂0) − ν̂0 + ν̂0
    e0 = x0 - xh0
    expected = np.floor((x1 - (0.5 - 0.3) * e0 + 1.0) / 0.1) * 0.1 - 1.0 + 0.05
    np.testing.assert_allclose(ctrl.x_hat, expected, atol=1e-12)
    assert ctrl.step == 2 and not ctrl.in_sink.any()
    ctrl(x1)
    with pytest.raises(SynthesisError, match="outside the synthesized horizon"):
        ctrl(x1)


def test_controller_schedule_and_policies_from_disk(tmp_path):
    spec = parse_spec(LINEAR)
    r = synthesize(spec, _in_memory(spec), "[-0.8, 0.8]", guarantee=False)
    r.write(tmp_path / "pol")
    ctrl = Controller(spec, tmp_path / "pol")
    assert ctrl.M == 2
    nu = ctrl(spec.initial_state)
    sched = ctrl.schedule(nu)
    assert sched.shape == (2, 1) and sched[0, 0] == 0.0 and sched[1, 0] == nu[0]
    other = parse_spec(LINEAR.replace("name: small-linear", "name: other"))
    with pytest.raises(InputError, match="another spec"):
        Controller(other, tmp_path / "pol")


# ----------------------------------------------------------------------------- output and CLI


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("syn")
    spec = d / "spec.yaml"
    spec.write_text(LINEAR)
    write_abstraction(parse_spec(LINEAR, source=spec), d / "mdps", workers=1)
    return d, spec


def test_cli_writes_the_policies_contract(built, tmp_path):
    d, spec = built
    out = tmp_path / "pol"
    res = CliRunner().invoke(app, ["synthesize", str(spec), "--mdps", str(d / "mdps"), "--safe", "[-0.8,0.8]",
                                   "--out", str(out), "--json", "--epsilon", "0.2"])
    assert res.exit_code == 0, res.output
    printed = json.loads(res.stdout)
    man = json.loads((out / "manifest.json").read_text())
    assert printed["spec_hash"] == man["spec_hash"] == parse_spec(LINEAR, source=spec).text_hash
    import hashlib

    assert man["mdp_manifest_hash"] == hashlib.sha256((d / "mdps" / "manifest.json").read_bytes()).hexdigest()
    assert man["horizon"] == 4 and set(man["safe"]) == {"x1", "x2"} and man["spec_name"] == "small-linear"
    ab = load_abstraction(d / "mdps")
    for name, e in man["subsystems"].items():
        with np.load(out / e["file"]) as z:
            nx, nw, nu, _ = ab[name].shape
            assert z["policy"].shape == (4, nx) and np.issubdtype(z["policy"].dtype, np.integer)
            assert z["inputs"].shape[0] == nu and z["value"].shape == (5, nx)
            centres = ab[name].states[:, 0]
            np.testing.assert_array_equal(z["value"][4], ((centres >= -0.6) & (centres <= 0.6)).astype(float))
    assert not list(tmp_path.glob(".pol.tmp-*"))
    ps = read_policies(out, parse_spec(LINEAR, source=spec), d / "mdps")
    assert set(ps.policy) == {"x1", "x2"}
    # exists without --force: exit 2 (a usage error, as in certify and abstract; issue 22); with --force replaced
    res = CliRunner().invoke(app, ["synthesize", str(spec), "--mdps", str(d / "mdps"), "--safe", "[-0.8,0.8]", "--out", str(out)])
    assert res.exit_code == 2 and "--force" in res.output


def test_cli_hash_mismatch_is_an_error(built, tmp_path):
    d, spec = built
    other = tmp_path / "other.yaml"
    other.write_text(LINEAR.replace("R: 0.3\n    sets: {state: [[-1.0, 1.0]], input", "R: 0.25\n    sets: {state: [[-1.0, 1.0]], input"))
    res = CliRunner().invoke(app, ["synthesize", str(other), "--mdps", str(d / "mdps"), "--safe", "[-0.8,0.8]",
                                   "--out", str(tmp_path / "pol")])
    assert res.exit_code == 2 and "another spec" in res.output
    assert not (tmp_path / "pol").exists()
    # policies checked against other MDPs
    out = tmp_path / "p2"
    synthesize(parse_spec(LINEAR, source=spec), d / "mdps", "[-0.8,0.8]", guarantee=False).write(out)
    m2 = tmp_path / "m2"
    write_abstraction(parse_spec(LINEAR, source=spec), m2, workers=1, format="dense")
    with pytest.raises(InputError, match="other MDPs"):
        read_policies(out, parse_spec(LINEAR, source=spec), m2)


@pytest.mark.parametrize("safe,msg", [("[1,0]", "lo < hi"), ("[x,1]", "expected a number"), ("missing.yaml", "neither a box"),
                                      ("[-0.1,0.1]", "shrunk by")])
def test_cli_bad_safe_exits_2(built, tmp_path, safe, msg):
    d, spec = built
    res = CliRunner().invoke(app, ["synthesize", str(spec), "--mdps", str(d / "mdps"), "--safe", safe, "--out", str(tmp_path / "p")])
    assert res.exit_code == 2, res.output
    assert msg in res.output
    assert not (tmp_path / "p").exists()


def test_cli_plot(built, tmp_path):
    pytest.importorskip("matplotlib")
    d, spec = built
    res = CliRunner().invoke(app, ["synthesize", str(spec), "--mdps", str(d / "mdps"), "--safe", "[-0.8,0.8]",
                                   "--out", str(tmp_path / "p"), "--plot", str(tmp_path / "plots"), "--epsilon", "0.2"])
    assert res.exit_code == 0, res.output
    pngs = sorted((tmp_path / "plots").glob("*.png"))
    assert len(pngs) == 2 and all(p.read_bytes()[:4] == b"\x89PNG" for p in pngs)
    assert "network lower bound" in res.output


def test_write_is_atomic_on_failure(tmp_path, monkeypatch):
    spec = parse_spec(ONE)
    r = synthesize(spec, _in_memory(spec), "[-0.6, 0.8]", epsilon=0.0, guarantee=False)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError):
        r.write(tmp_path / "pol")
    assert not (tmp_path / "pol").exists() and not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- the traffic ring (timing target)


@pytest.mark.slow
def test_traffic_ring_coarse_under_60_seconds(tmp_path):
    spec = cfabs.load_spec(REPO / "specs" / "traffic-ring-50-coarse.yaml")
    write_abstraction(spec, tmp_path / "mdps", workers=1)
    t0 = time.perf_counter()
    r = synthesize(spec, tmp_path / "mdps", "[-inf, 20]")
    seconds = time.perf_counter() - t0
    assert seconds < 60
    assert len(r.groups) == 1 and len(r.groups[0].members) == 50
    assert r.guarantee is not None and not r.guarantee.vacuous


@pytest.mark.parametrize("M", [1, 2, 3])
def test_noise_independence_matches_the_dense_covariance(M):
    """The sparse test against the dense covariance Σ_n (Φ^n R̄)(Φ^n R̄)ᵀ and its correlations between subsystems."""
    for text in (RING, LINEAR):
        spec = parse_spec(text.replace("M: 1", f"M: {M}").replace("M: 2", f"M: {M}"))
        lifted = cfabs.lift(spec)
        cov = sum(m @ m.T for m in lifted.noise_maps())
        xo = lifted.state_offsets
        own = np.repeat(np.arange(len(xo) - 1), np.diff(xo))
        d = np.sqrt(np.diag(cov))
        corr = np.abs(cov) / np.outer(d, d)
        expected = bool(np.max(np.where(own[:, None] != own[None, :], corr, 0.0)) <= 1e-12)
        assert noise_independent(lifted) is expected
