"""What the plots draw (issue 24 item 8), read back from the figures' artists, and the progress of long stages.

The worst subsystems, the ratio summary and the envelope bands are recomputed here from the report's arrays
and :func:`cfabs.guarantee.envelope.subsystem_envelopes` directly (per coordinate r_i(j)·sqrt((P_i⁻¹)_kk)),
not through the plot module's helpers.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

import cfabs
from cfabs.cli.render import StderrProgress
from cfabs.conditions.check import check
from cfabs.guarantee.closed_loop import closed_loop_exit_mass
from cfabs.guarantee.envelope import subsystem_envelopes
from cfabs.guarantee.exit_mass import exit_mass, open_exit_mdps
from cfabs.guarantee.sweep import SweepRow
from cfabs.network.lift import lift
from cfabs.simulation.simulate import simulate

pytest.importorskip("matplotlib")
from cfabs.report import plot  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from building import write_building  # noqa: E402

#: the smallest text allowed, in pixels of the saved image
MIN_PX = 12.0
CONCRETE, ABSTRACT = "x (concrete)", "x̂ (abstract)"


@pytest.fixture(scope="module")
def buildings(tmp_path_factory: pytest.TempPathFactory) -> dict[int, cfabs.Spec]:
    d = tmp_path_factory.mktemp("buildings")
    return {n: cfabs.load_spec(write_building(n, d)) for n in (4, 13, 300)}


@pytest.fixture(scope="module")
def few(buildings: dict[int, cfabs.Spec]):
    return simulate(buildings[4], runs=300, seed=3, compute_bound=False)


@pytest.fixture(scope="module")
def many(buildings: dict[int, cfabs.Spec]):
    return simulate(buildings[13], runs=300, seed=5, compute_bound=False)


def band_of(report) -> np.ndarray:
    """Per M-step and coordinate: the sure envelope bound, straight from subsystem_envelopes."""
    env = subsystem_envelopes(lift(report.spec), report.horizon)
    r = env.per_step()
    cols = [r[:, i:i + 1] * np.sqrt(np.diag(np.linalg.inv(P)))[None, :] for i, P in enumerate(env.weights)]
    return np.concatenate(cols, axis=1)


def ratios_by_hand(report, band: np.ndarray) -> np.ndarray:
    """(S, J, n): |x − x̂| / band while the run is before its sink step, else NaN (loops, no broadcasting)."""
    x, xh = report.samples_x, report.samples_xh
    out = np.full(x.shape, np.nan)
    for r in range(x.shape[0]):
        for j in range(x.shape[1]):
            if j < report.sink_step[r]:
                for c in range(x.shape[2]):
                    out[r, j, c] = abs(x[r, j, c] - xh[r, j, c]) / band[j, c]
    return out


def subsystem_axes(fig) -> dict[str, object]:
    return {ax.get_label().split(":", 1)[1]: ax for ax in fig.axes if ax.get_label().startswith("subsystem:")}


def line(ax, label: str):
    found = [ln for ln in ax.get_lines() if ln.get_label() == label]
    assert len(found) == 1, f"{label!r} drawn {len(found)} times in {ax.get_title()!r}"
    return found[0]


def small_texts(fig) -> list[tuple[str, float]]:
    """(text, size in px) of every drawn text below MIN_PX pixels at the saved resolution."""
    from matplotlib.text import Text

    fig.draw_without_rendering()  # tick labels exist once drawn
    texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]
    assert len(texts) > 10
    return [(t.get_text(), t.get_fontsize() * plot.DPI / 72) for t in texts if t.get_fontsize() * plot.DPI / 72 < MIN_PX]


# ----------------------------------------------------------------------------- simulation


def test_few_subsystems_each_drawn(few):
    fig = plot.figure_simulation(few)
    panels = subsystem_axes(fig)
    assert sorted(panels) == sorted(s.name for s in few.spec.subsystems)
    assert len(fig.axes) == 4 + 3  # and the ratio, safe and distance panels
    assert "all 4 subsystems" in fig._suptitle.get_text()  # type: ignore[attr-defined]


def test_many_subsystems_the_worst_drawn_in_order(many):
    band = band_of(many)
    assert np.allclose(band, many.coordinate_envelope(), rtol=1e-12, atol=0)
    ratio = ratios_by_hand(many, band)
    # rooms are scalar: coordinate i = room i; j ≥ 1 (j = 0: the initial cell, the same in every run)
    per = [np.nanmax(ratio[:, 1:, i]) for i in range(many.spec.N)]
    want = [many.spec.subsystems[i].name for i in sorted(range(many.spec.N), key=lambda i: (-per[i], i))[:4]]
    fig = plot.figure_simulation(many, subsystems=4)
    panels = subsystem_axes(fig)
    assert set(panels) == set(want)
    order = sorted(panels, key=lambda name: int(panels[name].get_title().split()[0].lstrip("#")))
    assert order == want
    for rank, name in enumerate(want):
        i = [s.name for s in many.spec.subsystems].index(name)
        assert panels[name].get_title().startswith(f"#{rank + 1} {name}: ")
        assert f"= {per[i]:.2f}" in panels[name].get_title()
    assert "the 4 of 13 subsystems with the largest" in fig._suptitle.get_text()  # type: ignore[attr-defined]
    # the summary panel's largest ratio per step: over every subsystem and sampled run
    summary = next(ax for ax in fig.axes if ax.get_title().startswith("error ratio"))
    largest = line(summary, "largest").get_ydata()
    assert np.allclose(largest, np.nanmax(ratio.reshape(ratio.shape[0], ratio.shape[1], -1), axis=(0, 2)), rtol=1e-12)


def test_concrete_and_abstract_look_different(few):
    fig = plot.figure_simulation(few)
    for ax in subsystem_axes(fig).values():
        x, xh = line(ax, CONCRETE), line(ax, ABSTRACT)
        assert x.get_linestyle() != xh.get_linestyle()
        assert x.get_color() != xh.get_color()
        assert x.get_marker() != xh.get_marker()
    legend = fig.subfigs[0].legends[0]
    assert {CONCRETE, ABSTRACT, "state set X"} <= {t.get_text() for t in legend.get_texts()}


def test_safe_band_drawn_and_in_view(few):
    safe = {s.name: [[-0.8, 0.8]] for s in few.spec.subsystems}
    fig = plot.figure_simulation(few, safe=safe)
    for name, ax in subsystem_axes(fig).items():
        spans = [p for p in ax.patches if p.get_label() == "safe box"]
        assert len(spans) == 1, name
        lo, hi = spans[0].get_y(), spans[0].get_y() + spans[0].get_height()
        assert (lo, hi) == pytest.approx((-0.8, 0.8), abs=1e-12)
        y0, y1 = ax.get_ylim()
        assert y0 <= -0.8 and y1 >= 0.8
        assert y1 - y0 < 2.0  # the view is the box and the runs, not the state set [-1, 1]
    legend = {t.get_text() for t in fig.subfigs[0].legends[0].get_texts()}
    assert "safe box" in legend


def test_error_band_is_the_envelope(few):
    band = band_of(few)
    fig = plot.figure_simulation(few)
    for ax in subsystem_axes(fig).values():
        fills = [c for c in ax.collections if c.get_label().startswith("x̂ ± envelope")]
        assert len(fills) == 1
        xh = line(ax, ABSTRACT).get_ydata()
        i = [s.name for s in few.spec.subsystems].index(ax.get_label().split(":")[1])
        verts = fills[0].get_paths()[0].vertices
        assert np.max(verts[:, 1]) == pytest.approx(np.max(xh + band[:, i]), rel=1e-12)
        assert np.min(verts[:, 1]) == pytest.approx(np.min(xh - band[:, i]), rel=1e-12)


def test_sink_marked_and_band_stops(tmp_path):
    # one scalar system in a narrow state set: every sampled run reaches the sink
    spec = cfabs.parse_spec("""
version: 1
name: narrow
M: 1
horizon: 8
epsilon: 0.5
initial_state: 0.0
subsystems:
  - {name: x, A: 0.9, D: 0.0, R: 0.5, sets: {state: [[-0.3, 0.3]]}, grid: {state: 0.1, internal: 0.1}}
coupling: {G: [[0.0]]}
""")
    rep = simulate(spec, runs=200, seed=1, compute_bound=False)
    assert np.all(rep.sink_step[:rep.samples_x.shape[0]] <= rep.horizon)
    fig = plot.figure_simulation(rep)
    (ax,) = subsystem_axes(fig).values()
    sink = line(ax, "x̂ enters the sink")
    k = int(sink.get_xdata()[0])
    assert k in set(rep.sink_step[:rep.samples_x.shape[0]].tolist())
    assert len(fig.axes) == 1 + 3


def test_simulation_text_readable(few, many):
    for rep in (few, many):
        assert small_texts(plot.figure_simulation(rep, subsystems=4)) == []


def test_simulation_png_written_and_lazy(few, tmp_path):
    out = plot.plot_simulation(few, tmp_path / "s" / "sim.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list(out.parent.iterdir()) == [out]  # no temporary left behind


# ----------------------------------------------------------------------------- sweep


def sweep_rows(deltas, epss) -> list[SweepRow]:
    return [SweepRow(delta=float(d), epsilon=float(e), bound=min(1.0, 0.05 * d / e ** 2 * 100), branch=1,
                     largest_mdp_entries=1, largest_mdp_bytes=8, monolithic_entries_log10=1.0)
            for d in deltas for e in epss]


def test_sweep_rows_and_columns_equal_size():
    # ε unevenly spaced (the shipped example: 0.2, 0.5, 1, 2, 3): once a row came out twice as tall
    fig = plot.figure_sweep(sweep_rows(np.linspace(0.01, 0.05, 5), [0.2, 0.5, 1, 2, 3]), "t")
    ax = fig.axes[0]
    (mesh,) = ax.collections
    fig.draw_without_rendering()
    xy = ax.transData.transform(mesh.get_coordinates().reshape(-1, 2)).reshape(mesh.get_coordinates().shape)
    heights = np.diff(xy[:, 0, 1])
    widths = np.diff(xy[0, :, 0])
    assert heights.size == 5 and widths.size == 5
    np.testing.assert_allclose(heights, heights[0], rtol=1e-9)
    np.testing.assert_allclose(widths, widths[0], rtol=1e-9)
    assert [t.get_text() for t in ax.get_yticklabels()] == ["0.2", "0.5", "1", "2", "3"]
    assert len([t for t in ax.texts if t.get_text()]) == 25  # every cell labelled with its bound
    assert small_texts(fig) == []


def test_sweep_one_axis_log_limits():
    rows = sweep_rows([0.02], [0.2, 0.5, 1, 2, 3])
    fig = plot.figure_sweep(rows)
    ax = fig.axes[0]
    lo = min(r.bound for r in rows)
    assert ax.get_yscale() == "log"
    assert ax.get_ylim()[0] >= lo / 10 * (1 - 1e-12)  # a decade below the data, not 1e-12
    assert small_texts(fig) == []


# ----------------------------------------------------------------------------- policies


@pytest.fixture(scope="module")
def synthesis(buildings):
    spec = buildings[4]
    mdps = open_exit_mdps(check(spec), None)
    assert mdps is not None
    return cfabs.synthesize(spec, mdps[0], [[-0.8, 0.8]], guarantee=False)


def test_policy_value_axis_floor(synthesis):
    for g in synthesis.groups:
        fig = plot.figure_policy(synthesis, g)
        ax = fig.axes[1]  # axes: policy, value, colour bar
        T = g.policy.shape[0]
        miss = np.concatenate([1.0 - g.value[t] for t in sorted({0, T // 2, T - 1})])
        floor = miss[miss > 64 * np.finfo(float).eps].min() / 10 / 1.5  # below 64 ulp of 1: rounding of V
        assert ax.get_yscale() == "log"
        assert ax.get_ylim()[0] == pytest.approx(floor, rel=1e-9)
        assert ax.get_ylim()[0] > 1e-15
        assert small_texts(fig) == []


def test_policy_pngs(synthesis, tmp_path):
    paths = plot.plot_policies(synthesis, tmp_path)
    assert [p.name for p in paths] == [Path(g.file).stem + ".png" for g in synthesis.groups]
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in paths)


def test_log_limits():
    assert plot.log_limits(np.array([0.0, 1e-9, 0.5]), top=1.0) == (pytest.approx(1e-10), 1.0)
    assert plot.log_limits(np.zeros(3)) is None


# ----------------------------------------------------------------------------- progress


def test_exit_mass_progress_counts_subsystems(buildings):
    spec = buildings[300]
    rep = check(spec)
    calls: list[tuple[str, int, int]] = []
    cells = [s.aux.state_grid.size // 2 for s in rep.subsystems]
    ex = exit_mass(rep, cells, 5, progress=lambda m, d, t: calls.append((m, d, t)))
    assert ex is not None and len(ex.per_subsystem) == 300
    assert {t for _, _, t in calls} == {300}
    done = [d for _, d, _ in calls]
    assert done == sorted(done) and done[-1] == 300
    assert [d for m, d, _ in calls if m == "exit mass"] == list(range(1, 301))
    assert any("DP 5/5" in m for m, _, _ in calls)  # the programme's steps, at the subsystem it is for


def test_closed_loop_progress(buildings):
    spec = buildings[13]
    rep = check(spec)
    opened = open_exit_mdps(rep, None)
    assert opened is not None
    calls: list[tuple[str, int, int]] = []
    cells = [s.aux.state_grid.size // 2 for s in rep.subsystems]
    closed_loop_exit_mass(rep.lifted, opened[0], cells, 4, fixed=0.0, adversary="full",
                          progress=lambda m, d, t: calls.append((m, d, t)))
    assert [(d, t) for _, d, t in calls] == [(i, 13) for i in range(1, 14)]


def test_plain_progress_prints_fraction_and_eta(capsys):
    with StderrProgress("bound", delay=0.0, every=0.05, tty=False) as bar:
        bar.update(0, 40, message="exit mass")
        time.sleep(0.05)
        bar.update(10, 40, message="exit mass")
        time.sleep(0.25)
        eta = bar.eta()
        assert eta is not None and eta > 0
    err = capsys.readouterr().err.splitlines()
    assert any(ln.startswith("bound: exit mass: 10/40, ETA ") for ln in err), err
    assert err[-1].startswith("bound: done, ")


def test_progress_new_stage_restarts_eta():
    bar = StderrProgress("bound", tty=False)
    bar.update(0, 10, "a")
    bar.update(10, 10, "a")
    bar.update(0, 10, "b")  # fewer done: another stage
    assert bar.eta() is None
    bar.update(0, 0, "c")  # no count
    assert bar.eta() is None and bar.state == "c"


def test_terminal_bar_has_count_and_time_left():
    from rich.progress import MofNCompleteColumn, TimeRemainingColumn

    with StderrProgress("bound", tty=True) as bar:
        kinds = {type(c) for c in bar._bar.columns}
        assert {MofNCompleteColumn, TimeRemainingColumn} <= kinds
        bar.update(3, 10, "exit mass")
        task = bar._bar.tasks[-1]
        assert (task.completed, task.total, task.description) == (3, 10, "bound: exit mass")
        bar.update(0, 0, "sure error envelopes")
        assert len(bar._bar.tasks) == 1 and bar._bar.tasks[0].total is None
