"""Terminal-time reach-avoid (issue 25 item 1): x(T) in the target, outside the avoid set before.

Checked against a path enumeration over every Markov policy and adversary (numpy only), closed forms (a
deterministic shift; x' = u + 0.3ς), the invariant terminal ≤ reach-by-T, both DP backends, and the CLI. Also the
"1 − δ" print of V₀ (item 3) and the objective named in every header (item 4).
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from helpers_cli import invoke
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.stats import norm
from spec_texts import ONE_MEMORYLESS as ONE
from spec_texts import RING3

import cfabs
from cfabs.control.synthesize import synthesize
from cfabs.dp.objectives import Objective, box_cells, reducer, solve
from cfabs.dp.streamed import DenseMDP, reach_avoid_dp, stream_reducer, terminal_reach_avoid_dp
from cfabs.errors import UsageError
from cfabs.spec import parse_spec
from cfabs.store import build_abstraction

SIGMA = 0.3
INPUTS = (-0.3, -0.1, 0.1, 0.3)


def _random_mdp(rng: np.random.Generator, nx: int, nw: int, nu: int) -> np.ndarray:
    """P[x, w, u, x'] with the sink last; rows sum to 1."""
    P = rng.random((nx, nw, nu, nx + 1)) ** 2
    return P / P.sum(axis=-1, keepdims=True)


def _terminal_event(path: tuple[int, ...], target: np.ndarray, avoid: np.ndarray, nx: int) -> bool:
    """x_T in the target, and x_k outside the avoid set and the sink (index nx) for k < T."""
    *before, last = path
    return last < nx and bool(target[last]) and all(x < nx and not avoid[x] for x in before)


def _enumerated(P: np.ndarray, target: np.ndarray, avoid: np.ndarray, T: int) -> np.ndarray:
    """max over Markov policies, min over Markov adversaries, of P(terminal event), by summing over every path.

    No Bellman recursion: every (policy, adversary) pair is a table (t, x) -> input and the event's probability is
    the sum over all paths x_0..x_T of the product of the transition probabilities.
    """
    nx, nw, nu, _ = P.shape
    best = np.zeros(nx)
    pols = list(itertools.product(range(nu), repeat=T * nx))
    advs = list(itertools.product(range(nw), repeat=T * nx))
    for x0 in range(nx):
        vals = []
        for pol in pols:
            worst = 1.0
            for adv in advs:
                total = 0.0
                for rest in itertools.product(range(nx + 1), repeat=T):
                    path = (x0, *rest)
                    if not _terminal_event(path, target, avoid, nx):
                        continue
                    p = 1.0
                    for t in range(T):
                        x = path[t]
                        p *= P[x, adv[t * nx + x], pol[t * nx + x], path[t + 1]]
                    total += p
                worst = min(worst, total)
            vals.append(worst)
        best[x0] = max(vals)
    return best


def test_terminal_against_path_enumeration():
    """A 3-state MDP (sink apart), 2 inputs, 2 adversary inputs: the DP equals the enumerated max-min, T = 1, 2."""
    rng = np.random.default_rng(25)
    P = _random_mdp(rng, 3, 2, 2)
    target = np.array([False, True, True])
    avoid = np.array([True, False, False])
    red = stream_reducer(DenseMDP(P))
    for T in (1, 2):
        _, v = terminal_reach_avoid_dp(red, target, avoid, T)
        np.testing.assert_allclose(v[0], _enumerated(P, target, avoid, T), rtol=0, atol=1e-12)


def test_terminal_against_path_enumeration_one_player_longer():
    """No adversary (n_w = 1), T = 3, a target cell that is also avoided: the avoid set counts before T only."""
    rng = np.random.default_rng(7)
    P = _random_mdp(rng, 3, 1, 2)
    target = np.array([True, False, True])
    avoid = np.array([False, False, True])  # cell 2: avoided before T, a target at T
    _, v = terminal_reach_avoid_dp(stream_reducer(DenseMDP(P)), target, avoid, 3)
    np.testing.assert_allclose(v[0], _enumerated(P, target, avoid, 3), rtol=0, atol=1e-12)


def test_deterministic_shift_closed_form():
    """x' = x + 1 on a line of 8 cells (the last one exits to the sink): W_0(x) = 1 iff x + T ∈ R and x..x+T−1 ∉ A."""
    nx, T = 8, 3
    P = np.zeros((nx, 1, 1, nx + 1))
    for x in range(nx):
        P[x, 0, 0, x + 1] = 1.0  # x = nx − 1 moves into the sink
    target = np.zeros(nx, dtype=bool)
    target[[4, 6]] = True
    avoid = np.zeros(nx, dtype=bool)
    avoid[[2, 6]] = True  # 6: a target at T, avoided before
    _, v = terminal_reach_avoid_dp(stream_reducer(DenseMDP(P)), target, avoid, T)
    closed = [float(x + T < nx and target[x + T] and not avoid[x:x + T].any()) for x in range(nx)]
    np.testing.assert_array_equal(v[0], closed)  # exact: only 0s and 1s are multiplied
    _, reach = reach_avoid_dp(stream_reducer(DenseMDP(P)), target, avoid, T)
    assert reach[0, 4] == 1.0 and v[0, 4] == 0.0  # from 4: in the target now (reach), at 7 at T (terminal: no)
    assert v[0, 3] == 1.0  # from 3: at 6 at T, a target; 6 is avoided before T only


def _mass(u: float, lo: float, hi: float) -> float:
    return float(norm.cdf((hi - u) / SIGMA) - norm.cdf((lo - u) / SIGMA))


@pytest.mark.parametrize("fmt", ["lattice", "dense"])
def test_one_system_closed_form_both_backends(fmt):
    """x' = u + 0.3ς on [−1, 1] (A = 0): W_0(x) = 1_{¬A}(x) · r* · q*^{T−1}, r* = max_u P(x' ∈ R),
    q* = max_u P(x' ∈ [−1, 1] \\ A), for R = cells [0.5, 1] and A = cells [−1, −0.5] (no ε)."""
    spec = parse_spec(ONE)
    a = cfabs.lift(spec).subsystems[0]
    mdp = build_abstraction(a, fmt)
    c = a.state_grid.centres()[:, 0]
    target, avoid = c >= 0.5, c <= -0.5
    r = max(_mass(u, 0.5, 1.0) for u in INPUTS)
    q = max(_mass(u, -0.5, 1.0) for u in INPUTS)
    red, backend = reducer(mdp)
    assert backend == ("lattice" if fmt == "lattice" else "streamed")
    for T in (1, 2, 5):
        _, v = terminal_reach_avoid_dp(red, target, avoid, T)
        np.testing.assert_allclose(v[0], np.where(avoid, 0.0, r * q ** (T - 1)), rtol=0, atol=1e-12)
        s = solve(mdp, Objective(kind="terminal-reach-avoid"), ~avoid, target, avoid, None, T)
        np.testing.assert_allclose(s.value, v, rtol=0, atol=1e-14)
        assert s.backend == backend


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.integers(2, 6), st.integers(1, 3), st.integers(1, 3), st.integers(1, 6))
def test_terminal_at_most_reach_by_T_everywhere(seed, nx, nw, nu, T):
    """{x(T) ∈ R, x(k) ∉ A for k < T} ⊆ {reach R by T before A}: W_t ≤ V_t for every t and state."""
    rng = np.random.default_rng(seed)
    P = _random_mdp(rng, nx, nw, nu)
    target, avoid = rng.random(nx) < 0.4, rng.random(nx) < 0.3
    red = stream_reducer(DenseMDP(P))
    _, w = terminal_reach_avoid_dp(red, target, avoid, T)
    _, v = reach_avoid_dp(red, target, avoid, T)
    assert np.all(w <= v + 1e-12)
    assert np.all((w >= 0) & (w <= 1))


def test_avoid_cells_store_the_min_exit_choice():
    """The terminal value is 0 on avoid cells (before T): the stored ν̂ there is the min-exit one, as for reach-avoid."""
    from cfabs.dp.streamed import min_exit_dp

    spec = parse_spec(ONE)
    mdps = {a.name: build_abstraction(a, "lattice") for a in cfabs.lift(spec).subsystems}
    r = synthesize(spec, mdps, None, objective="terminal-reach-avoid", reach="[0.5, 1]", avoid=["[-1, -0.5]"],
                   horizon=4, epsilon=0.0, guarantee=False)
    g = r.group_of("s")
    pe, _ = min_exit_dp(reducer(mdps["s"])[0], g.policy.shape[1], 4)
    assert (~g.safe_mask).any()
    np.testing.assert_array_equal(g.policy[:, ~g.safe_mask], pe[:, ~g.safe_mask])
    assert r.objective.kind == "terminal-reach-avoid" and r.network_rule == "union bound"


def test_refusals():
    spec = parse_spec(ONE)
    mdps = {a.name: build_abstraction(a, "lattice") for a in cfabs.lift(spec).subsystems}
    with pytest.raises(UsageError, match="finite horizon"):
        synthesize(spec, mdps, None, objective="terminal-reach-avoid", reach="[0.5, 1]", horizon="inf",
                   guarantee=False)
    with pytest.raises(UsageError, match="needs a target"):
        synthesize(spec, mdps, None, objective="terminal-reach-avoid", guarantee=False)
    with pytest.raises(UsageError, match="adversary full"):
        synthesize(spec, mdps, None, objective="terminal-reach-avoid", reach="[0.5, 1]", adversary="safe",
                   guarantee=False)
    with pytest.raises(UsageError, match="finite horizon"):
        solve(mdps["s"], Objective(kind="terminal-reach-avoid", infinite=True), np.ones(20, dtype=bool),
              np.ones(20, dtype=bool), np.zeros(20, dtype=bool), None, 0)


def test_cli_terminal_reach_avoid_on_the_ring(runner, tmp_path):
    """The option end to end: values as the library's DP, guarantee by the reach-avoid route, objective named."""
    spec = tmp_path / "ring.yaml"
    spec.write_text(RING3)
    assert invoke(runner, "abstract", spec, "--out", tmp_path / "m", "--format", "lattice").exit_code == 0
    args = ("synthesize", spec, "--mdps", tmp_path / "m", "--objective", "terminal-reach-avoid", "--reach", "[0, 18]",
            "--avoid", "[19, 20]")
    res = invoke(runner, *args, "--out", tmp_path / "p", "--json")
    assert res.exit_code == 0, res.stdout
    d = json.loads(res.stdout)
    assert d["objective"]["kind"] == "terminal-reach-avoid" and d["objective"]["name"] == "terminal reach-avoid"
    assert "in the target at j = T" in d["objective"]["value"]
    g = d["guarantee"]
    assert g["objective"] == "terminal-reach-avoid" and d["network"]["rule"] == "union bound"
    assert g["route"] == "envelope" and g["envelope_closed_loop"] is not None
    assert g["lower"] == pytest.approx(max(0.0, d["network"]["value"] - g["envelope_closed_loop"]), abs=1e-12)
    # the stored values are the terminal DP on the envelope-shrunk target / grown avoid cells
    lifted = cfabs.lift(parse_spec(RING3))
    a = lifted.subsystems[0]
    w = float(np.max(g["shrink"][a.name]))
    target = box_cells(a.state_grid, [np.array([[0.0, 18.0]])], -w)
    avoid = box_cells(a.state_grid, [np.array([[19.0, 20.0]])], w)
    assert target.any() and avoid.any() and not (target & avoid).any()
    with np.load(tmp_path / "p" / d["subsystems"][a.name]["file"]) as z:
        value = z["value"]
    red, _ = reducer(cfabs.store.load_abstraction(tmp_path / "m")[a.name])
    _, v = terminal_reach_avoid_dp(red, target, avoid, d["horizon"])
    np.testing.assert_allclose(value, v, rtol=0, atol=1e-12)
    res = invoke(runner, *args, "--out", tmp_path / "q")
    assert res.exit_code == 0
    assert "terminal reach-avoid synthesis" in res.stdout and "objective: terminal reach-avoid" in res.stdout
    assert "P(terminal reach-avoid at every jM" in res.stdout
    res = invoke(runner, *args, "--horizon", "inf", "--out", tmp_path / "r")
    assert res.exit_code == 2 and "finite horizon" in res.output


@pytest.mark.parametrize("kind,reach,name", [("safety", None, "safety"), ("min-exit", None, "min-exit"),
                                             ("reach-avoid", "[0.5, 1]", "reach-avoid by T"),
                                             ("terminal-reach-avoid", "[0.5, 1]", "terminal reach-avoid")])
def test_every_header_names_the_objective(runner, tmp_path, kind, reach, name):
    """Item 4: the table's title and the V₀ legend name the objective solved, and so does --json."""
    spec = tmp_path / "one.yaml"
    spec.write_text(ONE)
    assert invoke(runner, "abstract", spec, "--out", tmp_path / "m").exit_code == 0
    args = ["synthesize", spec, "--mdps", tmp_path / "m", "--objective", kind, "--no-guarantee"]
    args += ["--safe", "[-0.8, 0.8]"] if reach is None else ["--reach", reach]
    res = invoke(runner, *args, "--out", tmp_path / "p")
    assert res.exit_code == 0, res.output
    text = " ".join(res.stdout.split())
    assert f"objective: {name}" in text and f"V₀ = {name}:" in text
    assert "worst-case safety probability" not in text or kind == "safety"
    res = invoke(runner, *args, "--out", tmp_path / "q", "--json")
    d = json.loads(res.stdout)
    assert d["objective"]["kind"] == kind and d["objective"]["name"] == name


def test_v0_near_one_prints_its_lowering(runner, tmp_path):
    """Item 3: --horizon inf with the initial cell in the target: V₀ = 1 − T·(n_x+1)·e, printed as "1 − δ" with the
    reason (the row-error correction, not the stopping tolerance: the gap at a target cell is 0)."""
    spec = tmp_path / "one.yaml"
    spec.write_text(ONE)  # initial state 0.05, in the target [-0.5, 0.5]
    assert invoke(runner, "abstract", spec, "--out", tmp_path / "m").exit_code == 0
    args = ("synthesize", spec, "--mdps", tmp_path / "m", "--reach", "[-0.5, 0.5]", "--horizon", "inf",
            "--no-guarantee")
    d = json.loads(invoke(runner, *args, "--out", tmp_path / "p", "--json").stdout)
    s = d["subsystems"]["s"]
    corr = s["error_correction"]
    assert corr > 0 and s["initial_value"] == pytest.approx(1.0 - corr, abs=1e-15)
    assert d["infinite_horizon"]["gap_at_initial_cells"] == 0.0
    res = invoke(runner, *args, "--out", tmp_path / "q")
    text = " ".join(res.stdout.split())
    delta = f"{1.0 - s['initial_value']:.3g}"
    assert f"1 − {delta}" in text
    assert f"V₀ of s = 1 − {delta}: {corr:.3g} is the MDPs' row-error correction" in text
    assert "the initial cell is in the target" in text


def test_the_terminal_guarantee_against_an_independent_simulation(tmp_path):
    """The concrete statement (derivations §17, terminal reach-avoid) checked on the real plant x⁺ = u + 0.3ς,
    simulated here with numpy only (not cfabs's simulator), under the deployed cfabs.Controller: the frequency of
    "x(T) ∈ [-0.2, 0.2], x(k) ∈ (-0.9, 0.9) \\ [0.5, 1] for k < T" must not fall below the printed guarantee
    (4 binomial standard deviations)."""
    from cfabs.certification.search import certify
    from cfabs.store.write import write_abstraction

    cert = certify(parse_spec(ONE))
    assert cert.status == "certified" and cert.check is not None
    spec = cert.check.spec
    write_abstraction(spec, tmp_path / "m", workers=1)
    res = synthesize(spec, tmp_path / "m", "[-0.9, 0.9]", objective="terminal-reach-avoid", reach="[-0.2, 0.2]",
                     avoid=["[0.5, 1.0]"])
    g = res.guarantee
    assert g is not None and g.objective == "terminal-reach-avoid" and 0.05 < g.lower < 1
    res.write(tmp_path / "p")
    ctrl = cfabs.Controller(spec, tmp_path / "p")
    rng = np.random.default_rng(7)
    runs, hits = 2000, 0
    for _ in range(runs):
        x = np.array(spec.initial_state, dtype=float)
        ctrl.reset(x)
        ok = True
        for _k in range(spec.horizon):
            ok &= bool(-0.9 < x[0] < 0.9 and not 0.5 <= x[0] <= 1.0)
            x = np.asarray(ctrl(x), dtype=float).reshape(1) + SIGMA * rng.standard_normal(1)
        hits += ok and bool(-0.2 <= x[0] <= 0.2)
    freq = hits / runs
    assert freq >= g.lower - 4 * np.sqrt(g.lower * (1 - g.lower) / runs), (freq, g.lower)
