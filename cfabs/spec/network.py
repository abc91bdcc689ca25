"""The interconnection: the coupling matrix G (``w = G x``) and the well-posedness of declared W_i.

``G`` is written out, read from a file (``.mtx``, ``.npy``, ``.csv``), or
generated (ring, graph Laplacian); the entries it stores are checked against
:class:`SpecLimits` before it is allocated or read. Up to DENSE_COUPLING_MAX entries
(rows x columns) G is a dense ndarray, beyond it a ``scipy.sparse.csr_matrix``
(large networks: ``as_csr`` gives the sparse form of either). scipy.sparse is imported only
when a matrix is large or sparse (a small spec is read and checked without it: start-up time).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path as FsPath
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import SpecIssue
from .limits import SpecLimits
from .model import Subsystem
from .rules import Issue
from .types import FloatArray
from .yaml_source import Path

if TYPE_CHECKING:
    import scipy.sparse as sp

    from .model import Spec

#: couplings of at most this many entries (rows x columns) are kept dense, larger ones sparse
DENSE_COUPLING_MAX = 2**22


def issparse(G: Any) -> bool:
    """Whether ``G`` is a scipy.sparse matrix, without importing scipy.sparse (no matrix is sparse before it is)."""
    mod = sys.modules.get("scipy.sparse")
    return mod is not None and bool(mod.issparse(G))


def as_csr(G: Any) -> sp.csr_matrix:
    """The CSR form of a dense or sparse matrix (the same object when it already is one)."""
    import scipy.sparse as sp

    if isinstance(G, sp.csr_matrix):
        return G
    return sp.csr_matrix(G, dtype=float)


def to_dense(G: Any) -> FloatArray:
    """The dense ndarray of a dense or sparse matrix."""
    out: FloatArray = G.toarray() if issparse(G) else np.asarray(G, dtype=float)
    return out


def nonzeros(G: Any) -> int:
    """The number of nonzero entries of a dense or sparse matrix."""
    return int(G.count_nonzero() if issparse(G) else np.count_nonzero(G))


def all_finite(G: Any) -> bool:
    """Whether every stored entry of a dense or sparse matrix is finite."""
    return bool(np.all(np.isfinite(G.data if issparse(G) else G)))


def _storage(G: Any) -> Any:
    """G dense when it has at most DENSE_COUPLING_MAX entries, else CSR (see the module docstring)."""
    rows, cols = G.shape
    if rows * cols <= DENSE_COUPLING_MAX:
        return to_dense(G)
    return as_csr(G)


def graph_laplacian(graph: str, N: int) -> FloatArray:
    """Laplacian L = Deg - Adj of an undirected graph on N nodes, dense (:func:`laplacian_sparse`)."""
    r, c = _graph_edges(graph, N)
    L = np.zeros((N, N))
    L[r, c] = -1.0
    L[c, r] = -1.0
    L[np.arange(N), np.arange(N)] = np.count_nonzero(L, axis=1)  # the degrees
    return L


def _graph_edges(graph: str, N: int) -> tuple[np.ndarray, np.ndarray]:
    """The edges (r_k, c_k), r_k < c_k, of the complete, cycle, path or star graph on N nodes."""
    if graph == "complete":
        r, c = np.triu_indices(N, 1)
        return r, c
    if graph in ("cycle", "path"):
        i = np.arange(N - 1)
        r, c = i, i + 1
        if graph == "cycle" and N > 2:
            r, c = np.append(r, 0), np.append(c, N - 1)
        return r, c
    if graph == "star":
        k = np.arange(1, N)
        return np.zeros_like(k), k
    raise ValueError(graph)  # pragma: no cover - guarded by the model


def laplacian_sparse(graph: str, N: int) -> sp.csr_matrix:
    """Laplacian L = Deg - Adj of an undirected graph on N nodes, as a CSR matrix."""
    import scipy.sparse as sp

    r, c = _graph_edges(graph, N)
    adj = sp.csr_matrix((np.ones(2 * r.size), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(N, N))
    return sp.csr_matrix(sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj)


def _check_entries(rows: int, cols: int, max_entries: int | None, nonzeros: int | None = None) -> None:
    """Refuse a file that stores more than ``max_entries``: rows x columns dense, ``nonzeros`` in coordinate form."""
    if max_entries is None:
        return
    if nonzeros is not None:
        if nonzeros > max_entries:
            raise ValueError(f"a {rows}x{cols} sparse matrix stores {nonzeros} entries, over the limit "
                             f"max_coupling_entries = {max_entries}")
    elif rows * cols > max_entries:
        raise ValueError(f"a {rows}x{cols} matrix has {rows * cols} entries, over the limit max_coupling_entries = {max_entries}")


def read_matrix_file(path: FsPath, max_entries: int | None = None) -> FloatArray:
    """Read a dense matrix from ``.mtx`` (Matrix Market), ``.npy`` or ``.csv``, refusing more than ``max_entries``."""
    return to_dense(read_coupling_file(path, max_entries, dense=True))


def read_coupling_file(path: FsPath, max_entries: int | None = None, dense: bool = False) -> Any:
    """A matrix from ``.mtx``, ``.npy`` or ``.csv``: dense up to DENSE_COUPLING_MAX entries (or with ``dense``), else CSR.

    Refuses files of more than ``max_entries`` entries (rows x columns) before reading them.
    """
    import scipy.sparse as sp

    suffix = path.suffix.lower()
    limit = DENSE_COUPLING_MAX

    def keep(r: int, c: int) -> bool:
        return dense or r * c <= limit

    arr: Any
    if suffix == ".mtx":
        import scipy.io

        rows, cols, entries, layout = scipy.io.mminfo(str(path))[:4]
        _check_entries(int(rows), int(cols), max_entries, int(entries) if layout == "coordinate" else None)
        arr = scipy.io.mmread(str(path))
        if sp.issparse(arr):
            arr = arr.toarray() if keep(int(rows), int(cols)) else sp.csr_matrix(arr, dtype=float)
        else:
            arr = np.asarray(arr)
    elif suffix == ".npy":
        arr = np.load(path, allow_pickle=False, mmap_mode="r")  # the header only, until copied below
        if arr.ndim != 2:
            raise ValueError(f"expected a 2-D matrix, found shape {arr.shape}")
        _check_entries(int(arr.shape[0]), int(arr.shape[1]), max_entries)
        if not keep(int(arr.shape[0]), int(arr.shape[1])):  # a large dense file: converted block by block
            step = max(1, 2**22 // max(1, int(arr.shape[1])))
            return sp.csr_matrix(sp.vstack([sp.csr_matrix(np.array(arr[r:r + step], dtype=float))
                                            for r in range(0, int(arr.shape[0]), step)], format="csr"))
    elif suffix == ".csv":
        if max_entries is not None and path.stat().st_size > 64 * max_entries:
            raise ValueError(f"the file has {path.stat().st_size} bytes, more than max_coupling_entries = {max_entries} entries can need")
        arr = np.loadtxt(path, delimiter=",", ndmin=2)
    else:
        raise ValueError(f"unsupported extension {suffix!r}; use .mtx, .npy or .csv")
    if sp.issparse(arr):
        return arr
    out: FloatArray = np.array(arr, dtype=float)
    if out.ndim != 2:
        raise ValueError(f"expected a 2-D matrix, found shape {out.shape}")
    return out if keep(*out.shape) else as_csr(out)


def _stored_entries(raw: Any, ns: list[int], ps: list[int]) -> int | None:
    """Entries ``coupling.G`` stores: rows x columns when dense (inline), nonzeros of a ring or Laplacian;
    None for a file (checked when it is read: rows x columns, or the nonzeros of a coordinate ``.mtx``)."""
    if isinstance(raw, np.ndarray):
        return sum(ps) * sum(ns)
    if "file" in raw:
        return None
    if "ring" in raw:
        return sum(ps)
    N, d = len(ns), max(ns, default=0)
    per_node = {"complete": N, "cycle": 3, "path": 3, "star": 3}[raw["laplacian"]["graph"]]
    return min(N * per_node * d, sum(ps) * sum(ns))


def _ring(gain: float, subs: Sequence[Subsystem], ns: list[int], ps: list[int], issue: Issue) -> tuple[Any, list[SpecIssue]]:
    N = len(ns)
    bad = [i for i in range(N) if ps[i] != ns[i - 1]]
    if bad:
        i = bad[0]
        return None, [issue(("coupling", "G"), f"ring coupling w_i = gain * x_(i-1) needs p_i = n_(i-1); subsystem "
                                               f"{subs[i].name!r} has p = {ps[i]} but its predecessor has n = {ns[i - 1]}")]
    xo = np.concatenate([[0], np.cumsum(ns)]).astype(np.int64)
    wo = np.concatenate([[0], np.cumsum(ps)]).astype(np.int64)
    n = np.asarray(ns, dtype=np.int64)
    pred = (np.arange(N) - 1) % N
    # w_i = gain x_(i-1): row wo[i] + k reads column xo[i-1] + k, k < n_(i-1) = p_i
    owner = np.repeat(np.arange(N), n[pred])
    k = np.arange(int(n[pred].sum())) - np.repeat(np.cumsum(n[pred]) - n[pred], n[pred])
    rows, cols = wo[owner] + k, xo[pred[owner]] + k
    shape = (int(wo[-1]), int(xo[-1]))
    if shape[0] * shape[1] <= DENSE_COUPLING_MAX:  # small: dense, without scipy.sparse (each (row, col) once)
        G = np.zeros(shape)
        G[rows, cols] = gain
        return G, []
    import scipy.sparse as sp

    return as_csr(sp.csr_matrix((np.full(rows.size, gain), (rows, cols)), shape=shape)), []


def build_coupling(raw: Any, subs: Sequence[Subsystem], source: FsPath | None, issue: Issue,
                   limits: SpecLimits) -> tuple[Any, list[SpecIssue]]:
    """G of ``coupling.G`` (as validated by the model) for the expanded ``subs``: dense or CSR (module docstring)."""
    path: Path = ("coupling", "G")
    ns = [s.n for s in subs]
    ps = [s.p for s in subs]
    stored = _stored_entries(raw, ns, ps)
    if stored is not None and stored > limits.max_coupling_entries:
        dense = stored == sum(ps) * sum(ns)
        what = (f"would be (sum p_i) x (sum n_i) = {sum(ps)}x{sum(ns)} = {stored} entries" if dense else
                f"would store {stored} nonzero entries ({sum(ps)}x{sum(ns)}, sparse)")
        return None, [issue(path, f"the coupling matrix {what}, over the limit max_coupling_entries = "
                                  f"{limits.max_coupling_entries}; use fewer or smaller subsystems, or lift the limit (SpecLimits)")]
    if isinstance(raw, np.ndarray):
        return raw, []
    if "file" in raw:
        f = (source.parent if source is not None else FsPath.cwd()) / raw["file"]
        try:
            return read_coupling_file(f, limits.max_coupling_entries), []
        except (OSError, ValueError, TypeError, IndexError, EOFError, OverflowError) as exc:
            return None, [issue(path + ("file",), f"cannot read coupling matrix {str(f)!r}: {exc}")]
    if "ring" in raw:
        return _ring(raw["ring"]["gain"], subs, ns, ps, issue)
    lap = raw["laplacian"]
    d = ns[0]
    if any(n != d for n in ns) or any(p != d for p in ps):
        return None, [issue(path, "laplacian coupling G = -tau * (L kron I) needs every subsystem to have the same "
                                  f"n_i = p_i; found n = {ns[:5]}..., p = {ps[:5]}...")]
    N = len(ns)
    if (N * d) ** 2 <= DENSE_COUPLING_MAX:  # small: dense, without scipy.sparse
        return -lap["tau"] * np.kron(graph_laplacian(lap["graph"], N), np.eye(d)) + 0.0, []  # + 0.0: no -0.0 entries
    import scipy.sparse as sp

    L = laplacian_sparse(lap["graph"], N)
    return _storage(sp.csr_matrix(-lap["tau"] * sp.kron(L, sp.identity(d), format="csr"))), []


def interval_image(G: Any, box: FloatArray) -> FloatArray:
    """Interval hull of ``G * box`` (exact for a box: each row is a linear form); G dense or sparse.

    Returns an array of shape (G.shape[0], 2).
    """
    lo, hi = box[:, 0], box[:, 1]
    if issparse(G):
        Gs = as_csr(G)
        Gp, Gm = Gs.maximum(0.0), Gs.minimum(0.0)
        return np.stack([Gp @ lo + Gm @ hi, Gp @ hi + Gm @ lo], axis=1)
    Gp, Gm = np.maximum(G, 0.0), np.minimum(G, 0.0)
    return np.stack([Gp @ lo + Gm @ hi, Gp @ hi + Gm @ lo], axis=1)


def state_box(spec: Spec) -> FloatArray:
    """The product box prod_i X_i, shape (sum n_i, 2)."""
    return box_of(spec.subsystems)


def box_of(subs: Sequence[Subsystem]) -> FloatArray:
    """The product box prod_i X_i of ``subs``, shape (sum n_i, 2)."""
    return np.concatenate([s.sets.state for s in subs], axis=0)


def declared_internal(subs: Sequence[Subsystem]) -> tuple[FloatArray, np.ndarray]:
    """The declared W_i stacked row by row (shape (sum p_i, 2); NaN rows where W_i is not declared) and each row's subsystem."""
    ps = np.array([s.p for s in subs], dtype=np.int64)
    W = np.concatenate([s.sets.internal if s.sets.internal is not None else np.full((s.p, 2), np.nan) for s in subs]
                       + [np.zeros((0, 2))], axis=0)
    return W, np.repeat(np.arange(len(subs)), ps)


def well_posedness_issues(G: Any, subs: Sequence[Subsystem], origin: Sequence[int], issue: Issue) -> list[SpecIssue]:
    """A declared W_i must contain (G)_i * prod X_j (``interconnection constraint original``)."""
    img = interval_image(G, box_of(subs))
    W, owner = declared_internal(subs)
    out = []
    tol = 1e-12
    absmax = np.abs(img).max(axis=1) if img.size else np.zeros(0)
    rowmax = np.zeros(len(subs))
    np.maximum.at(rowmax, owner, absmax)  # max |image| over each subsystem's rows
    wmax = np.zeros(len(subs))
    np.maximum.at(wmax, owner, np.where(np.isnan(W), 0.0, np.abs(W)).max(axis=1) if W.size else np.zeros(0))
    scale = tol * np.maximum(np.maximum(1.0, rowmax), wmax)[owner]
    with np.errstate(invalid="ignore"):
        bad_row = (img[:, 0] < W[:, 0] - scale) | (img[:, 1] > W[:, 1] + scale)  # NaN (undeclared) compares False
    for i in sorted(set(owner[bad_row].tolist())):  # not np.unique: it imports numpy.ma (start-up time)
        s = subs[int(i)]
        rows = np.flatnonzero(owner == i)
        d = int(np.argmax(bad_row[rows]))
        r = rows[d]
        out.append(issue(("subsystems", origin[int(i)], "sets", "internal"),
                         f"ill-posed interconnection for {s.name!r}: the declared internal set {W[r].tolist()} (dimension {d}) "
                         f"does not contain (G)_i * prod X_j = [{img[r, 0]:.6g}, {img[r, 1]:.6g}]; widen W_i or shrink the state sets"))
    return out
