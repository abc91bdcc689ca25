"""A controller to deploy (issue 24 item 4): clipping to U and what it does to the guarantee, the JSON table and the C
header of ``cfabs export``, and the command itself.

The clipped input and the clip condition are recomputed here from the policy tables and from the closed-form
envelope of a scalar loop; the C header is compiled (skipped without ``cc``) and run against ``Controller`` on
random states and along a closed-loop run; the standard-library reader of docs/controller.md is run on a spec
with a 2-D subsystem, a nonlinearity, a coupling and active clipping.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import REPO
from helpers_cli import invoke
from spec_texts import GAIN, STORE_M2

import cfabs
from cfabs.control.controller import Controller
from cfabs.control.export import c_header, controller_table, export_controller
from cfabs.control.synthesize import synthesize
from cfabs.errors import OutputExistsError, UsageError
from cfabs.store import build_abstraction

#: a 2-D subsystem with K (1 x 2) and a constant, a nonlinear one with a large K (clipping acts), one without
#: input; coupled through a G that is not a permutation
MIXED = """
version: 1
name: mixed
M: 1
horizon: 4
epsilon: 0.5
initial_state: [0.02, -0.03, 0.3, -0.2]
subsystems:
  - name: p
    A: [[0.6, 0.1], [0.0, 0.5]]
    B: [[1.0], [0.5]]
    D: [[0.1], [0.0]]
    c: [0.05, -0.02]
    R: [[0.05, 0.0], [0.0, 0.05]]
    sets: {state: [[-1.0, 1.0], [-1.0, 1.0]], input: [[-0.2, 0.2]], internal: [[-1.0, 1.0]]}
    grid: {state: 0.1, input: 0.1, internal: 0.25}
    certificate: {Mtilde: [[1.0, 0.0], [0.0, 1.0]], K: [[-0.5, -0.2]], kappa_hat: 0.8, pi: 1.0, X11: 1.0,
                  X12: [[0.0, 0.0]], X22: [[0.0, 0.0], [0.0, 0.0]]}
  - name: q
    A: 0.5
    B: 1.0
    D: 0.1
    R: 0.1
    nonlinear: {E: 0.1, F: 1.0, phi: tanh, slope: [0.0, 1.0]}
    sets: {state: [[-1.0, 1.0]], input: [[-0.3, 0.3]], internal: [[-2.0, 2.0]]}
    grid: {state: 0.05, input: 0.2, internal: 0.1}
    certificate: {Mtilde: 1, K: -2.0, kappa_hat: 0.5, pi: 1.0, X11: 1.0, X12: 0.0, X22: 0.0}
  - name: r
    A: 0.7
    D: 0.05
    R: 0.1
    sets: {state: [[-1.0, 1.0]], internal: [[-2.0, 2.0]]}
    grid: {state: 0.1, internal: 0.05}
coupling:
  G: [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 1.0, 0.0]]
"""
MIXED_SAFE = {"p": [[-0.8, 0.8], [-0.8, 0.8]], "*": [[-0.8, 0.8]]}


def _synth(spec: cfabs.Spec, safe: Any, **kw: Any) -> Any:
    return synthesize(spec, {a.name: build_abstraction(a) for a in cfabs.lift(spec).subsystems}, safe, **kw)


def _gain(K: float) -> tuple[cfabs.Spec, Any]:
    spec = cfabs.parse_spec(GAIN.replace("@K@", repr(K)))
    return spec, _synth(spec, "[-0.8, 0.8]", epsilon=0.0, guarantee=False)


@pytest.fixture(scope="module")
def mixed() -> tuple[cfabs.Spec, Any]:
    spec = cfabs.parse_spec(MIXED)
    return spec, _synth(spec, MIXED_SAFE, epsilon=0.0, guarantee=False)


@pytest.fixture(scope="module")
def m2() -> tuple[cfabs.Spec, Any]:
    """M = 2: the input acts at the second step of each M-step; x̂ follows the lifted (two-step) model."""
    spec = cfabs.parse_spec(STORE_M2)
    return spec, _synth(spec, "[-0.8, 0.8]", epsilon=0.0, guarantee=False)


@pytest.fixture(scope="module")
def building(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, cfabs.Spec, Path]:
    d = tmp_path_factory.mktemp("building")
    for f in ("building-6.yaml", "building-6-G.mtx"):
        shutil.copy(REPO / "specs" / f, d / f)
    spec = cfabs.load_spec(d / "building-6.yaml")
    _synth(spec, "[-0.8, 0.8]").write(d / "policies")
    return d / "building-6.yaml", spec, d / "policies"


def _plant(spec: cfabs.Spec, rng: np.random.Generator) -> Any:
    net = cfabs.lift(spec)
    c = np.zeros(net.Phi.shape[0]) if net.cbar is None else np.asarray(net.cbar)
    phi = [(s.nonlinear, o) for s, o in zip(net.subsystems, net.state_offsets[:-1]) if s.nonlinear is not None]

    def step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        y = net.Phi @ x + net.Bbar @ u + c + net.Rbar @ rng.standard_normal(net.Rbar.shape[1])
        for nl, o in phi:  # E φ(F x_i) of a nonlinear subsystem (tanh here)
            n = nl.F.shape[1]
            y[o:o + n] += nl.E @ np.tanh(nl.F @ x[o:o + n])
        return y

    return step


# ----------------------------------------------------------------------------- clipping


def test_the_input_is_clipped_to_U_and_clip_false_opts_out() -> None:
    spec, r = _gain(-3.0)
    g = r.groups[0]
    on, off = Controller(spec, r), Controller(spec, r, clip=False)
    np.testing.assert_array_equal(on.input_bounds, [[-0.4, 0.4]])
    rng = np.random.default_rng(3)
    clipped = 0
    for _ in range(200):
        x, xh, j = rng.uniform(-1, 1, 1), rng.uniform(-1, 1, 1), int(rng.integers(0, 3))
        cell = int(np.floor((xh[0] + 1.0) / 0.1))  # the 0.1-cells of [-1, 1]
        raw = -3.0 * (x[0] - xh[0]) + g.inputs[g.policy[j, cell], 0]
        np.testing.assert_allclose(off.input(x, xh, j), [raw], rtol=0, atol=1e-12)
        np.testing.assert_allclose(on.input(x, xh, j), [min(max(raw, -0.4), 0.4)], rtol=0, atol=1e-12)
        clipped += abs(raw) > 0.4
    assert clipped > 20  # the case is one where clipping acts


def test_clip_events_count_the_steps_at_which_clipping_acted() -> None:
    spec, r = _gain(-3.0)
    g = r.groups[0]
    rng = np.random.default_rng(5)
    total = 0
    for _ in range(30):
        ctrl = Controller(spec, r)
        x = rng.uniform(-0.6, 0.6, 1)
        ctrl.reset(x)
        count = 0
        for j in range(3):
            u = ctrl(x)  # advances x̂ first (j > 0), then uses it
            xh = ctrl.x_hat
            raw = -3.0 * (x[0] - xh[0]) + g.inputs[g.policy[j, int(np.floor((xh[0] + 1.0) / 0.1))], 0]
            np.testing.assert_allclose(u, [min(max(raw, -0.4), 0.4)], rtol=0, atol=1e-12)
            count += abs(raw) > 0.4
            x = 0.5 * x + u + 0.2 * rng.standard_normal(1)
        assert ctrl.clip_events == count and ctrl.clip_counts.tolist() == [count]
        total += count
        ctrl.reset()
        assert ctrl.clip_events == 0
    assert total > 0


def _scalar_envelope(K: float, T: int) -> float:
    """max_j r(j) of e⁺ = (A + BK) e + b, |b| ≤ 0.05 (half a 0.1-cell), r(0) = 0.05: the closed form of §18.3."""
    r, out = 0.05, 0.05
    for _ in range(T):
        r = abs(0.5 + K) * r + 0.05
        out = max(out, r)
    return out


@pytest.mark.parametrize("K, free", [(-0.3, True), (-3.0, False)])
def test_clip_check_is_condition_C_with_the_envelope(K: float, free: bool) -> None:
    spec, r = _gain(K)
    g = r.groups[0]
    chk = Controller(spec, r).clip_check()
    margin = abs(K) * _scalar_envelope(K, 3)
    np.testing.assert_allclose(chk.margin[0], [margin], rtol=1e-8)
    nu = g.inputs[g.policy[:3], 0]  # (T, n_x)
    bad = (nu - margin < -0.4) | (nu + margin > 0.4)
    assert int(chk.unsafe_pairs[0]) == int(bad.sum()) and int(chk.free_cells[0]) == int((~bad.any(axis=0)).sum())
    assert chk.clip_free is free and ("the guarantee is unchanged" in chk.statement()) is free
    eps = Controller(spec, r).clip_check(epsilon=0.1)
    np.testing.assert_allclose(eps.margin[0], [0.1 * abs(K)], rtol=1e-12)


def test_where_condition_C_holds_the_unclipped_input_stays_in_U_before_the_first_exit() -> None:
    """The claim of docs/controller.md on sampled runs: K = −0.3 is clip-free, so the unclipped interface never
    leaves U while x stays in X (and the per-axis error stays inside the envelope)."""
    spec, r = _gain(-0.3)
    ctrl = Controller(spec, r, clip=False)
    assert ctrl.clip_check().clip_free
    radius = _scalar_envelope(-0.3, 3) * (1 + 1e-9)
    rng = np.random.default_rng(11)
    steps = 0
    for _ in range(1000):
        x = rng.uniform(-1, 1, 1)
        ctrl.reset(x)
        for _ in range(3):
            if abs(x[0]) > 1.0:
                break
            u = ctrl(x)  # advances x̂ to x̂(j) first
            if ctrl.in_sink.any():
                break
            assert abs(x[0] - ctrl.x_hat[0]) <= radius
            assert -0.4 <= u[0] <= 0.4
            steps += 1
            x = 0.5 * x + u + 0.2 * rng.standard_normal(1)
    assert steps > 2000


def test_the_building_is_clip_free(building: tuple[Path, cfabs.Spec, Path]) -> None:
    _, spec, pol = building
    chk = Controller(spec, pol).clip_check()
    assert chk.clip_free and chk.free_subsystems == 6 and chk.cells.tolist() == [40] * 6
    assert [m.tolist() for m in chk.margin] == [[], [0.0], [], [], [0.0], []]  # K = 0: no certificates
    assert "6/6 subsystems (2 with inputs), 240/240 cells clip-free; the guarantee is unchanged" in chk.statement()


# ----------------------------------------------------------------------------- the JSON table


def test_the_json_table_holds_the_grids_tables_gains_and_bounds(mixed: tuple[cfabs.Spec, Any]) -> None:
    spec, r = mixed
    doc = controller_table(spec, r)
    json.dumps(doc, allow_nan=False)  # plain JSON
    assert doc["cfabs_controller"] == 1 and doc["horizon"] == 4 and doc["M"] == 1 and doc["clip"] is True
    assert doc["spec"]["sha256"] == spec.text_hash and doc["spec"]["name"] == "mixed"
    p, q, rr = doc["subsystems"]
    assert p["grid"] == {"lo": [-1.0, -1.0], "width": [0.1, 0.1], "count": [20, 20], "hi": [1.0, 1.0]}
    assert q["grid"]["count"] == [40] and rr["table"] is None and rr["m"] == 0
    assert p["K"] == [[-0.5, -0.2]] and q["K"] == [[-2.0]]
    assert p["input_bounds"] == [[-0.2, 0.2]] and q["input_bounds"] == [[-0.3, 0.3]]
    tab = doc["tables"][p["table"]]
    centres = -0.95 + 0.1 * np.arange(20)
    np.testing.assert_allclose(tab["grid"]["representatives"],
                               np.stack(np.meshgrid(centres, centres, indexing="ij"), -1).reshape(-1, 2),
                               rtol=0, atol=1e-12)  # row-major, the last axis fastest
    g, gq = r.group_of("p"), r.group_of("q")
    same = all(bool(np.all(h.policy[:4] == h.policy[:1])) for h in (g, gq))
    assert doc["stationary"] is same and len(tab["nu_hat"]) == (1 if same else 4)
    for j in range(4):  # row 0 serves every M-step of a stationary table
        np.testing.assert_array_equal(np.asarray(tab["nu_hat"][0 if same else j]), g.inputs[g.policy[j]])
    G = np.zeros(doc["coupling"]["G_a"]["shape"])
    ga = doc["coupling"]["G_a"]
    for row in range(G.shape[0]):
        for k in range(ga["indptr"][row], ga["indptr"][row + 1]):
            G[row, ga["indices"][k]] = ga["data"][k]
    np.testing.assert_array_equal(G, cfabs.lift(spec).G_aux)
    assert doc["clipping"] == Controller(spec, r).clip_check().to_dict() and not doc["clipping"]["clip_free"]
    assert doc["guarantee"] is None  # synthesized with guarantee=False


def test_the_json_table_records_the_guarantee(building: tuple[Path, cfabs.Spec, Path], tmp_path: Path) -> None:
    _, spec, pol = building
    out = export_controller(spec, pol, tmp_path / "b.json")
    doc = json.loads(out.read_text())
    man = json.loads((pol / "manifest.json").read_text())
    assert doc["guarantee"]["lower"] == man["guarantee"]["lower"] > 0.9999
    assert doc["guarantee"]["route"] == "envelope" and doc["objective"]["kind"] == "safety"
    assert len(doc["tables"]) == 1  # room2 and room5 share one policy
    assert [a["table"] for a in doc["subsystems"]] == [None, 0, None, None, 0, None]


def _reader() -> dict[str, Any]:
    """The standard-library reader of docs/controller.md, executed from the page."""
    text = (REPO / "docs" / "controller.md").read_text(encoding="utf-8")
    code = next(b for b in re.findall(r"^```python\n(.*?)^```", text, re.M | re.S) if "class TableController" in b)
    ns: dict[str, Any] = {}
    exec(compile(code, "docs/controller.md", "exec"), ns)  # noqa: S102
    return ns


@pytest.mark.parametrize("which", ["mixed", "m2"])
def test_the_docs_reader_follows_the_controller_with_clipping_and_a_nonlinearity(
        which: str, mixed: tuple[cfabs.Spec, Any], m2: tuple[cfabs.Spec, Any], tmp_path: Path) -> None:
    spec, r = mixed if which == "mixed" else m2
    nx, T = int(cfabs.lift(spec).state_offsets[-1]), spec.horizon
    path = export_controller(spec, r, tmp_path / "m.json")
    ns = _reader()
    table = ns["TableController"](path)
    ctrl = Controller(spec, r)
    rng = np.random.default_rng(2)
    for _ in range(300):  # stateless: random states, abstract states (also off the grid) and steps
        x, xh, j = rng.uniform(-1.2, 1.2, nx), rng.uniform(-1.2, 1.2, nx), int(rng.integers(0, T))
        np.testing.assert_allclose(table.input(list(x), list(xh), j)[0], ctrl.input(x, xh, j), rtol=0, atol=1e-12)
    for i, a in enumerate(cfabs.lift(spec).subsystems):
        for pt in rng.uniform(-1.1, 1.1, (200, a.n)).tolist() + [[1.0] * a.n, [-1.0] * a.n, [0.1] * a.n]:
            assert ns["cell"](table.subs[i]["grid"], pt) == int(a.state_grid.index_of(np.array(pt))[0])
    plant = _plant(spec, np.random.default_rng(7))
    events = 0
    for _ in range(40):  # the running controller along closed-loop runs
        x = rng.uniform(-0.5, 0.5, nx)
        ctrl.reset(x)
        table.reset(list(x))
        for _ in range(T):
            u = ctrl(x)
            np.testing.assert_allclose(table(list(x)), u, rtol=0, atol=1e-12)
            np.testing.assert_allclose(table.x_hat, ctrl.x_hat, rtol=0, atol=1e-12)
            assert table.in_sink == ctrl.in_sink.tolist()
            x = plant(x, u)
        assert table.clip_events == ctrl.clip_events
        events += ctrl.clip_events
    assert (events > 0) is (which == "mixed")  # clipping acted on some runs of the spec with a large K


# ----------------------------------------------------------------------------- the C header

DRIVER = r"""
#include <stdio.h>
#include "ctrl.h"

static int read_vec(double *v, int n) { for (int d = 0; d < n; d++) if (scanf("%lf", &v[d]) != 1) return 0; return 1; }

int main(void) {
    char op;
    while (scanf(" %c", &op) == 1) {
        double x[CFABS_NX], xh[CFABS_NX], u[CFABS_NU + 1], nh[CFABS_NU + 1];
        if (op == 'I') {
            int step;
            if (scanf("%d", &step) != 1 || !read_vec(x, CFABS_NX) || !read_vec(xh, CFABS_NX)) return 2;
            printf("%d", cfabs_input(x, xh, step, u, nh));
            for (int l = 0; l < CFABS_NU; l++) printf(" %.17g", u[l]);
            printf("\n");
        } else if (op == 'C') {
            int i;
            if (scanf("%d", &i) != 1 || !read_vec(x, cfabs_x_off[i + 1] - cfabs_x_off[i])) return 2;
            printf("%ld\n", cfabs_cell_index(i, x));
        } else if (op == 'R') {
            int T;
            cfabs_controller c;
            if (scanf("%d", &T) != 1 || !read_vec(x, CFABS_NX)) return 2;
            cfabs_reset(&c, x);
            for (int t = 0; t < T; t++) {
                if (!read_vec(x, CFABS_NX)) return 2;
                printf("%d", cfabs_step(&c, x, u));
                for (int l = 0; l < CFABS_NU; l++) printf(" %.17g", u[l]);
                for (int d = 0; d < CFABS_NX; d++) printf(" %.17g", c.x_hat[d]);
                for (int i = 0; i < CFABS_N; i++) printf(" %d", c.in_sink[i]);
                printf("\n");
            }
            printf("%ld\n", c.clip_events);
        }
    }
    return 0;
}
"""


def _compile(header: str, d: Path) -> Path:
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc) on PATH")
    (d / "ctrl.h").write_text(header)
    (d / "driver.c").write_text(DRIVER)
    exe = d / "driver"
    done = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", str(d / "driver.c"),
                           "-lm", "-o", str(exe)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return exe


def _run(exe: Path, lines: list[str]) -> list[str]:
    done = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()


def _vec(v: Any) -> str:
    return " ".join(repr(float(t)) for t in np.ravel(v))


@pytest.mark.parametrize("which", ["mixed", "building", "m2"])
def test_the_c_header_computes_what_the_controller_does(which: str, mixed: tuple[cfabs.Spec, Any],
                                                        m2: tuple[cfabs.Spec, Any],
                                                        building: tuple[Path, cfabs.Spec, Path],
                                                        tmp_path: Path) -> None:
    spec, pol = {"mixed": mixed, "m2": m2}[which] if which != "building" else building[1:]
    header = c_header(controller_table(spec, pol))
    exe = _compile(header, tmp_path)
    ctrl = Controller(spec, pol)
    lifted = cfabs.lift(spec)
    nx, T = int(lifted.state_offsets[-1]), ctrl.horizon
    rng = np.random.default_rng(1)
    # stateless: the input on random states and abstract states (some off the grid), and past the horizon
    cases = [(rng.uniform(-1.2, 1.2, nx), rng.uniform(-1.2, 1.2, nx), int(rng.integers(0, T))) for _ in range(300)]
    lines = [f"I {j} {_vec(x)} {_vec(xh)}" for x, xh, j in cases] + [f"I {T} {_vec(np.zeros(nx))} {_vec(np.zeros(nx))}"]
    # cells: random points, edges, the top edge hi, outside
    cells = []
    for i, a in enumerate(lifted.subsystems):
        g = a.state_grid
        pts = [*rng.uniform(-1.1, 1.1, (100, a.n)), g.lo, g.hi, g.lo - 1e-9, g.hi + 1e-6, g.lo + 3 * g.widths]
        cells += [(i, np.asarray(pt, dtype=float)) for pt in pts]
    lines += [f"C {i} {_vec(pt)}" for i, pt in cells]
    out = _run(exe, lines)
    unclipped = Controller(spec, pol, clip=False)
    for (x, xh, j), line in zip(cases, out):
        k, *u = line.split()
        want = ctrl.input(x, xh, j)
        np.testing.assert_allclose([float(v) for v in u], want, rtol=0, atol=1e-12)
        off = unclipped.input(x, xh, j)
        assert int(k) == int(np.sum(off != want))
    assert out[len(cases)].split()[0] == "-1"
    for (i, pt), line in zip(cells, out[len(cases) + 1:]):
        assert int(line) == int(lifted.subsystems[i].state_grid.index_of(pt)[0]), (i, pt)
    # the running controller along closed-loop runs (the plant is the spec's model)
    plant = _plant(spec, np.random.default_rng(4))
    runs, events = [], 0
    for _ in range(40):
        x0 = rng.uniform(-0.9, 0.9, nx)
        ctrl.reset(x0)
        xs, rows = [], []
        x = x0.copy()
        for _ in range(T):
            xs.append(x.copy())
            u = ctrl(x)
            rows.append((u, ctrl.x_hat.copy(), ctrl.in_sink.copy()))
            x = plant(x, u)
        runs.append((x0, xs, rows, ctrl.clip_events))
        events += ctrl.clip_events
    lines = [f"R {T} {_vec(x0)} " + " ".join(_vec(x) for x in xs) for x0, xs, _, _ in runs]
    out = _run(exe, lines)
    m = ctrl.input_bounds.shape[0]
    for r_i, (_, _, rows, clip_events) in enumerate(runs):
        block = out[r_i * (T + 1):(r_i + 1) * (T + 1)]
        for (u, xh, sink), line in zip(rows, block):
            vals = line.split()[1:]
            np.testing.assert_allclose([float(v) for v in vals[:m]], u, rtol=0, atol=1e-12)
            np.testing.assert_allclose([float(v) for v in vals[m:m + nx]], xh, rtol=0, atol=1e-12)
            assert [bool(int(v)) for v in vals[m + nx:]] == sink.tolist()
        assert int(block[-1]) == clip_events
    assert (events > 0) is (which == "mixed")


def test_the_c_header_refuses_a_disturbance_and_writes_nothing(tmp_path: Path) -> None:
    text = (REPO / "specs" / "single-system.yaml").read_text().replace(
        "    R: [[0.05", "    disturbance: {gain: [[1.0], [1.0]], set: [[-0.05, 0.05]], grid: 0.05}\n    R: [[0.05")
    spec = cfabs.parse_spec(text)
    r = _synth(spec, "[[-1, 1], [-1, 1]]", epsilon=0.0, guarantee=False)
    with pytest.raises(UsageError, match="disturbance"):
        export_controller(spec, r, tmp_path / "d.h", format="c")
    assert list(tmp_path.iterdir()) == []
    doc = json.loads(export_controller(spec, r, tmp_path / "d.json").read_text())  # JSON carries Π_d's data
    assert doc["subsystems"][0]["disturbance"]["grid"]["count"] == [2]


# ----------------------------------------------------------------------------- files and the command


def test_export_is_atomic_and_refuses_an_existing_file(mixed: tuple[cfabs.Spec, Any], tmp_path: Path) -> None:
    spec, r = mixed
    out = tmp_path / "t.json"
    out.write_text("old")
    with pytest.raises(OutputExistsError, match="--force"):
        export_controller(spec, r, out)
    assert out.read_text() == "old"
    export_controller(spec, r, out, force=True)
    assert json.loads(out.read_text())["spec"]["name"] == "mixed"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.json"]  # no temporary sibling left
    with pytest.raises(UsageError, match="expected one of json, c"):
        export_controller(spec, r, tmp_path / "t.xml", format="xml")  # type: ignore[arg-type]


def test_cfabs_export_command(runner: Any, building: tuple[Path, cfabs.Spec, Path], tmp_path: Path) -> None:
    spec_path, spec, pol = building
    out = tmp_path / "b.json"
    res = invoke(runner, "export", spec_path, "--policies", pol, "--out", out)
    assert res.exit_code == 0, res.output
    assert "240/240 cells clip-free" in res.output and "≥ 0.999" in res.output
    doc = json.loads(out.read_text())
    assert doc == json.loads(json.dumps(controller_table(spec, pol)))
    res = invoke(runner, "export", spec_path, "--policies", pol, "--out", out)  # exists, no --force: exit 2
    assert res.exit_code == 2 and "--force" in res.output
    res = invoke(runner, "export", spec_path, "--policies", pol, "--out", out, "--force", "--no-clip")
    assert res.exit_code == 0 and json.loads(out.read_text())["clip"] is False
    res = invoke(runner, "export", spec_path, "--policies", pol, "--out", tmp_path / "b.h", "--format", "c")
    assert res.exit_code == 0 and "cfabs_cell_index" in (tmp_path / "b.h").read_text()
    res = invoke(runner, "export", spec_path, "--policies", pol, "--out", tmp_path / "b.x", "--format", "xml")
    assert res.exit_code == 2 and not (tmp_path / "b.x").exists()
    res = invoke(runner, "export", spec_path, "--policies", tmp_path / "none", "--out", tmp_path / "c.json")
    assert res.exit_code == 2
    other = tmp_path / "other.yaml"
    other.write_text(spec_path.read_text().replace("name: building-6", "name: other"))
    shutil.copy(spec_path.parent / "building-6-G.mtx", tmp_path / "building-6-G.mtx")
    res = invoke(runner, "export", other, "--policies", pol, "--out", tmp_path / "c.json")
    assert res.exit_code == 2 and "another spec" in res.output and not (tmp_path / "c.json").exists()
