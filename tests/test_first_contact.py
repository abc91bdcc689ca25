"""Issue 24 (first contact): what a new user reads — every group member named, κ's told apart, grid pitfalls,
hints that point the right way, no raw Python in summaries."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers_cli import invoke
from hypothesis import given
from hypothesis import strategies as st

from cfabs.conditions.pitfalls import centre_offset, grid_hints, width_with_centre
from cfabs.network.grid import box_grid, input_points_from_width
from cfabs.network.lift import lift
from cfabs.report.members import describe_members
from cfabs.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]


# --- item 3: groups that hide subsystems ------------------------------------------------------------------------


def _expand(text: str) -> set[str]:
    """The names a described group stands for, re-derived from the text alone (an independent reading)."""
    out: set[str] = set()
    for piece in re.split(r", (?![^(]*\))(?!…)", text):
        m = re.fullmatch(r"(\D+)(\d+)–\1(\d+)", piece)
        if m:
            out |= {f"{m.group(1)}{k}" for k in range(int(m.group(2)), int(m.group(3)) + 1)}
        else:
            out.add(piece)
    return out


def test_members_name_every_subsystem_of_a_consecutive_run_and_a_pair():
    assert describe_members(["room1", "room6"]) == "room1, room6"
    assert describe_members([f"room{k}" for k in range(2, 6)]) == "room2–room5"
    assert _expand(describe_members(["a", "room3", "room4", "room5", "b"])) == {"a", "room3", "room4", "room5", "b"}


def test_members_arithmetic_run_states_its_step():
    text = describe_members([f"room{k}" for k in range(3, 199, 3)])
    assert text == "room3, room6, …, room198 (every 3rd)"


def test_members_past_the_limit_counts_what_is_not_shown():
    names = [f"r{k}" for k in range(0, 60, 2) if k % 3]  # no run of three with one step
    text = describe_members(names, limit=4)
    shown = text.split(", … and ")[0].split(", ")
    assert len(shown) == 4 and text.endswith(f"and {len(names) - 4} more")


@given(st.lists(st.integers(0, 40), min_size=1, max_size=25, unique=True))
def test_members_of_increasing_numbered_names_cover_exactly_those_names(nums):
    names = [f"room{k}" for k in sorted(nums)]
    text = describe_members(names, limit=10_000)
    covered: set[str] = set()
    pieces = re.findall(r"room\d+, room\d+, …, room\d+ \(every \w+\)|room\d+–room\d+|room\d+", text)
    assert ", ".join(pieces) == text
    for piece in pieces:
        m = re.fullmatch(r"room(\d+), room(\d+), …, room(\d+) \(every \w+\)", piece)
        if m:
            a, b, c = (int(g) for g in m.groups())
            covered |= {f"room{k}" for k in range(a, c + 1, b - a)}
            continue
        m = re.fullmatch(r"room(\d+)–room(\d+)", piece)
        covered |= ({f"room{k}" for k in range(int(m.group(1)), int(m.group(2)) + 1)} if m else {piece})
    assert covered == set(names)


def test_lift_of_six_rooms_names_every_room(runner):
    res = invoke(runner, "lift", ROOT / "specs" / "building-6.yaml")
    assert res.exit_code == 0, res.output
    for k in range(1, 7):
        assert re.search(rf"\broom{k}\b", res.output), (k, res.output)
    assert "6 subsystems in 3 rows" in res.output
    assert "room1, room6 (2)" in res.output  # the two end rooms share one row, and it says so


def test_lift_of_200_rooms_counts_every_member(runner):
    res = invoke(runner, "lift", ROOT / "specs" / "building-200.yaml")
    assert res.exit_code == 0, res.output
    counts = [int(c) for c in re.findall(r"\((\d+)\)\s*$", res.output, flags=re.M)]
    singles = len(re.findall(r"^  room\d+\s*$", res.output, flags=re.M))
    assert sum(counts) + singles == 200, res.output


def test_spec_errors_name_the_subsystem(tmp_path, runner):
    data = yaml.safe_load((ROOT / "specs" / "building-6.yaml").read_text())
    data["subsystems"][3]["colour"] = "red"
    (tmp_path / "building-6-G.mtx").write_text((ROOT / "specs" / "building-6-G.mtx").read_text())
    bad = tmp_path / "b.yaml"
    bad.write_text(yaml.safe_dump(data, sort_keys=False))
    res = invoke(runner, "check", bad)
    assert res.exit_code == 2
    name = data["subsystems"][3]["name"]
    assert re.search(rf"subsystems\[3\]\.colour: unknown key 'colour'.*\(subsystem '{name}'\)", res.output), res.output


A_WRONG = """\
version: 1
name: shapes
M: 1
horizon: 5
epsilon: 0.5
initial_state: 0.0
subsystems:
  - name: x1
    A: [[0.5, 0.1], [0.0, 0.5]]
    D: [[0.1]]
    R: [[0.05]]
    sets:
      state: [[-1.0, 1.0]]
    grid:
      state: 0.05
      internal: 0.01
coupling:
  G: [[0.1]]
"""


def test_a_wrong_A_is_blamed_on_A_not_on_D_R_and_sets(tmp_path, runner):
    p = tmp_path / "shapes.yaml"
    p.write_text(A_WRONG)
    res = invoke(runner, "check", p)
    assert res.exit_code == 2
    assert "1 problem(s)" in res.output, res.output
    assert "subsystems[0].A: A is 2x2, but R, sets.state, D all describe n = 1 state(s): expected A to be 1x1" in res.output


# --- item 6: grid pitfalls ---------------------------------------------------------------------------------------

PIT = """\
version: 1
name: pit
M: 1
horizon: 5
epsilon: 0.5
initial_state: 0.0
subsystems:
  - name: x1
    A: [[0.5]]
    B: [[1.0]]
    D: [[0.1]]
    R: [[0.05]]
    sets:
      state: [[-1.0, 1.0]]
      input: [[-0.2, 0.2]]
    grid:
      state: {state}
      input: {input}
      internal: 0.01
coupling:
  G: [[0.1]]
"""


def _pit(tmp_path: Path, state: float, input_: float) -> Path:
    p = tmp_path / "pit.yaml"
    p.write_text(PIT.format(state=state, input=input_))
    return p


def test_check_warns_of_no_zero_input_and_an_initial_state_on_a_cell_edge(tmp_path, runner):
    res = invoke(runner, "check", _pit(tmp_path, 0.05, 0.1))
    assert res.exit_code == 1  # no certificate: the hints change no verdict
    out = " ".join(res.output.split())
    assert "x1: grid.input: the input grid (width 0.1 on [-0.2, 0.2], axis 0) has no zero input" in out
    assert "grid.input 0.08 (5 cells) or sets.input [-0.15, 0.15] with width 0.1 contains 0" in out
    assert "the initial state 0 (axis 0) is 0.025 from its cell's centre (on a cell edge)" in out
    assert "grid.state 0.08 (25 cells) or sets.state [-1.025, 1.025] with width 0.05 puts it on a centre" in out


def test_the_offered_grids_do_contain_the_point(tmp_path):
    """The offered widths, applied, leave no hint: checked by re-lifting the corrected spec."""
    spec = load_spec(_pit(tmp_path, 0.08, 0.08))
    assert grid_hints(spec, lift(spec)) == []
    inputs = lift(spec).subsystems[0].inputs.ravel()
    assert 0.0 in inputs.tolist()  # exactly zero, not 2.8e-17


def test_no_hint_when_the_grid_is_right(tmp_path, runner):
    res = invoke(runner, "check", _pit(tmp_path, 0.08, 0.08))
    assert "hint:" not in res.output


@given(st.integers(1, 60), st.floats(0.1, 10.0), st.floats(-5.0, 5.0))
def test_width_with_centre_puts_the_point_on_a_centre_of_a_grid_that_divides_the_box(count, span, lo):
    point = lo + span * 0.37
    w = width_with_centre(point, lo, lo + span, count)
    if w is None:
        return
    n = span / w
    assert abs(n - round(n)) < 1e-9 * n
    centres = lo + (np.arange(round(n)) + 0.5) * w
    assert np.min(np.abs(centres - point)) <= 1e-8 * max(1.0, span)
    assert centre_offset(point, lo, w) <= 1e-9


@given(st.integers(1, 41), st.floats(0.01, 5.0))
def test_representative_inputs_are_the_cell_centres_and_the_middle_one_is_zero(n, h):
    box = np.array([[-h, h]])
    pts = input_points_from_width(box, np.array([2 * h / n])).ravel()
    np.testing.assert_allclose(pts, box_grid(box, np.array([2 * h / n])).centres().ravel(), rtol=0, atol=1e-12 * h)
    if n % 2:
        assert pts[n // 2] == 0.0


# --- items 2, 7, 9: certify's summary ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def six_rooms_certified(tmp_path_factory):
    from typer.testing import CliRunner

    tmp = tmp_path_factory.mktemp("six")
    data = yaml.safe_load((ROOT / "specs" / "building-6.yaml").read_text())
    for s in data["subsystems"]:
        s.pop("certificate", None)
    data.pop("network", None)
    (tmp / "building-6-G.mtx").write_text((ROOT / "specs" / "building-6-G.mtx").read_text())
    src = tmp / "b6.yaml"
    src.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp / "b6-certified.yaml"
    res = invoke(CliRunner(), "certify", src, "--out", out)
    return res, src, out


def test_certify_summary_names_pi_by_every_member_and_prints_no_python(six_rooms_certified):
    res, _, _ = six_rooms_certified
    assert res.exit_code == 0, res.output
    out = " ".join(res.output.split())
    pi_line = next(line for line in res.output.splitlines() if "π (S-procedure" in line)
    for k in range(1, 7):
        assert re.search(rf"\broom{k}\b", pi_line), pi_line
    for raw in ("None", "False", "True", "{'", "'}"):
        assert raw not in out, (raw, out)
    assert "κ̂ = " in out and "κ_i = 1 − κ̂" in out  # the certificate's factor and the decrease rate, told apart


def test_certify_vacuity_hint_names_the_certified_file_and_the_eps_trade_off(six_rooms_certified):
    res, src, out = six_rooms_certified
    text = " ".join(res.output.split())
    if "vacuous: the theorem's bound" not in text:
        pytest.skip("the eq. (3.4) bound is not vacuous here")
    assert f"cfabs bound {out}" in text and f"cfabs bound {src} " not in text
    assert "or increase ε" not in text
    assert "shrinks by ε" in text


UNBOUNDED = """\
version: 1
name: unb
M: 1
horizon: 5
epsilon: 0.5
initial_state: 0.0
subsystems:
  - name: x1
    A: [[0.5]]
    R: [[0.05]]
    sets:
      state: [[-1.0, 1.0], [-.inf, .inf]]
    grid:
      state: 0.05
"""


def test_an_unbounded_state_axis_is_refused_with_how_to_write_it(tmp_path, runner):
    """Issue 25: say how to write a free axis (a box wide enough, with the exit mass it costs)."""
    p = tmp_path / "unb.yaml"
    p.write_text(UNBOUNDED)
    res = invoke(runner, "check", p)
    assert res.exit_code == 2
    out = " ".join(res.output.split())
    assert "unb.yaml:12:14: subsystems[0].sets.state: dimension 1: bounds must be finite" in out
    assert "write a box wide enough" in out and "exit mass that box costs" in out and "[-inf, inf]" in out


UNSTABLE_ROOM = """\
version: 1
name: unst
M: 1
horizon: 5
epsilon: 0.5
initial_state: 0.0
subsystems:
  - name: room1
    A: 1.05
    D: 0.05
    R: 0.05
    sets: {state: [[-1.0, 1.0]]}
    grid: {state: 0.05, internal: exact}
  - name: room2
    A: 0.6
    D: 0.05
    R: 0.05
    sets: {state: [[-1.0, 1.0]]}
    grid: {state: 0.05, internal: exact}
coupling:
  G: [[0, 1], [1, 0]]
"""


def test_certify_does_not_send_an_uncontrolled_unstable_room_to_m_auto(tmp_path, runner):
    """Issue 24 item 7: (Φ^M)_11 = 1.05^M + O(0.05²) stays above 1 for every M ≤ 10 (checked here by hand), so
    'try M: auto' would send the user through ten failing searches."""
    Phi = np.array([[1.05, 0.05], [0.05, 0.6]])
    assert all(abs(np.linalg.matrix_power(Phi, m)[0, 0]) >= 1 for m in range(1, 11))
    p = tmp_path / "unst.yaml"
    p.write_text(UNSTABLE_ROOM)
    res = invoke(runner, "certify", p, "--out", tmp_path / "c.yaml")
    assert res.exit_code == 1
    out = " ".join(res.output.split())
    assert "room1: Ã = 1.05 is not Schur" in out and "no M ≤ 10 helps" in out and "try M: auto" not in out


def test_certify_names_the_m_that_makes_a_room_stabilisable(tmp_path, runner):
    """Case study 1 at M = 1: s1, s2 are unstable alone; the coupling damps them over M = 2 steps (the paper)."""
    data = yaml.safe_load((ROOT / "specs" / "case1-unstabilizable.yaml").read_text())
    for s in data["subsystems"]:
        s.pop("certificate", None)
    data.pop("network", None)
    data["M"] = 1
    p = tmp_path / "c1.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    net = lift(load_spec(p), M=1)
    Phi2 = np.linalg.matrix_power(net.Phi, 2)  # independent: the dense Φ² of the whole network
    assert abs(Phi2[0, 0]) < 1 <= abs(net.subsystems[0].A[0, 0])  # M = 1 keeps A_1 (convention 2); M = 2: (Φ²)_11
    res = invoke(runner, "certify", p, "--out", tmp_path / "c.yaml")
    assert res.exit_code == 1
    assert "M = 2 makes it stabilisable" in " ".join(res.output.split())


def test_simulate_names_the_disturbance_sequence_it_plays(tmp_path, runner):
    """Issue 24 item 9: with a disturbance, simulate says which sequence the runs play."""
    single = (ROOT / "specs" / "single-system.yaml").read_text()
    spec = tmp_path / "d.yaml"
    spec.write_text(single.replace("    R: [[0.05", "    disturbance: {gain: [[1.0], [1.0]], set: [[-0.05, 0.05]], "
                                                    "grid: 0.05}\n    R: [[0.05"))
    res = invoke(runner, "simulate", spec, "--runs", "200")
    out = " ".join(res.output.split())
    assert "disturbance d(k) of" in out and "uniformly from its disturbance set" in out, out
    plain = invoke(runner, "simulate", ROOT / "specs" / "single-system.yaml", "--runs", "200")
    assert "disturbance d(k)" not in plain.output


def test_bound_names_eps_and_the_network_rate(runner):
    """Issue 24 item 2: ε is one norm over every subsystem's state; κ is the network's rate, not a κ̂."""
    res = invoke(runner, "bound", ROOT / "specs" / "traffic-ring-50.yaml")
    out = " ".join(res.output.split())
    assert "(‖x − x̂‖ over all 50 subsystems' states together)" in out
    assert "κ (network rate, (1 − μ̄)·min_i κ_i)" in out and "κ̂ (network" not in out


def test_synthesize_says_an_unbounded_safe_box_constrains_nothing(tmp_path, runner):
    """A safe set ℝⁿ gives a sound but meaningless 'guarantee' (the probability of staying on the grid): say so."""
    spec = ROOT / "specs" / "building-6.yaml"
    assert invoke(runner, "abstract", spec, "--out", tmp_path / "m").exit_code == 0
    res = invoke(runner, "synthesize", spec, "--mdps", tmp_path / "m", "--safe", "[-inf,inf]", "--out", tmp_path / "p")
    out = " ".join(res.output.split())
    assert "the safe box of room1–room6 is unbounded on every axis: it constrains nothing" in out, out
    res = invoke(runner, "synthesize", spec, "--mdps", tmp_path / "m", "--safe", "[-0.8,0.8]", "--out", tmp_path / "q")
    assert "unbounded on every axis" not in res.output


def test_check_prints_no_float_noise_for_a_zero_margin(runner):
    """The traffic ring's printed certificate has local margin 0 exactly (docs/benchmarks.md); in floats it is
    ~5.6e-17, which the table shows as ≈ 0 (and --json keeps)."""
    res = invoke(runner, "check", ROOT / "specs" / "traffic-ring-50.yaml")
    assert res.exit_code == 0
    assert "≈ 0" in res.output and "e-17" not in res.output and "e-16" not in res.output
    js = invoke(runner, "check", ROOT / "specs" / "traffic-ring-50.yaml", "--json")
    import json

    margin = json.loads(js.output)["subsystems"][0]["local_lmi"]["margin"]
    assert abs(margin) < 1e-12
