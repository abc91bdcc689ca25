"""The stochastic viability set (issue 25 item 2): cells with V₀ ≥ α per subsystem, the network's product set,
its file and its figure."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers_cli import invoke
from spec_texts import ONE_MEMORYLESS as ONE
from spec_texts import RING3

import cfabs
from cfabs.control.results import ViabilityCells
from cfabs.control.synthesize import synthesize
from cfabs.errors import UsageError
from cfabs.network.grid import BoxGrid
from cfabs.report.viability_plot import plot_viability, projection, viability_figure
from cfabs.spec import parse_spec
from cfabs.store import build_abstraction

pytest.importorskip("matplotlib")


def _result(text: str, safe: str, T: int = 4):
    spec = parse_spec(text)
    mdps = {a.name: build_abstraction(a, "lattice") for a in cfabs.lift(spec).subsystems}
    return synthesize(spec, mdps, safe, horizon=T, guarantee=False)


def test_file_cells_are_exactly_those_at_alpha(tmp_path):
    """One system: the file lists exactly the cells with value[0] − correction ≥ α, with their centres and bounds."""
    r = _result(ONE, "[-0.8, 0.8]")
    alpha = 0.6
    path = r.viability(alpha).write(tmp_path / "v.json")
    d = json.loads(path.read_text())
    g = r.groups[0]
    v = np.clip(g.value[0] - g.error_correction, 0.0, None)  # as initial_value
    want = np.flatnonzero(v >= alpha)
    assert 0 < want.size < v.size
    (grp,) = d["groups"]
    assert grp["index"] == want.tolist() and grp["count"] == want.size and grp["n_x"] == v.size
    grid = r.lifted.subsystems[0].state_grid
    c = grid.lo + (want[:, None] + 0.5) * grid.widths  # the centres of a 1-D grid, by hand
    np.testing.assert_allclose(grp["centre"], c, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grp["lo"], c - grid.widths / 2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grp["hi"], c + grid.widths / 2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grp["value"], v[want], rtol=0, atol=0)
    assert d["alpha"] == alpha and d["objective"] == "safety" and d["horizon"] == 4
    # N = 1: α_i = α whatever the rule, and the product set is the set itself
    assert d["network"]["alpha_i"] == pytest.approx(alpha, abs=1e-15) and grp["network_index"] == want.tolist()
    assert d["network"]["lower"] == pytest.approx(float(v[want].min()), abs=1e-15)
    assert v[r.subsystems["s"].initial_cell] == pytest.approx(r.subsystems["s"].initial_value, abs=1e-15)


def test_network_product_set_on_the_ring(tmp_path):
    """Three identical cells, independent noises (M = 1): product rule, α_i = α^(1/3), and on the product of the
    per-subsystem sets the network value Π V_i is ≥ the reported lower bound ≥ α (checked at every corner)."""
    r = _result(RING3, "[0, 20]", T=3)
    assert r.network_rule == "product"
    alpha = 0.9
    vs = r.viability(alpha)
    ai = alpha ** (1 / 3)
    assert vs.alpha_i == pytest.approx(ai, rel=1e-15)
    (c,) = vs.groups  # one policy class of three members
    g = r.groups[0]
    v = np.clip(g.value[0] - g.error_correction, 0.0, None)
    np.testing.assert_array_equal(c.network_index, np.flatnonzero(v >= ai))
    np.testing.assert_array_equal(c.index, np.flatnonzero(v >= alpha))
    m = float(v[v >= ai].min())
    assert vs.network_lower == pytest.approx(m ** 3, rel=1e-14) and vs.network_lower >= alpha
    # the union rule's split, by hand: 1 − (1 − α)/N
    r.network_rule = "union bound"
    vu = r.viability(alpha)
    assert vu.alpha_i == pytest.approx(1 - (1 - alpha) / 3, abs=1e-15)
    assert vu.network_lower == pytest.approx(max(0.0, 1 - 3 * (1 - float(v[v >= vu.alpha_i].min()))), abs=1e-14)
    d = json.loads(vu.write(tmp_path / "u.json").read_text())
    assert d["network"]["rule"] == "union bound" and d["groups"][0]["members"] == ["cell_1", "cell_2", "cell_3"]


def test_alpha_refused_outside_0_1():
    r = _result(ONE, "[-0.8, 0.8]")
    for bad in (-0.1, 1.5, float("nan"), "x"):
        with pytest.raises(UsageError, match=r"probability in \[0, 1\]"):
            r.viability(bad)  # type: ignore[arg-type]


def _cells(value: np.ndarray, grid: BoxGrid, alpha: float) -> ViabilityCells:
    centres = grid.centres()
    return ViabilityCells(group=0, members=["s"], file="000-s.npz", value=value, centres=centres,
                          lo=centres - grid.widths / 2, hi=centres + grid.widths / 2, alpha=alpha, alpha_i=alpha)


def test_figure_1d_draws_the_values_the_level_and_the_set():
    grid = BoxGrid(lo=np.array([-1.0]), widths=np.array([0.25]), counts=np.array([8]))
    value = np.array([0.1, 0.7, 0.9, 0.4, 0.8, 0.85, 0.2, 0.95])
    fig = viability_figure(_cells(value, grid, 0.75), grid)
    ax = fig.axes[0]
    from matplotlib.patches import Rectangle, StepPatch

    (steps,) = [p for p in ax.patches if isinstance(p, StepPatch)]
    data = steps.get_data()
    np.testing.assert_array_equal(data.values, value)
    np.testing.assert_allclose(data.edges, -1.0 + 0.25 * np.arange(9), rtol=0, atol=1e-15)
    (line,) = [ln for ln in ax.lines if ln.get_linestyle() == "--"]
    np.testing.assert_array_equal(line.get_ydata(), [0.75, 0.75])
    spans = sorted((float(p.get_x()), float(p.get_x() + p.get_width())) for p in ax.patches
                   if isinstance(p, Rectangle))  # axvspan: x in data coordinates, y the whole axis
    # cells 2 (−0.5..−0.25), 4–5 (0..0.5), 7 (0.75..1) have V ≥ 0.75
    assert spans == [(-0.5, -0.25), (0.0, 0.5), (0.75, 1.0)]
    assert "4/8 cells" in ax.get_title()


def _inside(segs: list[np.ndarray], pts: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon over the contour's closed segments."""
    from matplotlib.path import Path

    inside = np.zeros(len(pts), dtype=bool)
    for s in segs:
        inside ^= Path(s).contains_points(pts)
    return inside


def test_figure_2d_heat_map_and_contour():
    grid = BoxGrid(lo=np.array([0.0, 0.0]), widths=np.array([1.0, 0.5]), counts=np.array([6, 5]))
    c = grid.centres()
    value = np.exp(-((c[:, 0] - 2.5) ** 2 + (c[:, 1] - 1.25) ** 2 * 4) / 4)
    alpha = 0.5
    fig = viability_figure(_cells(value, grid, alpha), grid)
    ax = fig.axes[0]
    (mesh,) = ax.collections[:1]
    np.testing.assert_allclose(np.asarray(mesh.get_array()).reshape(5, 6), value.reshape(6, 5).T, rtol=0, atol=0)
    (cs,) = [a for a in ax.collections[1:] if hasattr(a, "levels")]
    assert list(cs.levels) == [0.5]
    segs = [s for s in cs.allsegs[0] if len(s) > 2]
    inset = value >= alpha
    assert 0 < inset.sum() < inset.size
    np.testing.assert_array_equal(_inside(segs, c), inset)  # the contour encloses exactly the set's centres


def test_projection_of_a_3d_set():
    """n = 3: the heat map is max over the third axis, so {max ≥ α} is the set's projection (stated in the title)."""
    grid = BoxGrid(lo=np.zeros(3), widths=np.ones(3), counts=np.array([3, 4, 2]))
    rng = np.random.default_rng(3)
    value = rng.random(grid.size)
    P = projection(value, [3, 4, 2], (0, 1))
    np.testing.assert_array_equal(P, value.reshape(3, 4, 2).max(axis=2))
    proj = {(i, j) for i, j, k in np.ndindex(3, 4, 2) if value.reshape(3, 4, 2)[i, j, k] >= 0.7}
    assert proj == {(i, j) for i, j in zip(*np.nonzero(P >= 0.7))}
    np.testing.assert_array_equal(projection(value, [3, 4, 2], (2, 0)), value.reshape(3, 4, 2).max(axis=1).T)
    fig = viability_figure(_cells(value, grid, 0.7), grid, axes=(2, 0))
    ax = fig.axes[0]
    np.testing.assert_allclose(np.asarray(ax.collections[0].get_array()).reshape(3, 2),
                               value.reshape(3, 4, 2).max(axis=1), rtol=0, atol=0)
    assert "projection onto axes (2, 0)" in ax.get_title()
    with pytest.raises(UsageError, match="two different state axes"):
        viability_figure(_cells(value, grid, 0.7), grid, axes=(1, 1))


def test_plot_viability_writes_one_png_per_group(tmp_path):
    r = _result(ONE, "[-0.8, 0.8]")
    paths = plot_viability(r, r.viability(0.6), tmp_path / "plots")
    assert [p.name for p in paths] == ["viability-000-s.png"]
    assert paths[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_viability(runner, tmp_path):
    spec = tmp_path / "one.yaml"
    spec.write_text(ONE)
    assert invoke(runner, "abstract", spec, "--out", tmp_path / "m").exit_code == 0
    out = tmp_path / "v.json"
    args = ["synthesize", spec, "--mdps", tmp_path / "m", "--safe", "[-0.8, 0.8]", "--no-guarantee",
            "--viability", "0.6", "--viability-out", out]
    res = invoke(runner, *args, "--out", tmp_path / "p", "--plot", tmp_path / "plots", "--json")
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["viability"]["file"] == str(out) and d["viability"]["alpha"] == 0.6
    f = json.loads(out.read_text())
    with np.load(tmp_path / "p" / d["subsystems"]["s"]["file"]) as z:
        v = np.clip(z["value"][0] - d["subsystems"]["s"]["error_correction"], 0.0, None)
    assert f["groups"][0]["index"] == np.flatnonzero(v >= 0.6).tolist()
    assert str(tmp_path / "plots" / "viability-000-s.png") in d["plots"]
    assert (tmp_path / "plots" / "viability-000-s.png").is_file()
    res = invoke(runner, *args, "--out", tmp_path / "q")  # the file exists: --force replaces it
    assert res.exit_code == 2 and "--force" in res.output
    res = invoke(runner, *args, "--out", tmp_path / "q", "--force")
    assert res.exit_code == 0 and "viability set (V₀ ≥ α = 0.6, safety)" in " ".join(res.stdout.split())
    bad = ["synthesize", spec, "--mdps", tmp_path / "m", "--safe", "[-0.8, 0.8]", "--viability", "1.5",
           "--out", tmp_path / "r"]
    assert invoke(runner, *bad).exit_code == 2
