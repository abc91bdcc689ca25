"""Uniform grids, representative points and quantization errors.

convention 4: cells are uniform boxes and representative points
are cell centres. The proofs only use ``||Pi(x) - x|| <= q`` (``eq:Pi_delta``,
``eq:Pi_mu``), so cfabs uses the tight radius q = half the cell diagonal by
default; ``quantization="diameter"`` reproduces the paper's δ = cell diameter.
Convention 5: an ``exact`` internal grid contains every point of
``(G_a)_i * X_hat`` so that ``Pi_w`` is the identity there and β_i = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..errors import ExactGridError

Quantization = Literal["radius", "diameter"]


@dataclass(frozen=True)
class BoxGrid:
    """A uniform grid of ``counts[d]`` cells of width ``widths[d]`` starting at ``lo[d]``."""

    lo: np.ndarray
    widths: np.ndarray
    counts: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.lo.size)

    @property
    def size(self) -> int:
        return int(np.prod(self.counts))

    @property
    def hi(self) -> np.ndarray:
        return self.lo + self.widths * self.counts

    def axis_centres(self, d: int) -> np.ndarray:
        """Cell centres along dimension ``d``."""
        return self.lo[d] + (np.arange(self.counts[d]) + 0.5) * self.widths[d]

    def centres(self) -> np.ndarray:
        """All representative points, shape (size, dim), last dimension fastest."""
        axes = [self.axis_centres(d) for d in range(self.dim)]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def cells(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-coordinate cell index on the unbounded lattice of cells, and whether it lies in the grid.

        The one cell-edge rule: cells are half-open ``[lo + k w, lo + (k + 1) w)`` except the
        grid's last cell along each dimension, which includes ``hi`` (to 1e-12 relative).
        """
        x = np.asarray(x, dtype=float)
        k = np.floor((x - self.lo) / self.widths).astype(np.int64)
        at_top = np.abs(x - self.hi) <= 1e-12 * np.maximum(1.0, np.abs(self.hi))
        k = np.where(at_top & (k == self.counts), self.counts - 1, k)
        return k, (k >= 0) & (k < self.counts)

    def index_of(self, x: np.ndarray) -> np.ndarray:
        """Flat cell index of each point (rows of ``x``); -1 outside the grid (cells as :meth:`cells`)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        k, inside_axes = self.cells(x)
        inside = np.all(inside_axes, axis=1)
        flat = np.ravel_multi_index(tuple(np.clip(k, 0, self.counts - 1).T), tuple(self.counts))
        return np.where(inside, flat, -1)

    def quantize(self, x: np.ndarray) -> np.ndarray:
        """``Pi_x``: the centre of the cell holding each point (NaN rows outside)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        k = np.floor((x - self.lo) / self.widths)
        k = np.clip(k, 0, self.counts - 1)
        out = self.lo + (k + 0.5) * self.widths
        out[self.index_of(x) < 0] = np.nan  # the same cells as index_of (the last one includes hi)
        return out

    def error(self, quantization: Quantization = "radius") -> float:
        """Bound q on ``||Pi(x) - x||`` over the grid (radius or paper's diameter)."""
        diag = float(np.linalg.norm(self.widths))
        return 0.5 * diag if quantization == "radius" else diag


def box_grid(box: np.ndarray, widths: np.ndarray) -> BoxGrid:
    """The grid of a box whose widths divide it exactly (checked by the spec)."""
    w = np.broadcast_to(np.asarray(widths, dtype=float), (box.shape[0],)).copy()
    counts = np.round((box[:, 1] - box[:, 0]) / w).astype(np.int64)
    return BoxGrid(lo=box[:, 0].copy(), widths=w, counts=counts)


def covering_grid(box: np.ndarray, widths: np.ndarray) -> BoxGrid:
    """``ceil(width / β)`` cells of width β centred on each interval of ``box``.

    A degenerate interval (width 0) gets one cell.
    """
    w = np.broadcast_to(np.asarray(widths, dtype=float), (box.shape[0],)).copy()
    span = box[:, 1] - box[:, 0]
    counts = np.maximum(1, np.ceil(span / w - 1e-9)).astype(np.int64)
    centre = 0.5 * (box[:, 0] + box[:, 1])
    return BoxGrid(lo=centre - 0.5 * counts * w, widths=w, counts=counts)


@dataclass(frozen=True)
class InternalGrid:
    """Representative internal inputs: a product of per-dimension uniform point sets.

    Dimension ``d`` has the ``counts[d]`` values ``starts[d] + steps[d] * t``;
    they are materialised only on demand (an exact lattice can be large).

    Attributes
    ----------
    starts, steps, counts : ndarray
        Per internal-input dimension.
    errors : ndarray
        Per-dimension bound on ``|Pi_w(w) - w|`` over the auxiliary set W̃ (radius
        convention); zero for exact grids.
    exact : bool
        Convention 5: every point of ``(G_a)_i * X_hat`` is a representative point.
    """

    starts: np.ndarray
    steps: np.ndarray
    counts: np.ndarray
    errors: np.ndarray
    exact: bool

    @property
    def dim(self) -> int:
        return int(self.counts.size)

    @property
    def size(self) -> int:
        return int(np.prod(self.counts)) if self.dim else 1

    def axis(self, d: int) -> np.ndarray:
        """Representative values along dimension ``d``."""
        return self.starts[d] + self.steps[d] * np.arange(self.counts[d])

    def points(self) -> np.ndarray:
        """All representative points, shape (size, dim), last dimension fastest."""
        if not self.dim:
            return np.zeros((1, 0))
        mesh = np.meshgrid(*[self.axis(d) for d in range(self.dim)], indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def quantize(self, w: np.ndarray, *, extend: bool = False) -> np.ndarray:
        """The one ``Pi_w``: each coordinate of each row of ``w`` to a representative value.

        ``extend=False`` (the finite abstraction): the nearest value of the grid, its index
        clipped to the grid's range. ``extend=True`` (the unbounded extension the proofs use,
        ``cfabs.simulate``): the nearest point of the same lattice with its error clipped to the
        per-dimension bound ``errors`` (exact grids: a 1e-9 step rounding allowance), so
        ``|Pi_w(w) - w| <= errors`` everywhere and points inside the range agree with the
        finite grid.
        """
        w = np.asarray(w, dtype=float)
        if not self.dim:
            return w
        safe = np.where(self.steps > 0, self.steps, 1.0)
        t = np.where(self.steps > 0, np.rint((w - self.starts) / safe), 0.0)
        if not extend:
            return self.starts + self.steps * np.clip(t, 0, self.counts - 1)
        allowance = np.maximum(self.errors, 1e-9 * self.steps)
        return w + np.clip(self.starts + self.steps * t - w, -allowance, allowance)

    def error(self, quantization: Quantization = "radius") -> float:
        """β_i: bound on ``||Pi_w(w) - w||`` (0 for exact grids)."""
        if self.exact:
            return 0.0
        if quantization == "radius":
            return float(np.linalg.norm(self.errors))
        return float(np.linalg.norm(np.where(self.errors > 0, self.steps, 0.0)))


def internal_grid_from_width(W: np.ndarray, widths: np.ndarray) -> InternalGrid:
    """Grid of width β covering W̃ (convention 3), centred on it."""
    g = covering_grid(W, widths)
    span = W[:, 1] - W[:, 0]
    errors = np.where(g.counts == 1, 0.5 * span, 0.5 * g.widths)
    return InternalGrid(starts=g.lo + 0.5 * g.widths, steps=g.widths, counts=g.counts, errors=errors, exact=False)




def _common_step(coeffs: np.ndarray, rtol: float = 1e-9, max_denominator: int = 1000) -> float:
    """Largest h with every coefficient an integer multiple of h.

    With g_min the smallest |coefficient|, each ratio g_j / g_min must be a
    fraction p_j / q_j (q_j <= ``max_denominator``, to ``rtol``); then
    h = g_min / lcm(q_j) (e.g. [2, 3] gives h = 1).
    """
    from fractions import Fraction

    g_min = float(np.min(np.abs(coeffs)))
    lcm = 1
    for r in np.abs(coeffs) / g_min:
        f = Fraction(float(r)).limit_denominator(max_denominator)
        if abs(float(f) - r) > rtol * max(1.0, r):
            break
        lcm = lcm * f.denominator // math.gcd(lcm, f.denominator)
        if lcm > max_denominator:
            break
    else:
        return g_min / lcm
    raise ExactGridError(
        f"coefficients {np.round(coeffs, 12).tolist()} are not integer multiples of one step, so (G_a)_i * X_hat "
        "is not a lattice; use a cell width for grid.internal instead of \"exact\""
    )


def stacked_centres(state_grids: list[BoxGrid]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first centre, last centre, cell width) of every state coordinate of the network, stacked."""
    lo = np.concatenate([g.lo for g in state_grids])
    widths = np.concatenate([g.widths for g in state_grids])
    counts = np.concatenate([g.counts for g in state_grids])
    return lo + 0.5 * widths, lo + (counts - 0.5) * widths, widths


def _row_entries(G_rows: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """(columns, values) of the nonzero entries of each row, dense or CSR (no dense copy of a CSR row)."""
    if hasattr(G_rows, "indptr"):
        csr = G_rows.tocsr()
        out = []
        for r in range(csr.shape[0]):
            cols, vals = csr.indices[csr.indptr[r]:csr.indptr[r + 1]], csr.data[csr.indptr[r]:csr.indptr[r + 1]]
            keep = vals != 0
            order = np.argsort(cols[keep], kind="stable")
            out.append((cols[keep][order], vals[keep][order]))
        return out
    rows = np.atleast_2d(G_rows)
    return [(np.nonzero(row)[0], row[np.nonzero(row)[0]]) for row in rows]


def exact_internal_grid(G_rows: Any, state_grids: list[BoxGrid], max_points: int = 10**7, *,
                        stacked: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> InternalGrid:
    """Lattice that contains ``G_rows * X_hat`` (convention 5).

    For each internal-input dimension r, ``sum_j g_rj x_hat_j`` with
    ``x_hat_j = lo_j + (k_j + 1/2) δ_j`` lies on ``c_r + h_r δ Z`` when every
    involved state coordinate has the same width δ and every nonzero g_rj is an
    integer multiple of h_r. The grid is that lattice between the extreme
    values over the abstract states. ``G_rows`` dense or CSR; ``stacked``: :func:`stacked_centres` of
    ``state_grids``, computed once by a caller that builds many grids (O(nnz) per grid, not O(n)).
    """
    first, last, widths = stacked if stacked is not None else stacked_centres(state_grids)
    entries = _row_entries(G_rows)
    starts = np.zeros(len(entries))
    steps = np.zeros(len(entries))
    npts = np.ones(len(entries), dtype=np.int64)
    for r, (nz, g) in enumerate(entries):
        if nz.size == 0:
            continue
        deltas = widths[nz]
        if not np.allclose(deltas, deltas[0], rtol=1e-12, atol=0):
            raise ExactGridError(
                f"internal dimension {r} combines state coordinates with different cell widths "
                f"{sorted(set(np.round(deltas, 12).tolist()))}; exact interconnection needs equal widths"
            )
        h = _common_step(g)
        vmin = float(np.sum(np.minimum(g * first[nz], g * last[nz])))
        vmax = float(np.sum(np.maximum(g * first[nz], g * last[nz])))
        step = h * float(deltas[0])
        if not (step > 0 and math.isfinite(step) and math.isfinite(vmax - vmin)) or (vmax - vmin) / step > max_points:
            raise ExactGridError(
                f"internal dimension {r}: the exact image [{vmin:.6g}, {vmax:.6g}] has step {step:.3g}, which gives "
                f"no finite lattice of at most {max_points:,} points; use a cell width for grid.internal instead"
            )
        count = int(round((vmax - vmin) / step)) + 1
        if count > max_points:
            raise ExactGridError(
                f"internal dimension {r}: the exact image has {count:,} points (step {step:.3g} over "
                f"[{vmin:.6g}, {vmax:.6g}]); use a cell width for grid.internal instead"
            )
        starts[r], steps[r], npts[r] = vmin, step, count
    return InternalGrid(starts=starts, steps=steps, counts=npts, errors=np.zeros(len(entries)), exact=True)


def input_points_from_width(box: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """Representative inputs: centres of the uniform cells of the input box, one row per input.

    Each centre is the weighted mean (lo (2n − 2k − 1) + hi (2k + 1)) / 2n of the box ends rather than
    lo + (k + ½)·width, so that the middle cell of a symmetric box is exactly 0 (not 2.8e-17: a zero input
    that prints and compares as zero).
    """
    g = box_grid(box, widths)
    axes = []
    for d in range(g.dim):
        n = int(g.counts[d])
        k = np.arange(n, dtype=float)
        lo, hi = float(box[d, 0]), float(box[d, 1])
        axes.append((lo * (2 * n - 2 * k - 1) + hi * (2 * k + 1)) / (2 * n))
    if not axes:
        return g.centres()
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


@dataclass(frozen=True)
class ValueGrid:
    """Representative disturbances d̂ given as points: a product of per-dimension finite value sets in a box.

    ``axes[d]`` holds the sorted values of dimension ``d`` (not necessarily uniform); ``box``
    (q, 2) is the disturbance set 𝔻. Π_d maps each coordinate to its nearest value, so the
    quantisation error γ = sup_{d ∈ 𝔻} min_{d̂} ‖d − d̂‖₂ is exact: per dimension the largest
    distance of a point of [lo, hi] to its nearest value (half the largest gap, or the distance
    of an end of the interval to the nearest value), combined as a 2-norm (derivations §14).
    """

    axes: tuple[np.ndarray, ...]
    box: np.ndarray

    @property
    def dim(self) -> int:
        return len(self.axes)

    @property
    def size(self) -> int:
        return int(np.prod([a.size for a in self.axes])) if self.axes else 1

    @property
    def counts(self) -> np.ndarray:
        return np.array([a.size for a in self.axes], dtype=np.int64)

    @property
    def errors(self) -> np.ndarray:
        """Per dimension: sup over [lo, hi] of the distance to the nearest value."""
        out = np.empty(self.dim)
        for d, v in enumerate(self.axes):
            lo, hi = self.box[d]
            gaps = np.diff(v)
            out[d] = max(v[0] - lo, hi - v[-1], 0.5 * float(gaps.max()) if gaps.size else 0.0, 0.0)
        return out

    def axis(self, d: int) -> np.ndarray:
        return self.axes[d]

    def points(self) -> np.ndarray:
        """All representative points, shape (size, dim), last dimension fastest."""
        if not self.dim:
            return np.zeros((1, 0))
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def quantize(self, w: np.ndarray, *, extend: bool = False) -> np.ndarray:
        """Π_d: each coordinate of each row of ``w`` to its nearest value (``extend`` is accepted and changes nothing)."""
        w = np.array(w, dtype=float)
        for d, v in enumerate(self.axes):
            col = w[..., d]
            k = np.clip(np.searchsorted(v, col), 1, max(1, v.size - 1))
            left, right = v[k - 1], v[np.minimum(k, v.size - 1)]
            w[..., d] = np.where(np.abs(col - left) <= np.abs(right - col), left, right)
        return w

    def error(self, quantization: Quantization = "radius") -> float:
        """γ: bound on ``‖Π_d(d) − d‖₂`` over the box (``diameter``: twice that, as for cell grids)."""
        r = float(np.linalg.norm(self.errors))
        return r if quantization == "radius" else 2.0 * r

    def key_parts(self) -> list[np.ndarray]:
        """Arrays that identify the grid (store.identity)."""
        return [self.box, self.counts, *self.axes]


def value_grid_from_points(points: np.ndarray, box: np.ndarray) -> ValueGrid:
    """The :class:`ValueGrid` of a point list (K, q); the points must form a product of per-dimension values.

    Raises
    ------
    ValueError
        Repeated points, or (q > 1) points that are not every combination of their coordinates' values.
    """
    pts = np.asarray(points, dtype=float)
    uniq = np.unique(pts, axis=0)
    if uniq.shape[0] != pts.shape[0]:
        raise ValueError(f"{pts.shape[0] - uniq.shape[0]} repeated point(s); list each disturbance value once")
    axes = tuple(np.unique(pts[:, d]) for d in range(pts.shape[1]))
    full = int(np.prod([a.size for a in axes]))
    if full != pts.shape[0]:
        raise ValueError(f"the {pts.shape[0]} points are not a grid: their coordinates' values give {full} "
                         "combinations; list every combination (a product of per-dimension values) or use a width")
    return ValueGrid(axes=axes, box=np.asarray(box, dtype=float))
