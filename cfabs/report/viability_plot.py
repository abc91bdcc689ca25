"""The stochastic viability set of a synthesis (issue 25 item 2): value against state with the set marked.

One figure per policy group (:class:`cfabs.control.results.ViabilityCells`):

* 1-D: V_0 against the state (one step per cell), the level α as a horizontal line and the set
  {V_0 ≥ α} shaded, one span per run of adjacent cells;
* 2-D: a heat map of V_0 over the cells and the set's boundary as the 0.5-contour of its indicator
  (linear interpolation between centres puts it on the cell edges);
* n ≥ 3: the projection onto two chosen axes (default the first two), stated in the title: the heat map
  shows max of V_0 over the other axes, so its set {max ≥ α} is exactly the projection of the set.

matplotlib (the ``plot`` extra) is imported lazily and used through :class:`matplotlib.figure.Figure` only
(no pyplot, no global figure registry); PNGs are written atomically (:mod:`cfabs.store.atomic`).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import MissingDependencyError, UsageError
from ..store.atomic import write_file_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..control.results import SynthesisResult, ViabilityCells, ViabilitySet
    from ..network.grid import BoxGrid

DPI = 110


def _figure_class() -> Any:
    """:class:`matplotlib.figure.Figure` (the ``plot`` extra), imported on first use."""
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise MissingDependencyError("plotting needs matplotlib: pip install 'cfabs[plot]'") from None
    return Figure


def projection(value: np.ndarray, counts: Sequence[int], axes: tuple[int, int]) -> np.ndarray:
    """V_0 on the grid (``counts``, last axis fastest) projected onto ``axes``: the max over the other axes.

    For n ≤ 2 and ``axes`` = (0, 1) this is the value itself as a (counts[0], counts[1]) array.
    """
    v = np.asarray(value, dtype=float).reshape(tuple(int(c) for c in counts))
    i, j = axes
    other = tuple(k for k in range(v.ndim) if k not in (i, j))
    p = v.max(axis=other) if other else v
    return p if i < j else p.T


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of every run of True in ``mask``."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist()))


def viability_figure(cells: ViabilityCells, grid: BoxGrid, *, axes: tuple[int, int] = (0, 1), title: str = "",
                     objective: str = "") -> Figure:
    """The figure of one group's viability set (module docstring), not saved.

    Parameters
    ----------
    cells : ViabilityCells
    grid : BoxGrid
        The members' state grid.
    axes : (int, int)
        The two state axes of the heat map for n ≥ 3 (ignored for n ≤ 2).
    title, objective : str
        Figure title and the name of the objective (axis label).

    Raises
    ------
    UsageError
        ``axes`` are not two different axes of the grid.
    MissingDependencyError
        matplotlib is not installed.
    """
    Figure = _figure_class()
    n = grid.dim
    alpha = cells.alpha
    value = np.asarray(cells.value, dtype=float)
    inset = value >= alpha
    label = f"V₀ ({objective})" if objective else "V₀"
    fig = Figure(figsize=(7.5, 4.8), constrained_layout=True)
    ax = fig.subplots()
    if n == 1:
        edges = np.concatenate([cells.lo[:, 0], cells.hi[-1:, 0]])
        ax.stairs(value, edges, baseline=None, color="C0", linewidth=1.5, label=label)
        ax.axhline(alpha, color="C3", linestyle="--", linewidth=1.0, label=f"α = {alpha:g}")
        for k, (a, b) in enumerate(_runs(inset)):
            ax.axvspan(float(cells.lo[a, 0]), float(cells.hi[b, 0]), color="C2", alpha=0.25,
                       label="V₀ ≥ α" if k == 0 else None)
        ax.set_xlabel("x")
        ax.set_ylabel(label)
        ax.set_ylim(-0.02, 1.02)
        ax.legend(loc="best", fontsize="small")
        what = ""
    else:
        i, j = (0, 1) if n == 2 else (int(axes[0]), int(axes[1]))
        if i == j or not (0 <= i < n and 0 <= j < n):
            raise UsageError(f"the projection needs two different state axes in 0..{n - 1}, found {axes}",
                             "viability")
        P = projection(value, [int(c) for c in grid.counts], (i, j))  # (n_i, n_j)
        ei = grid.lo[i] + np.arange(grid.counts[i] + 1) * grid.widths[i]
        ej = grid.lo[j] + np.arange(grid.counts[j] + 1) * grid.widths[j]
        mesh = ax.pcolormesh(ei, ej, P.T, vmin=0.0, vmax=1.0, cmap="viridis", shading="flat")
        fig.colorbar(mesh, ax=ax, label=label if n == 2 else f"max of {label} over the other axes")
        ind = (P >= alpha).astype(float)
        if ind.min() < 0.5 < ind.max():
            ci, cj = grid.axis_centres(i), grid.axis_centres(j)
            ax.contour(ci, cj, ind.T, levels=[0.5], colors="white", linewidths=1.5)
        ax.set_xlabel(f"x[{i}]")
        ax.set_ylabel(f"x[{j}]")
        what = "" if n == 2 else f"; projection onto axes ({i}, {j}): max over the other {n - 2}"
    ax.set_title(f"{title}{': ' if title else ''}V₀ ≥ {alpha:g} on {int(inset.sum())}/{value.size} cells{what}",
                 fontsize="small")
    return fig


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def plot_viability(result: SynthesisResult, vs: ViabilitySet, out_dir: str | Path, *,
                   axes: tuple[int, int] = (0, 1)) -> list[Path]:
    """Write one PNG per policy group, ``viability-<policy file stem>.png`` in ``out_dir`` (atomically).

    Raises
    ------
    MissingDependencyError
        matplotlib is not installed.
    OutputPathError, OutputError
        ``out_dir`` cannot be written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    grids = {a.name: a.state_grid for a in result.lifted.subsystems}
    written = []
    for c in vs.groups:
        names = c.members[0] + (f" … {c.members[-1]} (×{len(c.members)})" if len(c.members) > 1 else "")
        fig = viability_figure(c, grids[c.members[0]], axes=axes, objective=vs.objective.name,
                               title=f"{result.spec.name}: {names}, T = {vs.horizon}")
        path = out / f"viability-{Path(c.file).stem}.png"
        written.append(write_file_atomic(path, _png(fig), option="--plot"))
    return written
