"""Grid pitfalls that are no error but cost the user: no zero input, an initial state off its cell's centre.

Cells are uniform boxes with their centres as representative points (docs/method.md, convention 4), so

- an input box ``[-0.2, 0.2]`` cut into cells of width 0.1 has the inputs ±0.05, ±0.15 and no zero input
  (a controller can never apply "nothing");
- an initial state on a cell edge is a distance ``δ/2`` per axis from its abstract state, which enters
  Theorem 3.2 through V(a, â) (eq. (3.4)) and the envelope's initial error (docs/derivations.md §18).

:func:`grid_hints` reports each with a width that avoids it (the nearest cell count whose grid puts the point
on a centre). Nothing here changes a verdict.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..network.lift import AuxSubsystem, LiftedNetwork
from ..report.members import group_rows
from ..spec import Spec
from ..spec.model import InputPoints, Subsystem

#: a point is on a centre when its offset from the centre is at most this fraction of the cell width
ON_CENTRE = 1e-9
#: cell counts tried on each side of the given one when it is large (the search is O(SEARCH))
SEARCH = 200


@dataclass(frozen=True)
class GridHint:
    """One pitfall: the subsystem, the grid and axis it is on, what it costs and a grid that avoids it."""

    subsystem: str
    field: str  # "grid.input" or "grid.state"
    axis: int
    message: str

    def to_dict(self) -> dict[str, object]:
        return {"subsystem": self.subsystem, "field": self.field, "axis": self.axis, "message": self.message}


def centre_offset(point: float, lo: float, width: float) -> float:
    """Distance (in cell widths, 0 … 0.5) of ``point`` from the nearest cell centre of a grid starting at ``lo``."""
    t = (point - lo) / width - 0.5
    return abs(t - round(t))


def _digits(x: float) -> int:
    """Significant decimal digits ``x`` needs (7 when it needs more than 6)."""
    for k in range(1, 7):
        if abs(float(f"{x:.{k}g}") - x) <= 1e-12 * abs(x):
            return k
    return 7


def width_with_centre(point: float, lo: float, hi: float, count: int) -> float | None:
    """A width (hi − lo)/n, count/2 ≤ n ≤ 2·count (count ± SEARCH when that is wider), whose grid has a centre at ``point``: the one with the fewest
    significant digits, then the n nearest ``count``; None when there is none."""
    span = hi - lo
    low, high = max(2 if count >= 2 else 1, count // 2), 2 * count + 1  # never one cell where there were more
    if high - low > 2 * SEARCH:  # fine grids: the counts nearest the given one
        low, high = max(1, count - SEARCH), count + SEARCH
    fits = [n for n in range(low, high + 1) if centre_offset(point, lo, span / n) <= ON_CENTRE]
    if not fits:
        return None
    return span / min(fits, key=lambda n: (_digits(span / n), abs(n - count)))


def box_with_centre(point: float, lo: float, hi: float, width: float, *, inside: bool) -> tuple[float, float] | None:
    """The box nearest [lo, hi] cut into cells of ``width`` with a centre at ``point``: half a cell in from each end
    (``inside``, for an input set that must not grow) or out (a state set); None if the point is not centred then."""
    shift = -0.5 * width if inside else 0.5 * width
    new = (lo - shift, hi + shift)
    if new[1] - new[0] < (2 - 1e-9) * width or centre_offset(point, new[0], width) > ON_CENTRE:  # ≥ 2 cells
        return None
    return new


def _fmt(x: float) -> str:
    return f"{float(np.round(x, 12)):.6g}"


def grid_hints(spec: Spec, net: LiftedNetwork) -> list[GridHint]:
    """Every subsystem whose input grid misses the zero input (0 inside the input box) or whose initial state is
    not on a state-cell centre, with a width that fixes it.

    Parameters
    ----------
    spec, net
        The spec and its lifted network (``net.subsystems[i]`` is ``spec.subsystems[i]``).
    """
    hints: list[GridHint] = []
    x0 = np.asarray(spec.initial_state, dtype=float)
    offsets = np.asarray(net.state_offsets)
    seen: dict[tuple[object, ...], list[tuple[str, int, str]]] = {}  # equal grids (e.g. count:) are examined once
    for i, (s, a) in enumerate(zip(spec.subsystems, net.subsystems)):
        g = a.state_grid
        seg = x0[int(offsets[i]):int(offsets[i]) + g.dim]
        widths = s.grid.input.tobytes() if isinstance(s.grid.input, np.ndarray) else id(s.grid.input)
        key = (g.lo.tobytes(), g.widths.tobytes(), g.counts.tobytes(), seg.tobytes(), widths, s.input_map is None,
               None if a.input_set is None else a.input_set.tobytes())
        if key not in seen:
            seen[key] = _subsystem_hints(s, a, seg)
        hints.extend(GridHint(a.name, f, d, m) for f, d, m in seen[key])
    return hints


def _subsystem_hints(s: Subsystem, a: AuxSubsystem, x0: np.ndarray) -> list[tuple[str, int, str]]:
    """(field, axis, message) of :func:`grid_hints` for one subsystem, ``x0`` its part of the initial state."""
    hints: list[tuple[str, int, str]] = []
    g = a.state_grid
    for d in range(g.dim):
        lo, hi, w, n = float(g.lo[d]), float(g.hi[d]), float(g.widths[d]), int(g.counts[d])
        point = float(x0[d])
        if not (lo <= point <= hi) or centre_offset(point, lo, w) <= ON_CENTRE:
            continue
        cost = centre_offset(point, lo, w) * w
        fix = width_with_centre(point, lo, hi, n)
        outer = box_with_centre(point, lo, hi, w, inside=False)
        ways = ([f"grid.state {_fmt(fix)} ({round((hi - lo) / fix)} cells)"] if fix else []) + (
            [f"sets.state [{_fmt(outer[0])}, {_fmt(outer[1])}] with width {_fmt(w)}"] if outer else [])
        hints.append(("grid.state", d, (
            f"the initial state {_fmt(point)} (axis {d}) is {_fmt(cost)} from its cell's centre"
            f"{' (on a cell edge)' if abs(cost - w / 2) <= ON_CENTRE * w else ''}: it enters V(a, â) of eq. (3.4) and "
            "the envelope's initial error; "
            + (f"{' or '.join(ways)} puts it on a centre" if ways else "move the initial state to a cell centre"))))
    if isinstance(s.grid.input, InputPoints) or s.grid.input is None or a.input_set is None or s.input_map is not None:
        return hints
    ubox = np.asarray(a.input_set, dtype=float)
    widths = np.broadcast_to(np.asarray(s.grid.input, dtype=float).ravel(), (ubox.shape[0],))
    for d in range(ubox.shape[0]):
        lo, hi, w = float(ubox[d, 0]), float(ubox[d, 1]), float(widths[d])
        if not lo < 0.0 < hi or centre_offset(0.0, lo, w) <= ON_CENTRE:
            continue
        n = max(1, round((hi - lo) / w))
        fix = width_with_centre(0.0, lo, hi, n)
        inner = box_with_centre(0.0, lo, hi, w, inside=True)
        ways = ([f"grid.input {_fmt(fix)} ({round((hi - lo) / fix)} cells)"] if fix else []) + (
            [f"sets.input [{_fmt(inner[0])}, {_fmt(inner[1])}] with width {_fmt(w)}"] if inner else [])
        axis = np.asarray(a.inputs, dtype=float)[:, d]  # the representative inputs cfabs uses
        nearest = float(axis[np.argmin(np.abs(axis))])
        hints.append(("grid.input", d, (
            f"the input grid (width {_fmt(w)} on [{_fmt(lo)}, {_fmt(hi)}], axis {d}) has no zero input: cells are "
            f"centred, the input nearest 0 is {_fmt(nearest)}; "
            + (f"{' or '.join(ways)} contains 0" if ways else "choose an input box and width with 0 at a cell centre"))))
    return hints


def grouped(hints: Sequence[GridHint]) -> list[tuple[list[str], GridHint]]:
    """Hints with the same field, axis and message, one entry naming every subsystem they apply to."""
    groups = group_rows([h.subsystem for h in hints], [(h.field, h.axis, h.message) for h in hints])
    return [(names, hints[first]) for names, first in groups]
