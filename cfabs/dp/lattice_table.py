"""Batched position tables of the implicit lattice DP (:mod:`cfabs.dp.lattice`): Q-values without rows.

Axis d's masses for (x̂, ŵ, ν̂) sit in lattice row ``r_d`` (a ν̂/ŵ/x̂ base that is not on the lattice)
at position ``p_d = span_d − x_off_d − u_off_d − w_off_d``. Only the row tuples (r_0, …, r_{D−1})
that some (x̂, ŵ, ν̂) uses are computed (a tree of partial tuples, last axis first), so ν̂ outside the
lattice on several axes costs n_u tables, not n_u^D: ``H[b, p_{D−1}, …, p_0] = Σ_j Π_d C_d[r_d(b),
p_d + Q_d j_d] v[j] + v_sink (1 − Π_d (1 − S_d[r_d(b), p_d]))`` by one batched matrix product (or FFT)
per axis. Plans with a lattice per x̂ batch a chunk of x̂ the same way.

Memory plan (issue 22, :func:`make_index`): every array is planned against ``max_memory`` (default half the
available memory, :func:`cfabs.store.sizing.default_run_memory`). The dense layout above (every position
0 … span_d) is kept when it is small, or when it fits and a cost model finds it fastest; otherwise the tables are
*pieces* of (x̂, ŵ, ν̂) ranges, each holding only the positions its items use along each axis (a sorted set,
computed by gathered Toeplitz products, or a range), sized by the cost model and split until each fits; a
budget below the smallest piece (one x̂, one ŵ, one ν̂) is refused before any work (:func:`least_memory`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.fft as sfft
from numpy.lib.stride_tricks import as_strided
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from ..abstraction.mdp import AxisPlan, KernelPlan
from ..errors import AbstractionError, InternalError

#: elements of a (x̂ chunk, ŵ, ν̂) gather held at once
GATHER_FLOATS = 2**22
#: floats of one batched position table (and its intermediate passes) held at once
TABLE_FLOATS = 2**23

Lattices = Sequence[tuple[Any, Any] | None]


def _corr_cost(B: int, M: int, P: int, N: int, Q: int, L: int) -> tuple[float, float]:
    """(direct, fft) cost estimates in multiply-adds of one batched axis pass."""
    n = sfft.next_fast_len(-(-L // Q), real=True)
    lg = 2.5 * math.log2(max(n, 2))
    return float(B) * M * P * N, B * Q * n * (lg + 1) + B * M * (Q * n * (lg + 4))


def correlate(C: np.ndarray, X: np.ndarray, Q: int, P: int, method: str = "auto",
              extra: np.ndarray | None = None, max_floats: int | None = None, small: bool = False) -> np.ndarray:
    """``out[b, m, p] = Σ_j C[b, p + Q j] X[b, m, j]`` for p < P: C (B or 1, L), X (B or 1, M, N) -> (B, M, P).

    ``extra`` (B or 1, P): X has N + 1 columns and the last one multiplies ``extra[b, p]`` (the sink's
    in-grid mass, :func:`table`). ``method`` "direct" (a batched product with the Toeplitz view of C),
    "fft" or "auto" (cheaper by cost). ``max_floats`` bounds the FFT's temporaries (it runs over blocks of m);
    ``small``: the direct product in blocks of :func:`small_matmul` (the memory plan's pieces).
    """
    B, L = C.shape
    Bx, M, N = X.shape
    N -= extra is not None
    Bo = max(B, Bx)
    if method == "auto":
        d, f = _corr_cost(Bo, M, P, N, Q, L)
        method = "direct" if d <= f else "fft"
    if method == "direct":
        Cc = np.asarray(C, dtype=float)
        s0, s1 = Cc.strides
        Tp = as_strided(Cc, shape=(B, N, P), strides=(s0, s1 * Q, s1), writeable=False)
        if extra is not None:
            Tp = np.concatenate([Tp, extra[:, None, :]], axis=1)
        if not small:
            return np.matmul(X, Tp)
        res = np.empty((Bo, M, P))
        small_matmul(X, Tp, res)
        return res
    T = -(-L // Q)
    nq = -(-P // Q)
    A = np.zeros((B, T * Q))
    A[:, :L] = C
    n = sfft.next_fast_len(T, real=True)
    FA = sfft.rfft(A.reshape(B, T, Q), n=n, axis=1)  # (B, n', Q)
    del A
    out = np.empty((Bo, M, P))
    step = M if max_floats is None else max(1, max_floats // max(1, fft_floats(Bo, 1, n, Q)))
    for m0 in range(0, M, step):
        m1 = min(M, m0 + step)
        FV = sfft.rfft(X[:, m0:m1, N - 1::-1], n=n, axis=2)  # (B|1, m, n')
        o = sfft.irfft(FV[:, :, :, None] * FA[:, None], n=n, axis=2)[:, :, N - 1:N - 1 + nq, :]
        out[:, m0:m1] = o.reshape(o.shape[0], m1 - m0, nq * Q)[:, :, :P]
    if extra is not None:
        out += X[:, :, N:] * extra[:, None, :]
    return out


def fft_floats(B: int, M: int, n: int, Q: int) -> int:
    """Floats the FFT path of :func:`correlate` holds at once for B x M rows (the product, its inverse, the slice)."""
    return B * M * Q * (3 * (n // 2 + 1) + 2 * n)


def correlate_at(C: np.ndarray, X: np.ndarray, Q: int, pos: np.ndarray, extra: np.ndarray | None = None,
                 max_floats: int | None = None) -> np.ndarray:
    """``out[b, m, s] = Σ_j C[b, pos[s] + Q j] X[b, m, j]`` at the positions ``pos`` alone: (B, M, pos.size).

    As :func:`correlate` (``extra`` (B or 1, pos.size)), by batched products with the gathered Toeplitz
    columns, ``max_floats`` of them at a time.
    """
    B = C.shape[0]
    Bx, M, N = X.shape
    N -= extra is not None
    out = np.empty((max(B, Bx), M, pos.size))
    j = Q * np.arange(N, dtype=np.int64)
    step = pos.size if max_floats is None else max(1, max_floats // max(1, B * (N + 1)))
    Cc = np.asarray(C, dtype=float)
    for s0 in range(0, pos.size, step):
        s1 = min(pos.size, s0 + step)
        Tp = Cc[:, j[:, None] + pos[None, s0:s1]]  # (B, N, s)
        if extra is not None:
            Tp = np.concatenate([Tp, extra[:, None, s0:s1]], axis=1)
        small_matmul(X, Tp, out[:, :, s0:s1])
    return out


#: multiply-adds of the largest product :func:`small_matmul` hands to BLAS at once: OpenBLAS runs a product above
#: 2^18 of them on all its threads, and waking these for each of many small products of the memory plan's pieces
#: costs more than they gain, up to milliseconds per product on a busy machine (bench/bench_lattice_memory.py)
SMALL_MADDS = 2**18


def small_matmul(X: np.ndarray, Tp: np.ndarray, out: np.ndarray) -> None:
    """``out[...] = X @ Tp`` (batched (B|1, M, N) @ (B|1, N, P)) in column blocks of at most SMALL_MADDS per product."""
    M, N = X.shape[1], X.shape[2]
    P = Tp.shape[2]
    step = max(1, SMALL_MADDS // max(1, M * N))
    for p0 in range(0, P, step):
        out[:, :, p0:p0 + step] = np.matmul(X, Tp[:, :, p0:p0 + step])


@dataclass(frozen=True)
class Tree:
    """Row tuples in use: per axis d (level d), the lattice row and parent (level d + 1) of each partial tuple.

    ``leaf`` maps every item (x̂ of the chunk, ŵ in the mask, ν̂; broadcastable) to its level-0 tuple.
    """

    rows: tuple[np.ndarray, ...]
    parent: tuple[np.ndarray, ...]
    leaf: np.ndarray


def axis_keys(plan: KernelPlan, nxl: int, iw: np.ndarray, nu: int | np.ndarray) -> list[np.ndarray]:
    """Per axis, the row of each (x̂ local < ``nxl`` if x_outer, ŵ ∈ ``iw``, ν̂) in the stacked lattice.

    ``nu``: the number of inputs (all ν̂) or the ν̂ indices themselves.
    """
    iu = np.arange(nu, dtype=np.int64) if isinstance(nu, int | np.integer) else np.asarray(nu, dtype=np.int64)
    keys = []
    for a in plan.axes:
        R = a.nb_u * a.nb_w
        k = np.zeros((1, 1, 1), dtype=np.int64)
        if a.x_outer:
            k = k + (np.arange(nxl, dtype=np.int64) * R).reshape(-1, 1, 1)
        if a.u_outer:
            k = k + (iu * a.nb_w).reshape(1, 1, -1)
        if a.w_outer:
            k = k + iw.astype(np.int64).reshape(1, -1, 1)
        keys.append(k)
    return keys


def make_tree(keys: list[np.ndarray]) -> Tree:
    """The tree of distinct partial row tuples (last axis first) of broadcastable per-axis ``keys``."""
    shape = np.broadcast_shapes(*(k.shape for k in keys))
    idx = np.zeros(shape, dtype=np.int64)
    nb = 1
    rows: list[np.ndarray] = []
    parent: list[np.ndarray] = []
    for k in reversed(keys):
        code = np.broadcast_to(k, shape) * nb + idx
        uniq, inv = np.unique(code, return_inverse=True)
        rows.append(uniq // nb)
        parent.append(uniq % nb)
        idx, nb = inv.reshape(shape), uniq.size
    return Tree(tuple(rows[::-1]), tuple(parent[::-1]), idx)


def stage_floats(plan: KernelPlan, nb_per_level: Sequence[int]) -> int:
    """Largest float count held by one pass of :func:`table` (input gather + output) for these tuple counts."""
    N = [a.count for a in plan.axes]
    P = [a.span + 1 for a in plan.axes]
    big = 0
    for d in range(len(N)):
        M = int(np.prod(N[:d], dtype=np.int64)) * int(np.prod(P[d + 1:], dtype=np.int64))
        big = max(big, nb_per_level[d] * M * (N[d] + P[d]))
    return big


@dataclass(frozen=True)
class Span:
    """The positions of one axis a table holds: ``lo + arange(size)`` (``pos`` None) or the sorted ``pos``."""

    lo: int
    size: int
    pos: np.ndarray | None = None

    def rank(self, p: np.ndarray) -> np.ndarray:
        """Index in the table of each position ``p`` (every one held)."""
        return p - self.lo if self.pos is None else np.searchsorted(self.pos, p)


def full_spans(plan: KernelPlan) -> tuple[Span, ...]:
    """Every position of every axis, 0 … span_d (the table of :func:`make_index`'s dense layout)."""
    return tuple(Span(0, a.span + 1) for a in plan.axes)


def table(plan: KernelPlan, Cs: Sequence[np.ndarray], Ss: Sequence[np.ndarray], tree: Tree, v_ext: np.ndarray,
          method: str = "auto", spans: Sequence[Span] | None = None, max_floats: int | None = None) -> np.ndarray:
    """``H[b, p_{D−1}, …, p_0]`` (module docstring) for the level-0 tuples b of ``tree``, flat per b.

    ``Cs[d]`` (rows, L_d) and ``Ss[d]`` (rows, P_d) are axis d's stacked lattices, indexed by ``tree.rows[d]``.
    ``spans`` (default :func:`full_spans`): the positions held per axis, a range or a sorted set (computed
    by gathered Toeplitz products, :func:`correlate_at`); ``max_floats`` bounds the temporaries of each pass.
    """
    axes = plan.axes
    D = len(axes)
    sp = full_spans(plan) if spans is None else tuple(spans)
    dims = [a.count for a in axes]
    nx = int(np.prod(dims))
    v = np.asarray(v_ext, dtype=float)
    vs = float(v[nx])
    ext = vs != 0.0 and D > 1  # 1 − Π_d (1 − S_d) by one more column per axis: K_d[N_d, p] = 1 − S_d[p]
    if ext:
        X = np.zeros((1, *(n + 1 for n in dims)))
        inner: tuple[int | slice, ...] = (0, *(slice(0, n) for n in dims))
        X[inner] = v[:nx].reshape(dims)
        X[(0, *dims)] = -vs
    else:
        X = v[:nx].reshape((1, *dims))  # (nb, N_0, …, N_d, P_{D-1}, …, P_{d+1})
    for d in range(D - 1, -1, -1):
        a, s = axes[d], sp[d]
        X2 = np.moveaxis(X, 1 + d, -1)
        rest = X2.shape[1:-1]
        X2 = X2.reshape(X2.shape[0], -1, a.count + ext)
        if X2.shape[0] > 1:
            X2 = X2[tree.parent[d]]
        rows = tree.rows[d]
        if X2.shape[0] == rows.size > 1 and bool(np.all(rows == rows[0])):
            rows = rows[:1]  # one lattice row for every tuple: broadcast it
        first = s.lo
        last = s.lo + s.size - 1 if s.pos is None else int(s.pos[-1])
        if s.pos is None and s.lo == 0 and s.size == a.span + 1:
            C = np.asarray(Cs[d])[rows]  # the whole lattice (the dense layout, as before the memory plan)
        else:  # the columns these positions read
            C = np.asarray(Cs[d])[rows, first:last + a.Q * (a.count - 1) + 1]
        if s.pos is None:
            extra = 1.0 - np.asarray(Ss[d])[rows, first:first + s.size] if ext else None
            Y = correlate(C, X2, a.Q, s.size, method, extra, max_floats, small=spans is not None)
        else:
            extra = 1.0 - np.asarray(Ss[d])[rows[:, None], s.pos[None, :]] if ext else None
            Y = correlate_at(C, X2, a.Q, s.pos - first, extra, max_floats)
        del X2, C
        X = Y.reshape((Y.shape[0], *rest, s.size))
    if ext:
        X += vs
    elif vs != 0.0:
        s0 = sp[0]
        S0 = np.asarray(Ss[0])[tree.rows[0]]
        X = X + vs * (S0[:, s0.lo:s0.lo + s0.size] if s0.pos is None else S0[:, s0.pos])
    return np.ascontiguousarray(X).reshape(X.shape[0], -1)


# ----------------------------------------------------------------------------- min / max over ŵ


def _ap(values: np.ndarray) -> tuple[int, int, int] | None:
    """(start, step, count) when the sorted unique ``values`` are an arithmetic progression, else None."""
    u = np.unique(values)
    if u.size == 1:
        return int(u[0]), 1, 1
    d = np.diff(u)
    return (int(u[0]), int(d[0]), int(u.size)) if np.all(d == d[0]) else None


def trailing(H: np.ndarray, axis: int, step: int, k: int, op: str) -> np.ndarray:
    """``out[.., p, ..] = op_{i<k} H[.., p - step i, ..]`` along ``axis`` (valid for p ≥ step (k - 1))."""
    if k <= 1:
        return H
    X = np.moveaxis(H, axis, -1)
    P = X.shape[-1]
    nm = -(-P // step)
    pad = nm * step - P
    if pad:
        X = np.concatenate([X, np.repeat(X[..., -1:], pad, axis=-1)], axis=-1)
    X = X.reshape(X.shape[:-1] + (nm, step))
    f = minimum_filter1d if op == "min" else maximum_filter1d
    Y = f(X, size=k, axis=-2, origin=(k - 1) // 2, mode="nearest")
    Y = Y.reshape(Y.shape[:-2] + (nm * step,))[..., :P]
    return np.moveaxis(Y, -1, axis)


@dataclass(frozen=True)
class Piece:
    """One table of the memory plan: x̂ in ``xs:xe``, the masked ŵ ``iw[ws:we]``, ν̂ in ``us:ue``, at ``spans``.

    ``spans`` and ``tree`` None: built at each use (:func:`piece_layout`; more pieces than the cache holds).
    ``flat`` (when cached): the table position of every (x̂, ŵ, ν̂) of the piece, shape (xe − xs, we − ws, ue − us).
    """

    xs: int
    xe: int
    ws: int
    we: int
    us: int
    ue: int
    spans: tuple[Span, ...] | None
    tree: Tree | None
    flat: np.ndarray | None = None

    @property
    def box(self) -> tuple[int, int, int, int, int, int]:
        return self.xs, self.xe, self.ws, self.we, self.us, self.ue


@dataclass(frozen=True)
class Index:
    """Table positions of every (x̂, ŵ ∈ mask, ν̂), the ŵ window when it applies, the x̂ chunking and the memory plan.

    A flat position is ``leaf · table_size + base_x[x̂] + pos_uw[ŵ, ν̂]`` (``leaf`` from the chunk's tree).
    ``pieces`` None: the dense layout (chunks of ``chunk`` x̂, every position, :func:`tables`); else the
    tables of the memory plan (:func:`piece_tables`). ``budget`` (bytes) bounds what the DP allocates beyond its
    inputs; ``estimate`` is the layout's peak, within it; ``limits`` bound the passes' temporaries.
    """

    iw: np.ndarray  # ŵ indices in the mask
    base_x: np.ndarray  # (n_x,)
    pos_uw: np.ndarray  # (n_w in mask, n_u)
    window: tuple[tuple[int, int, int], ...] | None  # per axis (start, step, count) of the ŵ offsets
    pos_u0: np.ndarray | None  # (n_u,) position of ν̂ at ŵ offset 0 (window path)
    table_size: int  # Π_d P_d
    sizes: tuple[int, ...]  # P_d = span_d + 1 per axis
    chunk: int  # x̂ per batched table (n_x when x̂ shares the lattice)
    trees: dict[int, Tree]  # by chunk length
    budget: int = 0
    limits: Limits | None = None
    shared: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # computed lattices, by axis
    keep_x: bool = False  # keep every x̂'s computed lattices in ``shared`` (they fit the budget)
    pending: Pending | None = None  # the search for pieces, run at the first use of ``pieces`` (not for bnb)
    state: dict[str, Any] = field(default_factory=dict)  # "pieces", "estimate": set by make_index or the search

    @property
    def pieces(self) -> tuple[Piece, ...] | None:
        """The memory plan's pieces (None: the dense layout); searched for at first use."""
        self._resolve()
        return self.state.get("pieces")

    @property
    def estimate(self) -> int:
        """Peak bytes of the layout's tables and kept structures, within ``budget`` less the reserves."""
        self._resolve()
        return int(self.state["estimate"])

    def _resolve(self) -> None:
        p = self.pending
        if p is None or "pieces" in self.state:
            return
        c, ns, _ = _search(p.plan, self.iw, p.dims, p.lim, p.ext, p.room)
        if p.dense_ns is None or ns < p.dense_ns:
            pieces, peak = _build(p.plan, self.iw, p.dims, c, p.lim, p.ext, p.room, p.cache)
            self.state.update(pieces=pieces, estimate=8 * peak + p.extra)
        else:
            self.state.update(pieces=None)


@dataclass(frozen=True)
class Pending:
    """What the search for pieces needs: ``dense_ns`` None when the dense layout does not fit."""

    plan: KernelPlan
    dims: tuple[int, int, int]
    lim: Limits
    ext: bool
    room: int
    cache: int
    dense_ns: float | None
    extra: int  # bytes kept besides the pieces (every x̂'s lattices)


# ----------------------------------------------------------------------------- the memory plan

#: cost model of the memory plan in nanoseconds (2-core Xeon, bench/bench_lattice_memory.py): a multiply-add of a
#: batched product, a unit of :func:`_corr_cost`'s FFT estimate, a float written or copied, an (x̂, ŵ, ν̂) gathered,
#: and the fixed overhead of one table (its D passes and its gather)
NS_MADD, NS_FFT, NS_FLOAT, NS_ITEM, NS_PIECE = 0.15, 0.6, 1.0, 10.0, 150e3
#: an axis holds a sorted set of positions (a gathered Toeplitz) when the set is at most this share of its range
SPARSE_SHARE = 0.25
#: share of the table budget the cached trees and positions of the pieces may take (and every x̂'s lattices)
CACHE_SHARE = 0.125
#: bytes the cached trees and table positions of the pieces take at most
CACHE_MAX = 2**28
#: floats of dense tables per DP step below which the dense layout is taken without a search
DENSE_OK = TABLE_FLOATS


@dataclass(frozen=True)
class Limits:
    """What one pass may hold besides its input and output: ``corr`` floats of temporaries, ``gather`` items."""

    corr: int
    gather: int


def memory_budget(max_memory: int | None) -> int:
    """``max_memory`` in bytes, or the default: :func:`cfabs.store.sizing.default_run_memory` (half the available)."""
    from ..store.sizing import default_run_memory

    return default_run_memory() if max_memory is None else int(max_memory)


def _limits(table_bytes: int) -> Limits:
    f = max(1, table_bytes // 8)
    return Limits(corr=int(min(TABLE_FLOATS // 4, max(1024, f // 16))), gather=int(min(GATHER_FLOATS, max(256, f // 64))))


def _prod(xs: Iterable[int]) -> int:
    out = 1
    for x in xs:
        out *= int(x)
    return out


def _outer_sizes(plan: KernelPlan, cx: int, cw: int, cu: int) -> tuple[list[int], list[int], int]:
    """(tuples per level, lattice rows per axis, broadcast items of the keys) of a piece of cx x cw x cu items.

    Exact: an axis's row is an injective function of the (x̂, ŵ, ν̂) components off its lattice.
    """
    size = {"x": cx, "u": cu, "w": cw}
    comps = [{c for c, o in (("x", a.x_outer), ("u", a.u_outer), ("w", a.w_outer)) if o} for a in plan.axes]
    D = len(comps)
    levels, seen = [0] * D, set()  # type: tuple[list[int], set[str]]
    for d in range(D - 1, -1, -1):
        seen |= comps[d]
        levels[d] = _prod(size[c] for c in seen)
    return levels, [_prod(size[c] for c in cs) for cs in comps], _prod(size[c] for c in seen)


def _distinct(values: np.ndarray) -> np.ndarray:
    return np.unique(values) if values.size > 1 else np.asarray(values, dtype=np.int64).reshape(-1)


def _axis_parts(a: AxisPlan, iw: np.ndarray, xs: int, xe: int, ws: int, we: int, us: int, ue: int) -> list[np.ndarray]:
    """The distinct x̂, ν̂ and ŵ offsets of a piece along one axis (sorted)."""
    return [_distinct(a.x_off[xs:xe]), _distinct(a.u_off[us:ue]), _distinct(a.w_off[iw[ws:we]])]


def _span_bound(a: AxisPlan, parts: list[np.ndarray]) -> tuple[int, bool, int]:
    """(positions, held as a set, lattice columns read) of a piece: an upper bound of :func:`_span`'s."""
    ext = sum(int(p[-1] - p[0]) for p in parts) + 1
    n = _prod(p.size for p in parts)
    cols = ext + a.Q * (a.count - 1)
    return (n, True, cols) if n <= SPARSE_SHARE * ext else (ext, False, cols)


def _span(a: AxisPlan, parts: list[np.ndarray]) -> Span:
    """The positions span − x_off − u_off − w_off of a piece: their sorted set, or their range when that is dense."""
    hi = sum(int(p[-1]) for p in parts)
    ext = hi - sum(int(p[0]) for p in parts) + 1
    if _prod(p.size for p in parts) > SPARSE_SHARE * ext:
        return Span(a.span - hi, ext)
    s = parts[0]
    for p in parts[1:]:
        s = np.unique(np.add.outer(s, p).ravel())
    pos = (a.span - s)[::-1].astype(np.int64)
    return Span(int(pos[0]), int(pos.size), np.ascontiguousarray(pos))


def _estimate(plan: KernelPlan, sizes: Sequence[int], sets: Sequence[bool], cols: Sequence[int], levels: Sequence[int],
              rows: Sequence[int], ext: bool, lim: Limits, items: int, xlat: int, window: bool,
              tree: int = 0) -> tuple[int, float]:
    """(peak floats, nanoseconds) of one table of these sizes and its gather (:func:`table`, :func:`reduce_piece`).

    Peak per pass: the previous stage, the reordered and gathered input, the lattice rows read, the output and
    the pass's temporaries (bounded by ``lim.corr``); then the table's final copy and the gather of ``items``.
    ``xlat``: floats of the piece's own per-x̂ lattices; ``window``: room for the sliding-window reduction;
    ``tree``: floats of the piece's tree (its leaf and the tuples of every level).
    """
    axes = plan.axes
    D = len(axes)
    Ne = [a.count + ext for a in axes]
    held = _prod(Ne)
    peak, ns = held, NS_PIECE
    for d in range(D - 1, -1, -1):
        a = axes[d]
        Bin, B = (levels[d + 1] if d + 1 < D else 1), levels[d]
        M = _prod(Ne[:d]) * _prod(sizes[d + 1:])
        S, N = int(sizes[d]), Ne[d]
        cin, gath, out = Bin * M * N, (B * M * N if Bin > 1 else 0), B * M * S
        crow = rows[d] * (cols[d] + (S if ext else 0))
        if sets[d]:
            step = max(1, lim.corr // max(1, rows[d] * (N + 1)))
            temp = rows[d] * (N + 1) * min(S, step) + B * M * min(S, step)
            ns += NS_MADD * B * M * S * N + NS_FLOAT * rows[d] * N * S
        else:
            dc, fc = _corr_cost(B, M, S, a.count, a.Q, cols[d])
            if dc <= fc:  # the Toeplitz view with the sink's column, and a block of small_matmul
                temp = (rows[d] * (N + 1) * S if ext else 0) + B * M * min(S, max(1, SMALL_MADDS // max(1, M * N)))
                ns += NS_MADD * dc
            else:
                T = -(-cols[d] // a.Q)
                n = sfft.next_fast_len(T, real=True)
                one = fft_floats(B, 1, n, a.Q)
                temp = rows[d] * (T * a.Q + 2 * (n // 2 + 1) * a.Q) + max(one, min(lim.corr, M * one))
                ns += NS_FFT * fc
        ns += NS_FLOAT * (cin + gath + out)
        peak = max(peak, held + cin + gath + crow + out + temp)
        held = out
    g = min(items, lim.gather)
    peak = max(peak, 3 * held, held + 6 * g + (3 * held if window else 0))
    peak = max(peak + tree, 6 * tree)  # the tree, kept during the passes (and the temporaries that build it)
    ns += NS_ITEM * items * (1 + 0.5 * sum(sets))
    return int(peak + xlat), ns


def _xlat(plan: KernelPlan, cx: int) -> int:
    """Floats of the stacked per-x̂ lattices (C and S) of cx x̂ and of computing one x̂'s."""
    per = sum(a.nb_u * a.nb_w * (a.L + a.span + 1) for a in plan.axes if a.x_outer)
    return cx * per + 6 * max((a.lattice_floats for a in plan.axes if a.x_outer), default=0)


def shared_floats(plan: KernelPlan) -> int:
    """Floats of the lattices all x̂ share (held for the whole programme) and of computing them."""
    sh = [a for a in plan.axes if not a.x_outer]
    return sum(a.nb_u * a.nb_w * (a.L + a.span + 1) for a in sh) + 6 * max((a.lattice_floats for a in sh), default=0)


def _dense_estimate(plan: KernelPlan, iw: np.ndarray, nu: int, chunk: int, lim: Limits, ext: bool,
                    window: bool) -> tuple[int, float, int]:
    """(peak floats of a chunk, nanoseconds per DP step, table floats per step) of the dense layout."""
    nx = plan.shape[0]
    levels, rows, nb = _outer_sizes(plan, chunk, iw.size, nu)
    sizes = [a.span + 1 for a in plan.axes]
    cols = [a.L for a in plan.axes]
    f, ns = _estimate(plan, sizes, [False] * len(sizes), cols, levels, rows, ext, lim, chunk * iw.size * nu,
                      _xlat(plan, chunk), window, nb + 2 * sum(levels))
    k = -(-nx // chunk)
    return f, ns * k, k * levels[0] * _prod(sizes)


def _grid_pieces(dims: tuple[int, int, int], c: tuple[int, int, int]) -> Iterator[tuple[int, int, int, int, int, int]]:
    for xs in range(0, dims[0], c[0]):
        for ws in range(0, dims[1], c[1]):
            for us in range(0, dims[2], c[2]):
                yield xs, min(dims[0], xs + c[0]), ws, min(dims[1], ws + c[1]), us, min(dims[2], us + c[2])


def _piece_estimate(plan: KernelPlan, iw: np.ndarray, box: tuple[int, int, int, int, int, int], lim: Limits,
                    ext: bool) -> tuple[int, float]:
    xs, xe, ws, we, us, ue = box
    cx, cw, cu = xe - xs, we - ws, ue - us
    levels, rows, nb = _outer_sizes(plan, cx, cw, cu)
    b = [_span_bound(a, _axis_parts(a, iw, *box)) for a in plan.axes]
    return _estimate(plan, [x[0] for x in b], [x[1] for x in b], [x[2] for x in b], levels, rows, ext, lim,
                     cx * cw * cu, _xlat(plan, cx), False, nb + 2 * sum(levels) + sum(x[0] for x in b if x[1]))


def _evaluate(plan: KernelPlan, iw: np.ndarray, dims: tuple[int, int, int], c: tuple[int, int, int], lim: Limits,
              ext: bool) -> tuple[float, int]:
    """(nanoseconds per DP step, peak floats) of the grid of pieces of size ``c``, from three full pieces."""
    counts = [-(-n // k) for n, k in zip(dims, c)]
    full = [max(0, n // k - 1) for n, k in zip(dims, c)]  # the last full piece along each dimension
    picks = {tuple(0 for _ in c), tuple(f // 2 for f in full), tuple(full)}
    peak, ns = 0, 0.0
    for pk in picks:
        s = [p * k for p, k in zip(pk, c)]
        box = (s[0], min(dims[0], s[0] + c[0]), s[1], min(dims[1], s[1] + c[1]), s[2], min(dims[2], s[2] + c[2]))
        f, t = _piece_estimate(plan, iw, box, lim, ext)
        peak, ns = max(peak, f), ns + t
    return ns / len(picks) * _prod(counts), peak


def _search(plan: KernelPlan, iw: np.ndarray, dims: tuple[int, int, int], lim: Limits, ext: bool,
            floats: int) -> tuple[tuple[int, int, int], float, int]:
    """Piece sizes (x̂, ŵ, ν̂) of least estimated time whose pieces need at most ``floats``, by halvings from the whole.

    Each round tries every halving (by 2, 4, …) of each size and moves to the fastest that fits (while it gains
    3 %), or, while none fits, to the one of least peak.
    """
    cur = dims
    ns, peak = _evaluate(plan, iw, dims, cur, lim, ext)
    while True:
        cands: set[tuple[int, int, int]] = set()
        for i in range(3):
            k = 2
            while cur[i] > 1:
                h = list(cur)
                h[i] = -(-cur[i] // k)
                cands.add((h[0], h[1], h[2]))
                if h[i] == 1:
                    break
                k *= 2
        if not cands:
            return cur, ns, peak
        ev = [(*_evaluate(plan, iw, dims, c, lim, ext), c) for c in sorted(cands)]
        fit = [e for e in ev if e[1] <= floats]
        if peak <= floats:
            if not fit:
                return cur, ns, peak
            t, f, c = min(fit)
            if t >= 0.97 * ns:
                return cur, ns, peak
        else:
            t, f, c = min(fit) if fit else min(ev, key=lambda e: (e[1], e[0]))
        cur, ns, peak = c, t, f


def _split(box: tuple[int, int, int, int, int, int]) -> list[tuple[int, int, int, int, int, int]]:
    """``box`` halved along its longest side (x̂ first on ties), the halves in order."""
    xs, xe, ws, we, us, ue = box
    n = [xe - xs, we - ws, ue - us]
    i = int(np.argmax(n))
    lo = [xs, ws, us]
    m = lo[i] + n[i] // 2
    a, b = list(box), list(box)
    a[2 * i + 1], b[2 * i] = m, m
    return [(a[0], a[1], a[2], a[3], a[4], a[5]), (b[0], b[1], b[2], b[3], b[4], b[5])]


def piece_tree(plan: KernelPlan, iw: np.ndarray, box: tuple[int, int, int, int, int, int]) -> Tree:
    """The :class:`Tree` of a piece (x̂ local to it, ŵ ``iw[ws:we]``, ν̂ ``us:ue``)."""
    xs, xe, ws, we, us, ue = box
    return make_tree(axis_keys(plan, xe - xs, iw[ws:we], np.arange(us, ue)))


def _build(plan: KernelPlan, iw: np.ndarray, dims: tuple[int, int, int], c: tuple[int, int, int], lim: Limits,
           ext: bool, room: int, cache_bytes: int) -> tuple[tuple[Piece, ...], int]:
    """(pieces, peak floats): the grid of size ``c``, a piece halved until its estimate is within ``room`` floats.

    A piece keeps its spans and tree (then its table positions) while the kept total stays within ``cache_bytes``;
    the others build them at each use. The peak counts what is kept.
    """
    boxes: list[tuple[int, int, int, int, int, int]] = []
    stack = list(reversed(list(_grid_pieces(dims, c))))
    peak = 0
    while stack:
        box = stack.pop()
        f = _piece_estimate(plan, iw, box, lim, ext)[0]
        if f > room and (box[1] - box[0], box[3] - box[2], box[5] - box[4]) != (1, 1, 1):
            stack.extend(reversed(_split(box)))
            continue
        peak = max(peak, f)
        boxes.append(box)
    out = []
    held = 0
    for box in boxes:
        spans, tree = piece_layout(plan, iw, box)
        size = sum(s.pos.nbytes for s in spans if s.pos is not None) + tree.leaf.nbytes
        size += sum(r.nbytes + q.nbytes for r, q in zip(tree.rows, tree.parent))
        if held + size > cache_bytes:
            out.append(Piece(*box, spans=None, tree=None))
            continue
        held += size
        pc = Piece(*box, spans=spans, tree=tree)
        nflat = 8 * (box[1] - box[0]) * (box[3] - box[2]) * (box[5] - box[4])
        if held + nflat <= cache_bytes:
            pc = replace(pc, flat=piece_flat(plan, iw, pc.box, spans, tree, np.arange(box[1] - box[0])))
            held += nflat
        out.append(pc)
    return tuple(out), peak + -(-held // 8)


def piece_layout(plan: KernelPlan, iw: np.ndarray, box: tuple[int, int, int, int, int, int]) -> tuple[tuple[Span, ...], Tree]:
    """(spans, tree) of the piece ``box`` (x̂ ``xs:xe``, ŵ ``iw[ws:we]``, ν̂ ``us:ue``)."""
    return tuple(_span(a, _axis_parts(a, iw, *box)) for a in plan.axes), piece_tree(plan, iw, box)


def piece_flat(plan: KernelPlan, iw: np.ndarray, box: tuple[int, int, int, int, int, int], spans: Sequence[Span],
               tree: Tree, xi: np.ndarray, select: np.ndarray | None = None) -> np.ndarray:
    """Table positions in a piece's table of (x̂ = xs + ``xi``, its ŵ, its ν̂): (len(xi), n_w, n_u).

    ``select`` (one ν̂ per entry of ``xi``, within the piece): that ν̂ alone, shape (len(xi), n_w).
    """
    xs, _, ws, we, us, ue = box
    w = iw[ws:we]
    gx = xs + xi
    flat: np.ndarray | None = None
    mult = 1
    for a, sp in zip(plan.axes, spans):
        xo = a.span - a.x_off[gx].astype(np.int64)
        wo = a.w_off[w].astype(np.int64)
        if select is None:
            p = xo[:, None, None] - wo[None, :, None] - a.u_off[us:ue].astype(np.int64)[None, None, :]
        else:
            p = (xo - a.u_off[select])[:, None] - wo[None, :]
        r = sp.rank(p)
        if mult != 1:
            r *= mult
        flat = r if flat is None else flat + r
        mult *= sp.size
    if flat is None:
        raise InternalError("piece_flat: a plan without axes")
    leaf = tree.leaf
    lf = leaf[xi] if leaf.shape[0] > 1 else leaf
    if select is None:
        return flat + lf * mult
    lf = np.broadcast_to(lf, (lf.shape[0], leaf.shape[1], ue - us))
    rows = np.arange(xi.size) if lf.shape[0] > 1 else np.zeros(xi.size, dtype=np.int64)
    return flat + lf[rows, :, select - us] * mult


def _refuse(plan: KernelPlan, nwm: int, need: int, reserve: int, budget: int) -> AbstractionError:
    from ..store.formats import fmt_bytes

    nx, _, nu, _ = plan.shape
    return AbstractionError(
        f"the lattice DP of this {nx:,} x {nwm:,} x {nu:,} (states x internal inputs x inputs) MDP needs at least "
        f"{fmt_bytes(need + reserve)} (its shared lattices and smallest position table, of one state, one internal "
        f"input and one input: {fmt_bytes(need)}; its values: {fmt_bytes(reserve)}), above --max-memory "
        f"{fmt_bytes(budget)}; raise --max-memory to at least {fmt_bytes(need + reserve)} or coarsen grid.state")


def make_index(plan: KernelPlan, w_mask: np.ndarray | None, *, max_memory: int | None = None,
               reserve: int = 0) -> Index:
    """The :class:`Index` of ``plan`` with the adversary's ŵ restricted to ``w_mask`` (None: all), and its memory plan.

    ``max_memory`` (bytes; None: :func:`memory_budget`'s default) bounds every array the DP allocates besides its
    inputs; ``reserve`` of it is the caller's (values, policies, Q-values). The dense layout (every position, chunks
    of x̂) is kept when it is small or the cheapest that fits; otherwise the tables are pieces of (x̂, ŵ, ν̂) holding
    only the positions these use, sized by a cost model (searched for at the first use of ``Index.pieces``, so the
    branch and bound of :mod:`cfabs.dp.lattice` does not pay for it). Raises :class:`AbstractionError`, before any
    work, when even a piece of one (x̂, ŵ, ν̂) does not fit.
    """
    nx, nw, nu, _ = plan.shape
    wm = np.ones(nw, dtype=bool) if w_mask is None else np.asarray(w_mask, dtype=bool).reshape(nw)
    iw = np.flatnonzero(wm)
    P = [a.span + 1 for a in plan.axes]
    mult = [int(np.prod(P[:d], dtype=np.int64)) for d in range(len(P))]
    base_x = np.zeros(nx, dtype=np.int64)
    pos_uw = np.zeros((iw.size, nu), dtype=np.int64)
    pos_u0 = np.zeros(nu, dtype=np.int64)
    window: list[tuple[int, int, int] | None] = []
    for a, m in zip(plan.axes, mult):
        base_x -= m * a.x_off.astype(np.int64)
        pos_uw += m * (a.span - a.u_off[None, :] - a.w_off[iw][:, None])
        pos_u0 += m * (a.span - a.u_off)
        window.append(None if a.w_outer else _ap(a.w_off[iw]))
    full = [w for w in window if w is not None]
    box = len(full) == len(window)
    if box and len(full) > 1:  # one axis: the progression holds every distinct offset (_ap)
        offs = np.stack([a.w_off[iw] for a in plan.axes], axis=1)
        box = np.unique(offs, axis=0).shape[0] == int(np.prod([w[2] for w in full]))
    budget = memory_budget(max_memory)
    tb = budget - int(reserve) - 8 * shared_floats(plan)
    xall = 8 * nx * sum(a.nb_u * a.nb_w * (a.L + a.span + 1) for a in plan.axes if a.x_outer)
    keep_x = 0 < xall <= CACHE_SHARE * tb
    if keep_x:
        tb -= xall
    lim = _limits(max(tb, 0))
    ext = len(plan.axes) > 1
    if plan.x_shared:
        chunk = nx
    else:
        per = stage_floats(plan, _outer_sizes(plan, 1, iw.size, nu)[0])
        chunk = int(min(nx, max(1, TABLE_FLOATS // max(1, per))))
    dense_f, dense_ns, dense_step = _dense_estimate(plan, iw, nu, chunk, lim, ext, box)
    dims = (nx, int(iw.size), nu)
    trees: dict[int, Tree] = {chunk: make_tree(axis_keys(plan, 1 if plan.x_shared else chunk, iw, nu))}
    if nx % chunk:
        trees[nx % chunk] = make_tree(axis_keys(plan, nx % chunk, iw, nu))
    kept = xall if keep_x else 0
    state: dict[str, Any] = {"estimate": 8 * dense_f + kept}
    pending = None
    if dense_step > DENSE_OK or 8 * dense_f > tb:
        least = _least_floats(plan, iw)
        if 8 * least > tb:
            raise _refuse(plan, int(iw.size), 8 * (least + shared_floats(plan)), int(reserve), budget)
        room = max(least, int((1.0 - 2 * CACHE_SHARE) * tb) // 8)
        if _piece_estimate(plan, iw, (0, 1, 0, 1, 0, 1), lim, ext)[0] > room:
            lim = _limits(0)  # the smallest pass limits, those of least_memory
        cache = min(CACHE_MAX, tb - 8 * room)
        pending = Pending(plan, dims, lim, ext, room, cache, dense_ns if 8 * dense_f <= tb else None, kept)
    else:
        state["pieces"] = None
    return Index(iw=iw, base_x=base_x, pos_uw=pos_uw, window=tuple(full) if box else None,
                 pos_u0=pos_u0 if box else None, table_size=int(np.prod(P, dtype=np.int64)), sizes=tuple(P),
                 chunk=chunk, trees=trees, budget=budget, limits=lim, keep_x=keep_x, pending=pending, state=state)


def _least_floats(plan: KernelPlan, iw: np.ndarray) -> int:
    """Peak floats of the smallest piece (one x̂, one ŵ, one ν̂) at the smallest pass limits."""
    return _piece_estimate(plan, iw, (0, 1, 0, 1, 0, 1), _limits(0), len(plan.axes) > 1)[0]


def least_memory(plan: KernelPlan, w_mask: np.ndarray | None = None, reserve: int = 0) -> int:
    """The ``max_memory`` (bytes) from which :func:`make_index` never refuses ``plan`` (with ``w_mask``, ``reserve``).

    Below it, it refuses unless the dense layout is small and fits.
    """
    nw = plan.shape[1]
    iw = np.flatnonzero(np.ones(nw, dtype=bool) if w_mask is None else np.asarray(w_mask, dtype=bool).reshape(nw))
    return 8 * (_least_floats(plan, iw) + shared_floats(plan)) + int(reserve)


def _rows_of(arr: Any, xs: int, xe: int) -> np.ndarray:
    """Rows ``xs:xe`` of a stored per-x̂ lattice array (ndarray, memmap, or an object with ``read``), stacked."""
    if hasattr(arr, "read"):
        out = np.asarray(arr.read(xs, xe), dtype=float)
    else:
        out = np.asarray(arr[xs:xe], dtype=float)
    return out.reshape(-1, out.shape[-1])


def chunk_lattices(plan: KernelPlan, lattices: Lattices | None, xs: int, xe: int,
                   shared: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
                   keep_x: bool = False) -> tuple[list[Any], list[Any]]:
    """Stacked (C, S) per axis for x̂ in ``xs:xe``: per-x̂ rows for x_outer axes, else the shared rows.

    ``shared``: a cache of the lattices, computed from the plan or read from ``lattices``, filled on first use: the
    shared ones, and with ``keep_x`` those of every x̂ (computed or read once for the whole programme instead of
    at each step and chunk).
    """
    Cs, Ss = [], []
    for d, a in enumerate(plan.axes):
        pair = None if lattices is None else lattices[d]
        if pair is not None and shared is not None and (keep_x or not a.x_outer):
            if d not in shared:  # the stored rows, read once for the programme (the budget counted them: keep_x)
                n = plan.shape[0] if a.x_outer else 1
                shared[d] = _rows_of(pair[0], 0, n), _rows_of(pair[1], 0, n)
            C, S = shared[d]
            if a.x_outer:
                R = C.shape[0] // plan.shape[0]
                C, S = C[xs * R:xe * R], S[xs * R:xe * R]
        elif pair is not None:
            r0, r1 = (xs, xe) if a.x_outer else (0, 1)
            C, S = _rows_of(pair[0], r0, r1), _rows_of(pair[1], r0, r1)
        elif shared is not None and (keep_x or not a.x_outer):
            R = a.nb_u * a.nb_w
            if d not in shared:
                n = plan.shape[0] if a.x_outer else 1
                Ca, Sa = np.empty((n * R, a.L)), np.empty((n * R, a.span + 1))
                for ix in range(n):
                    Ca[ix * R:(ix + 1) * R], Sa[ix * R:(ix + 1) * R] = a.lattice(ix)
                shared[d] = Ca, Sa
            C, S = shared[d]
            if a.x_outer:
                C, S = C[xs * R:xe * R], S[xs * R:xe * R]
        elif not a.x_outer:
            C, S = a.lattice(0)
        else:
            lat = [a.lattice(ix) for ix in range(xs, xe)]
            C, S = np.concatenate([c for c, _ in lat]), np.concatenate([s for _, s in lat])
        Cs.append(C)
        Ss.append(S)
    return Cs, Ss


def tables(plan: KernelPlan, lattices: Lattices | None, v_ext: np.ndarray, idx: Index,
           method: str = "auto") -> Iterator[tuple[int, int, np.ndarray, np.ndarray]]:
    """(xs, xe, H (tuples, table_size), leaf) per x̂ chunk of the dense layout; ``leaf`` broadcasts to (xe − xs | 1, n_w in mask, n_u)."""
    nx = plan.shape[0]
    corr = None if idx.limits is None else idx.limits.corr
    for xs in range(0, nx, idx.chunk):
        xe = min(nx, xs + idx.chunk)
        tree = idx.trees[xe - xs]
        Cs, Ss = chunk_lattices(plan, lattices, xs, xe, idx.shared, idx.keep_x)
        yield xs, xe, table(plan, Cs, Ss, tree, v_ext, method, max_floats=corr), tree.leaf


def piece_tables(plan: KernelPlan, lattices: Lattices | None, v_ext: np.ndarray, idx: Index,
                 method: str = "auto") -> Iterator[tuple[Piece, tuple[Span, ...], Tree, np.ndarray]]:
    """(piece, its spans, its tree, H) per piece of the memory plan (``idx.pieces``); consecutive pieces of the same
    x̂ share their lattices."""
    if idx.pieces is None or idx.limits is None:
        raise InternalError("piece_tables: an index without a memory plan")
    last: tuple[int, int] | None = None
    Cs: list[Any] = []
    Ss: list[Any] = []
    for pc in idx.pieces:
        if last != (pc.xs, pc.xe):
            Cs, Ss = chunk_lattices(plan, lattices, pc.xs, pc.xe, idx.shared, idx.keep_x)
            last = (pc.xs, pc.xe)
        if pc.spans is None or pc.tree is None:
            spans, tree = piece_layout(plan, idx.iw, pc.box)
        else:
            spans, tree = pc.spans, pc.tree
        yield pc, spans, tree, table(plan, Cs, Ss, tree, v_ext, method, spans, idx.limits.corr)


def piece_values(plan: KernelPlan, idx: Index, pc: Piece, spans: Sequence[Span], tree: Tree, H: np.ndarray,
                 xi: np.ndarray, select: np.ndarray | None = None) -> np.ndarray:
    """Q-values of (x̂ = pc.xs + ``xi``, ŵ, ν̂) of the piece from its table ``H``: (len(xi), n_w, n_u), or at ``select``."""
    if pc.flat is not None:
        f = pc.flat[xi] if select is None else pc.flat[xi, :, select - pc.us]
    else:
        f = piece_flat(plan, idx.iw, pc.box, spans, tree, xi, select)
    return H.reshape(-1)[f]


def reduce_piece(plan: KernelPlan, idx: Index, pc: Piece, spans: Sequence[Span], tree: Tree, H: np.ndarray, op: str,
                 out: np.ndarray, select: np.ndarray | None = None) -> None:
    """Fold ``op`` over the piece's ŵ into ``out`` (n_x, n_u) (or (n_x,) at ν̂ = ``select[x̂]``), in place."""
    if idx.limits is None:
        raise InternalError("reduce_piece: an index without a memory plan")
    red, comb = (np.min, np.minimum) if op == "min" else (np.max, np.maximum)
    n, cw, cu = pc.xe - pc.xs, pc.we - pc.ws, pc.ue - pc.us
    if select is None:
        step = max(1, idx.limits.gather // max(1, cw * cu))
        for b0 in range(0, n, step):
            b1 = min(n, b0 + step)
            r = red(piece_values(plan, idx, pc, spans, tree, H, np.arange(b0, b1)), axis=1)
            o = out[pc.xs + b0:pc.xs + b1, pc.us:pc.ue]
            comb(o, r, out=o)
        return
    s = np.asarray(select[pc.xs:pc.xe], dtype=np.int64)
    rows = np.flatnonzero((s >= pc.us) & (s < pc.ue))
    step = max(1, idx.limits.gather // max(1, cw))
    for k in range(0, rows.size, step):
        rr = rows[k:k + step]
        r = red(piece_values(plan, idx, pc, spans, tree, H, rr, s[rr]), axis=1)
        out[pc.xs + rr] = comb(out[pc.xs + rr], r)


def reduce_chunk(H: np.ndarray, leaf: np.ndarray, idx: Index, xs: int, xe: int, op: str, factor: float,
                 naxes: int, select: np.ndarray | None = None) -> np.ndarray:
    """``op`` over ŵ of Q for x̂ in ``xs:xe``: (xe − xs, n_u), or (xe − xs,) at ν̂ = ``select[x̂]``."""
    ts = idx.table_size
    nwm, nu = idx.pos_uw.shape
    n = xe - xs
    bx = idx.base_x[xs:xe]
    red = np.min if op == "min" else np.max
    if select is not None:
        s = np.asarray(select[xs:xe], dtype=np.int64)
        lf = np.broadcast_to(leaf, (leaf.shape[0], nwm, nu))
        lf = lf[np.arange(n) if leaf.shape[0] > 1 else np.zeros(n, dtype=np.int64), :, s]  # (n, n_w)
        return red(H.reshape(-1)[lf * ts + bx[:, None] + idx.pos_uw[:, s].T], axis=1)
    if idx.window is not None and leaf.shape[1] == 1 and factor * naxes * H.size < n * nwm * nu:
        P = list(idx.sizes)
        W = H.reshape((H.shape[0], *P[::-1]))
        shift, mult = 0, 1
        for d in range(naxes):
            start, step, k = idx.window[d]
            W = trailing(W, naxes - d, step, k, op)
            shift += mult * start
            mult *= P[d]
        if idx.pos_u0 is None:
            raise InternalError("reduce_chunk: an ŵ window without its ν̂ positions")
        pos = leaf[:, 0, :] * ts + bx[:, None] + idx.pos_u0[None, :] - shift
        return W.reshape(-1)[pos]
    out = np.empty((n, nu))
    Hf = H.reshape(-1)
    step = max(1, GATHER_FLOATS // max(1, nwm * nu))
    for s0 in range(0, n, step):
        s1 = min(n, s0 + step)
        lf = leaf[s0:s1] if leaf.shape[0] > 1 else leaf
        out[s0:s1] = red(Hf[lf * ts + bx[s0:s1, None, None] + idx.pos_uw[None]], axis=1)
    return out

