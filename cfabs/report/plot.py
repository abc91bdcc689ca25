"""Every plot of cfabs (matplotlib, an optional extra): bound sweeps, synthesized policies, simulations.

Each plot is built as a :class:`matplotlib.figure.Figure` by a ``figure_*`` function (no pyplot, no global
state: the figure belongs to the caller) and written by the ``plot_*`` function of the same name. Every text
is at least :data:`MIN_FONT_PT` points, :data:`MIN_FONT_PX` pixels at the :data:`DPI` the images are saved at.
"""

from __future__ import annotations

import math
import os
import uuid
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..control.results import PolicyGroup, SynthesisResult
from ..errors import MissingDependencyError
from ..guarantee.sweep import SweepRow
from ..simulation.report import SimulationReport

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: resolution of every image written
DPI = 100
#: the smallest font size used (points); at :data:`DPI` it is :data:`MIN_FONT_PX` pixels
MIN_FONT_PT = 10.0
MIN_FONT_PX = MIN_FONT_PT * DPI / 72
#: font sizes (points) of the figures
_RC: dict[Any, Any] = {"font.size": 11.0, "axes.titlesize": 12.0, "axes.labelsize": 11.0, "xtick.labelsize": MIN_FONT_PT,
       "ytick.labelsize": MIN_FONT_PT, "legend.fontsize": MIN_FONT_PT, "legend.title_fontsize": MIN_FONT_PT,
       "figure.titlesize": 13.0}
#: 1 − V below this (64 ulp of 1) is the rounding of V, not a probability: drawn at the bottom of the value axis
ROUNDING = 64 * float(np.finfo(float).eps)
#: subsystems drawn one by one in a simulation plot (beyond as many: the ones with the largest error ratio)
PANELS = 6
#: colours of the simulation plot: concrete x, abstract x̂ (and its error band), safe box
CONCRETE, ABSTRACT, SAFE = "#1f4e9c", "#e06c00", "#2ca02c"


@contextmanager
def _style() -> Iterator[None]:
    """The figures' font sizes while a figure is built (restored afterwards; sizes are fixed at creation)."""
    try:
        import matplotlib
    except ImportError:
        raise MissingDependencyError("plotting needs matplotlib: pip install 'cfabs[plot]'") from None
    with matplotlib.rc_context(_RC):
        yield


def _figure(width: float, height: float) -> Figure:
    """A new figure of ``width`` × ``height`` inches, constrained layout, owned by the caller (not pyplot's)."""
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=DPI, layout="constrained")


def _save(fig: Figure, path: Path, **savefig: Any) -> Path:
    """Write ``fig`` to ``path`` atomically (a hidden temporary sibling, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}.png")
    try:
        fig.savefig(tmp, dpi=DPI, **savefig)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def log_limits(values: np.ndarray, top: float | None = None, noise: float = 0.0) -> tuple[float, float] | None:
    """Limits of a log axis for ``values``: a decade below the smallest value above ``noise`` up to ``top``
    (default: a decade above the largest); None when no value exceeds ``noise`` (then a linear axis)."""
    v = np.asarray(values, dtype=float)
    pos = v[np.isfinite(v) & (v > max(noise, 0.0))]
    if not pos.size:
        return None
    lo = float(pos.min()) / 10
    hi = float(pos.max()) * 10 if top is None else max(top, float(pos.max()) * 1.5)
    return lo, hi


# ----------------------------------------------------------------------------- policies


def plot_policies(result: SynthesisResult, out_dir: str | Path) -> list[Path]:
    """Per policy group, a policy heatmap (state × M-step) and value curves, like the paper's policy figure.

    The value curves show 1 − V_j (log scale) for a few steps j, so that values near 1 stay readable.

    Written atomically (temporary file, then rename), one PNG per group: ``<file stem>.png``.

    Raises
    ------
    MissingDependencyError
        matplotlib is not installed.
    """
    out = Path(out_dir)
    return [_save(figure_policy(result, g), out / (Path(g.file).stem + ".png")) for g in result.groups]


def figure_policy(result: SynthesisResult, g: PolicyGroup) -> Figure:
    """The figure of :func:`plot_policies` for one policy group ``g`` of ``result``.

    Raises
    ------
    MissingDependencyError
        matplotlib is not installed.
    """
    with _style():
        fig = _figure(13, 5)
        ax0, ax1 = fig.subplots(1, 2)
        _policy_panel(fig, ax0, g)
        _value_panel(ax1, g, result)
        names = g.members[0] + (f" … {g.members[-1]} (×{len(g.members)})" if len(g.members) > 1 else "")
        fig.suptitle(f"{result.spec.name}: {names}")
    return fig


def _policy_panel(fig: Figure, ax0: Axes, g: PolicyGroup) -> None:
    """Heatmap of the policy (state × M-step), unsafe cells grey, a discrete colour bar for few inputs."""
    from matplotlib import colormaps
    from matplotlib.colors import BoundaryNorm, ListedColormap

    T, nx = g.policy.shape
    one_d = g.states.shape[1] == 1
    ys = g.states[:, 0] if one_d else np.arange(nx)
    if g.inputs.shape[1] == 1:
        img = g.inputs[g.policy, 0].T.astype(float)
        label = "input ν̂"
    else:
        img = g.policy.T.astype(float)
        label = "input index"
    img = np.where(g.safe_mask[:, None], img, np.nan)
    vals = np.unique(img[np.isfinite(img)])
    norm = None
    cmap: Any
    if 1 <= vals.size <= 10:
        cmap = ListedColormap(colormaps["viridis"](np.linspace(0, 1, vals.size)))
        mids = (vals[1:] + vals[:-1]) / 2
        span = (vals[-1] - vals[0]) or 1.0
        norm = BoundaryNorm(np.concatenate([[vals[0] - span], mids, [vals[-1] + span]]), vals.size)
    else:
        cmap = colormaps["viridis"]
    cmap = cmap.with_extremes(bad="#dddddd")
    dy = (ys[1] - ys[0]) if nx > 1 else 1.0
    extent = (-0.5, T - 0.5, ys[0] - dy / 2, ys[-1] + dy / 2)
    im = ax0.imshow(img, origin="lower", aspect="auto", interpolation="nearest", cmap=cmap, norm=norm, extent=extent)
    cb = fig.colorbar(im, ax=ax0)
    cb.set_label(label)
    if vals.size <= 10:
        cb.set_ticks(vals.tolist())
    ax0.set_xlabel("M-step j")
    ax0.set_ylabel("abstract state x̂" if one_d else "abstract state index")
    ax0.set_title("policy (grey: outside the safe box)")


def _value_panel(ax1: Axes, g: PolicyGroup, result: SynthesisResult) -> None:
    """1 − V_j on a log scale (a decade below its smallest positive value) for a few M-steps j, and the initial state."""
    T, nx = g.policy.shape
    one_d = g.states.shape[1] == 1
    ys = g.states[:, 0] if one_d else np.arange(nx)
    steps = sorted({0, T // 2, T - 1})
    miss = np.array([1.0 - g.value[t] for t in steps], dtype=float)
    lim = log_limits(miss, top=1.0, noise=ROUNDING)
    floor = lim[0] if lim is not None else 0.0
    style = "steps-mid" if nx <= 60 else "default"
    for t, m in zip(steps, miss):
        ax1.plot(ys, np.maximum(m, floor), label=f"j = {t}", drawstyle=style, lw=1.8)
    for name in g.members[:1]:
        cell = result.subsystems[name].initial_cell
        if cell >= 0:
            ax1.axvline(ys[cell], color="k", lw=1.0, ls=":",
                        label=f"initial state: 1 − V_0 = {1.0 - result.subsystems[name].initial_value:.2g}")
    if lim is not None:
        ax1.set_yscale("log")
        ax1.set_ylim(lim[0] / 1.5, lim[1])
        note = f"(values below {lim[0]:.0e} drawn at the bottom)" if np.any(miss < lim[0]) else ""
    else:  # every value is 1: nothing to show on a log axis
        ax1.set_ylim(-0.05, 1.05)
        note = ""
    ax1.set_xlabel("abstract state x̂" if one_d else "abstract state index")
    ax1.set_ylabel("1 − V_j  (worst-case violation probability)")
    ax1.set_title(f"1 − V_j: unsafe within j..{T} (ε = {result.epsilon:g}, adversary {result.adversary})"
                  + (f"\n{note.strip()}" if note else ""))
    ax1.grid(True, which="major", alpha=0.3)
    ax1.legend(loc="best")


# ----------------------------------------------------------------------------- sweep


def plot_sweep(rows: list[SweepRow], path: str | Path, title: str = "") -> Path:
    """Draw the bound over (δ, ε) on a log colour scale (the paper's Figure 6); needs matplotlib."""
    return _save(figure_sweep(rows, title), Path(path), bbox_inches="tight")


def figure_sweep(rows: list[SweepRow], title: str = "") -> Figure:
    """The figure of :func:`plot_sweep`.

    Two swept axes: a heat map with one cell per (δ, ε), every row and every column the same size (the swept
    values label the cells, evenly spaced whatever their spacing), each cell labelled with its bound when the
    grid is small. One axis: the bound over it on a log scale.

    Raises
    ------
    MissingDependencyError
        matplotlib is not installed.
    """
    deltas = sorted({r.delta for r in rows})
    epss = sorted({r.epsilon for r in rows})
    Z = np.full((len(epss), len(deltas)), np.nan)
    for r in rows:
        Z[epss.index(r.epsilon), deltas.index(r.delta)] = max(r.bound, 1e-12)
    with _style():
        from matplotlib.colors import LogNorm

        fig = _figure(max(6.4, 2.2 + 0.9 * len(deltas)), max(4.8, 1.8 + 0.6 * len(epss)))
        ax = fig.subplots()
        label = "bound on P(sup_j ‖x − x̂‖ ≥ ε)  (eq. (3.4))"
        if len(deltas) > 1 and len(epss) > 1:
            lo = float(np.nanmin(Z))
            norm = LogNorm(vmin=lo, vmax=max(float(np.nanmax(Z)), lo * 10))
            # categorical axes: cell edges at k ± 1/2, so every row (and column) has the same height (width)
            mesh = ax.pcolormesh(np.arange(len(deltas) + 1) - 0.5, np.arange(len(epss) + 1) - 0.5, Z, norm=norm,
                                 cmap="viridis")
            fig.colorbar(mesh, ax=ax, label=label + ", log scale")
            if Z.size <= 150:
                for (i, j), z in np.ndenumerate(Z):
                    if np.isfinite(z):
                        dark = norm(z) < 0.6  # viridis: light text on the dark (low) end
                        ax.text(j, i, f"{z:.2g}", ha="center", va="center", fontsize=MIN_FONT_PT,
                                color="white" if dark else "black")
            ax.set_xticks(range(len(deltas)), [f"{d:g}" for d in deltas], rotation=45 if len(deltas) > 8 else 0)
            ax.set_yticks(range(len(epss)), [f"{e:g}" for e in epss])
            ax.set_ylabel("ε")
            ax.set_xlabel("δ (state cell width)")
        else:
            xs, ys = (deltas, Z[0]) if len(deltas) > 1 else (epss, Z[:, 0])
            ax.plot(xs, ys, marker="o", lw=1.8)
            lim = log_limits(ys, top=1.0)
            if lim is not None:
                ax.set_yscale("log")
                ax.set_ylim(*lim)
            ax.set_ylabel(label)
            ax.grid(True, which="both", alpha=0.3)
            if len(xs) > 1 and xs[-1] / xs[0] >= 10:
                ax.set_xscale("log")
            ax.set_xticks(xs, [f"{v:g}" for v in xs], rotation=45 if len(xs) > 8 else 0)
            ax.minorticks_off()
            ax.set_xlabel("δ (state cell width)" if len(deltas) > 1 else "ε")
        ax.set_title(title)
    return fig


# ----------------------------------------------------------------------------- simulation


def error_ratios(report: SimulationReport, band: np.ndarray) -> np.ndarray:
    """|x_k(jM) − x̂_k(jM)| / band[j, k] of the sampled runs, NaN from each run's sink step on.

    Parameters
    ----------
    report : SimulationReport
    band : ndarray, shape (T_d + 1, n)
        The error allowed per M-step and coordinate (the envelope, or ε).

    Returns
    -------
    ndarray, shape (S, T_d + 1, n)
    """
    x, xh = report.samples_x, report.samples_xh
    S, J = x.shape[0], x.shape[1]
    before = np.arange(J)[None, :] < np.asarray(report.sink_step[:S])[:, None]  # (S, J): the envelope holds
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(x - xh) / band[None, :, :]
    return np.where(before[:, :, None], ratio, np.nan)


def _offsets(report: SimulationReport) -> np.ndarray:
    return np.concatenate([[0], np.cumsum([s.n for s in report.spec.subsystems])]).astype(int)


def subsystem_ratios(report: SimulationReport, band: np.ndarray) -> np.ndarray:
    """Per subsystem the largest error ratio (:func:`error_ratios`) over the sampled runs, M-steps 1 ≤ j before
    the sink and its coordinates; 0 where no such step was sampled. (At j = 0 the error is the initial cell's,
    the same in every run, and r(0) its bound: ``simulate``'s envelope ratio starts at j = 1 too.)"""
    ratio = error_ratios(report, band)
    off = _offsets(report)
    out = np.zeros(len(off) - 1)
    for i in range(len(off) - 1):
        part = ratio[:, 1:, off[i]:off[i + 1]]
        if np.any(np.isfinite(part)):
            out[i] = float(np.nanmax(part))
    return out


def worst_subsystems(report: SimulationReport, band: np.ndarray, k: int) -> list[int]:
    """The ``k`` subsystems with the largest :func:`subsystem_ratios`, largest first (ties: the first in the spec)."""
    r = subsystem_ratios(report, band)
    return [int(i) for i in np.argsort(-r, kind="stable")[:k]]


def simulation_band(report: SimulationReport) -> tuple[np.ndarray, str]:
    """(band, its name) of a simulation plot: the sure envelopes where finite, else ε everywhere."""
    try:
        env = report.coordinate_envelope()
    except (ValueError, np.linalg.LinAlgError):
        env = np.full((report.horizon + 1, report.samples_x.shape[2]), np.nan)
    if env.shape == report.samples_x.shape[1:] and np.all(np.isfinite(env)) and np.all(env > 0):
        return env, "envelope r(j)"
    return np.full(report.samples_x.shape[1:], report.epsilon), "ε"


def plot_simulation(report: SimulationReport, path: str | Path, *, subsystems: int = PANELS,
                    safe: Mapping[str, Any] | None = None) -> Path:
    """Sample trajectories, error ratios and the distance distribution, written atomically (needs matplotlib).

    See :func:`figure_simulation`.
    """
    return _save(figure_simulation(report, subsystems=subsystems, safe=safe), Path(path))


def figure_simulation(report: SimulationReport, *, subsystems: int = PANELS, safe: Mapping[str, Any] | None = None,
                      band: np.ndarray | None = None, band_name: str | None = None) -> Figure:
    """The figure of :func:`plot_simulation`.

    Top: one panel per subsystem when there are at most ``subsystems`` of them, else the ``subsystems`` ones with
    the largest error ratio |x − x̂| / band (:func:`worst_subsystems`), named in their titles. Each panel shows
    the sampled run with that subsystem's largest ratio: concrete x (blue, solid, dots), abstract x̂ (orange,
    dashed, squares) with the band x̂ ± band (light orange, until the sink, marked ✕), the other sampled runs' x
    (thin grey) and the safe box (green; the state set X when no ``safe`` box is given). Coordinate: the one with
    the largest ratio.

    Bottom: the error ratio over all subsystems and sampled runs per M-step (largest, 90th percentile, median),
    the fraction of subsystems inside their safe box (mean and worst sampled run) beside the fraction of all runs
    in the sink, and quantiles of the network distance ‖x − x̂‖ over all runs with ε.

    Parameters
    ----------
    report : SimulationReport
    subsystems : int
        Subsystem panels at most.
    safe : mapping name -> box (n_i × 2), optional
        The safe boxes (of synthesized safety policies).
    band, band_name : optional
        The error band per M-step and coordinate, shape (T_d + 1, n), and its name (default
        :func:`simulation_band`: the sure envelopes, else ε).

    Raises
    ------
    MissingDependencyError
        matplotlib is not installed.
    """
    if band is None:
        band, name = simulation_band(report)
        band_name = band_name or name
    band_name = band_name or "band"
    spec = report.spec
    N = spec.N
    off = _offsets(report)
    k = max(1, min(subsystems, N))
    chosen = list(range(N)) if N <= subsystems else worst_subsystems(report, band, k)
    boxes = _safe_boxes(report, safe)
    ratio = error_ratios(report, band)
    cols = min(3, len(chosen))
    rows = -(-len(chosen) // cols)
    with _style():
        fig = _figure(15, 3.3 * rows + 4.6)
        parts: Any = fig.subfigures(2, 1, height_ratios=[3.3 * rows + 0.5, 4.1])
        top, bottom = parts[0], parts[1]
        axes = top.subplots(rows, cols, squeeze=False)
        for n, ax in enumerate(axes.ravel()):
            if n >= len(chosen):
                ax.remove()
                continue
            _subsystem_panel(ax, report, chosen[n], off, ratio, band, band_name, boxes, safe is not None,
                             rank=None if N <= subsystems else n + 1)
        top.legend(handles=_trajectory_legend(band_name, safe is not None), loc="outside upper center", ncols=6,
                   frameon=False)
        s1, s2, s3 = bottom.subplots(1, 3)
        _ratio_panel(s1, report, ratio, band_name)
        _safe_panel(s2, report, boxes, off, safe is not None)
        _distance_panel(s3, report)
        v = report.violation
        shown = (f"all {N} subsystems" if 1 < N <= subsystems else "the subsystem" if N == 1 else
                 f"the {k} of {N:,} subsystems with the largest |x − x̂| / {band_name}")
        fig.suptitle(f"{spec.name}: {report.runs:,} runs, violation frequency {v.frequency:.4g} "
                     f"(99% CI [{v.interval[0]:.3g}, {v.interval[1]:.3g}]); drawn: {shown}, "
                     f"{report.samples_x.shape[0]} sampled runs")
    return fig


def _safe_boxes(report: SimulationReport, safe: Mapping[str, Any] | None) -> np.ndarray:
    """(n, 2): the safe boxes stacked per coordinate, else the state sets."""
    out = []
    for s in report.spec.subsystems:
        box = (safe or {}).get(s.name)
        out.append(np.asarray(s.sets.state if box is None else box, dtype=float).reshape(s.n, 2))
    return np.concatenate(out) if out else np.zeros((0, 2))


_CONCRETE_LINE: dict[str, Any] = dict(color=CONCRETE, ls="-", lw=2.0, marker="o", ms=4, label="x (concrete)")
_ABSTRACT_LINE: dict[str, Any] = dict(color=ABSTRACT, ls="--", lw=2.0, marker="s", ms=4, label="x̂ (abstract)")
_OTHER_LINE: dict[str, Any] = dict(color="0.6", lw=0.9, alpha=0.8, label="x, the other sampled runs")
_SINK_MARK: dict[str, Any] = dict(ls="none", marker="X", color="black", ms=10, label="x̂ enters the sink")


def _trajectory_legend(band_name: str, has_safe: bool) -> list[Any]:
    """The legend of the subsystem panels (every entry, whether or not some panel draws it)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [Line2D([], [], **_CONCRETE_LINE), Line2D([], [], **_ABSTRACT_LINE),
            Patch(color=ABSTRACT, alpha=0.18, lw=0, label=f"x̂ ± {band_name} (until the sink)"),
            Line2D([], [], **_OTHER_LINE), Line2D([], [], **_SINK_MARK),
            Patch(facecolor=SAFE, alpha=0.25, edgecolor=SAFE, label="safe box" if has_safe else "state set X")]


def _subsystem_panel(ax: Axes, report: SimulationReport, i: int, off: np.ndarray, ratio: np.ndarray,
                     band: np.ndarray, band_name: str, boxes: np.ndarray, has_safe: bool, rank: int | None) -> None:
    """One subsystem: its worst sampled run (x, x̂ ± band, sink), the other runs' x, the safe box."""
    T, M = report.horizon, report.M
    ks = np.arange(T + 1) * M
    part = ratio[:, 1:, off[i]:off[i + 1]]  # j ≥ 1, as subsystem_ratios
    finite = np.where(np.isfinite(part), part, -1.0)
    r, _, c = np.unravel_index(int(np.argmax(finite)), finite.shape)
    col = int(off[i] + c)
    worst = float(finite.max())
    x, xh = report.samples_x[:, :, col], report.samples_xh[:, :, col]
    lo, hi = boxes[col]
    ax.axhspan(lo, hi, color=SAFE, alpha=0.12, lw=0, label="safe box" if has_safe else "state set X")
    for e in (lo, hi):
        ax.axhline(e, color=SAFE, lw=1.0)
    for q in range(x.shape[0]):
        if q != r:
            ax.plot(ks, x[q], **{k: v for k, v in _OTHER_LINE.items() if k != "label"})
    js = int(report.sink_step[r])
    alive = np.arange(T + 1) < js
    ax.fill_between(ks, xh[r] - band[:, col], xh[r] + band[:, col], where=alive, color=ABSTRACT, alpha=0.18, lw=0,
                    label=f"x̂ ± {band_name}")
    ax.plot(ks, xh[r], **_ABSTRACT_LINE)
    ax.plot(ks, x[r], **_CONCRETE_LINE)
    if js <= T:
        ax.plot([ks[js]], [xh[r, js]], **_SINK_MARK)
    # the view: the safe box and every drawn trajectory, not the band (which may be far wider)
    data = np.concatenate([[lo, hi], x.ravel(), xh[r]])
    a, b = float(np.min(data)), float(np.max(data))
    pad = 0.06 * ((b - a) or 1.0)
    ax.set_ylim(a - pad, b + pad)
    ax.set_xlim(ks[0], ks[-1])
    sub = report.spec.subsystems[i]
    coord = f" x[{c}]" if sub.n > 1 else ""
    head = f"#{rank} " if rank is not None else ""
    ax.set_title(f"{head}{sub.name}{coord}: max |x − x̂|/{band_name} = {max(worst, 0.0):.2f} (j ≥ 1)")
    ax.set_label(f"subsystem:{sub.name}")
    ax.set_xlabel("k = jM")
    ax.grid(True, alpha=0.25)


def _ratio_panel(ax: Axes, report: SimulationReport, ratio: np.ndarray, band_name: str) -> None:
    """Per M-step: largest, 90th percentile and median of |x − x̂| / band over subsystems and sampled runs."""
    ks = np.arange(report.horizon + 1) * report.M
    flat = ratio.transpose(1, 0, 2).reshape(ratio.shape[1], -1)  # (J, S·n)
    stats = np.full((3, flat.shape[0]), np.nan)
    for j, row in enumerate(flat):
        v = row[np.isfinite(row)]
        if v.size:
            stats[:, j] = np.quantile(v, [1.0, 0.9, 0.5])
    ax.fill_between(ks, 0, np.nan_to_num(stats[0]), color="#b2182b", alpha=0.12, lw=0)
    for s, lab, colr, ls in zip(stats, ("largest", "90th percentile", "median"), ("#b2182b", "#ef8a62", "#2166ac"),
                                ("-", "--", ":")):
        ax.plot(ks, s, color=colr, ls=ls, lw=2.0, marker="o", ms=3, label=lab)
    ax.axhline(1.0, color="black", lw=1.2, label=f"= {band_name}")
    top = float(np.nanmax(stats[0])) if np.any(np.isfinite(stats[0])) else 1.0
    ax.set_ylim(0, 1.6 * max(1.0, top))  # headroom: the legend above the curves
    ax.set_yticks(np.linspace(0, 1, 6) * max(1.0, top) if top <= 1.0 else ax.get_yticks()[ax.get_yticks() <= top * 1.2])
    ax.set_xlim(ks[0], ks[-1])
    ax.set_xlabel("k = jM")
    ax.set_ylabel(f"|x − x̂| / {band_name}")
    N, S = report.spec.N, ratio.shape[0]
    ax.set_title(f"error ratio, {N:,} subsystem{'s' if N != 1 else ''} × {S} run{'s' if S != 1 else ''}")
    ax.legend(loc="upper right", fontsize=MIN_FONT_PT)
    ax.grid(True, alpha=0.25)


def _safe_panel(ax: Axes, report: SimulationReport, boxes: np.ndarray, off: np.ndarray, has_safe: bool) -> None:
    """Per M-step: the fraction of subsystems inside their safe box (mean and worst sampled run), of runs in the sink."""
    T, M = report.horizon, report.M
    ks = np.arange(T + 1) * M
    x = report.samples_x
    inside_c = (x >= boxes[None, None, :, 0]) & (x <= boxes[None, None, :, 1])  # (S, J, n)
    inside = np.logical_and.reduceat(inside_c, off[:-1], axis=2) if off.size > 1 else inside_c  # (S, J, N)
    frac = inside.mean(axis=2)
    what = "safe box" if has_safe else "state set X"
    ax.plot(ks, frac.mean(axis=0), color=SAFE, lw=2.0, marker="o", ms=3, label=f"subsystems in {what}: mean")
    ax.plot(ks, frac.min(axis=0), color=SAFE, lw=1.6, ls="--", label="… worst sampled run")
    sink = np.array([np.mean(report.sink_step <= j) for j in range(T + 1)])
    ax.plot(ks, sink, color="black", lw=1.6, ls=":", marker="x", ms=5, label=f"runs in the sink (of {report.runs:,})")
    ax.set_ylim(-0.03, 1.6)  # headroom: the legend above the curves
    ax.set_xlim(ks[0], ks[-1])
    ax.set_xlabel("k = jM")
    ax.set_ylabel("fraction")
    ax.set_title(f"inside the {what}")
    ax.set_yticks([0, 0.25, 0.5, 0.75, 1.0])
    ax.legend(loc="upper right", fontsize=MIN_FONT_PT)
    ax.grid(True, alpha=0.25)


def _distance_panel(ax: Axes, report: SimulationReport) -> None:
    """Quantiles of ‖x(jM) − x̂(jM)‖ over all runs per M-step, ε and (when in view) the envelopes' network radius."""
    T, M, eps = report.horizon, report.M, report.epsilon
    ks = np.arange(T + 1) * M
    d = report.distances.astype(float)
    q = np.quantile(d, [0.5, 0.99, 1.0], axis=0)
    ax.fill_between(ks, q[0], q[2], color=CONCRETE, alpha=0.12, lw=0)
    for s, lab, ls in zip(q, ("median", "99th percentile", "largest"), (":", "--", "-")):
        ax.plot(ks, s, color=CONCRETE, ls=ls, lw=2.0, label=lab)
    ax.axhline(eps, color="#d62728", lw=1.6, label=f"ε = {eps:g}")
    top = max(eps, float(q[2].max()))
    rad = report.envelope_network_radius
    if rad is not None and math.isfinite(rad):
        if rad <= top * 1.5:
            ax.axhline(rad, color="black", lw=1.2, ls="-.", label=f"envelopes' radius {rad:.3g}")
            top = max(top, rad)
        else:  # far above the data: named, not drawn
            ax.plot([], [], color="black", lw=1.2, ls="-.", label=f"envelopes' radius {rad:.3g} (above)")
    ax.set_ylim(0, 1.6 * top)  # headroom: the legend above the curves
    ax.set_xlim(ks[0], ks[-1])
    ax.set_xlabel("k = jM")
    ax.set_ylabel("‖x(k) − x̂(k)‖ (network)")
    ax.set_title(f"network distance, {report.runs:,} runs")
    ax.legend(loc="upper right", fontsize=MIN_FONT_PT)
    ax.grid(True, alpha=0.25)

