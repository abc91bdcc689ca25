"""The interconnection: the dense coupling matrix G (``w = G x``) and the well-posedness of declared W_i.

``G`` is written out, read from a file (``.mtx``, ``.npy``, ``.csv``), or
generated (ring, graph Laplacian); its size is checked against
:class:`SpecLimits` before it is allocated or read.
"""

from __future__ import annotations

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
    from .model import Spec


def graph_laplacian(graph: str, N: int) -> FloatArray:
    """Laplacian L = Deg - Adj of an undirected graph on N nodes."""
    adj = np.zeros((N, N))
    if graph == "complete":
        adj[:] = 1.0
        np.fill_diagonal(adj, 0.0)
    elif graph in ("cycle", "path"):
        for i in range(N - 1):
            adj[i, i + 1] = adj[i + 1, i] = 1.0
        if graph == "cycle" and N > 2:
            adj[0, N - 1] = adj[N - 1, 0] = 1.0
    elif graph == "star":
        adj[0, 1:] = adj[1:, 0] = 1.0
    else:  # pragma: no cover - guarded by the model
        raise ValueError(graph)
    out: FloatArray = np.diag(adj.sum(axis=1)) - adj
    return out


def _check_entries(rows: int, cols: int, max_entries: int | None) -> None:
    if max_entries is not None and rows * cols > max_entries:
        raise ValueError(f"a {rows}x{cols} matrix has {rows * cols} entries, over the limit max_coupling_entries = {max_entries}")


def read_matrix_file(path: FsPath, max_entries: int | None = None) -> FloatArray:
    """Read a dense matrix from ``.mtx`` (Matrix Market), ``.npy`` or ``.csv``, refusing more than ``max_entries``."""
    suffix = path.suffix.lower()
    arr: Any
    if suffix == ".mtx":
        import scipy.io

        rows, cols = scipy.io.mminfo(str(path))[:2]
        _check_entries(int(rows), int(cols), max_entries)
        arr = scipy.io.mmread(str(path))
        arr = arr.toarray() if hasattr(arr, "toarray") else np.asarray(arr)
    elif suffix == ".npy":
        arr = np.load(path, allow_pickle=False, mmap_mode="r")  # the header only, until copied below
        if arr.ndim != 2:
            raise ValueError(f"expected a 2-D matrix, found shape {arr.shape}")
        _check_entries(int(arr.shape[0]), int(arr.shape[1]), max_entries)
    elif suffix == ".csv":
        if max_entries is not None and path.stat().st_size > 64 * max_entries:
            raise ValueError(f"the file has {path.stat().st_size} bytes, more than max_coupling_entries = {max_entries} entries can need")
        arr = np.loadtxt(path, delimiter=",", ndmin=2)
    else:
        raise ValueError(f"unsupported extension {suffix!r}; use .mtx, .npy or .csv")
    out: FloatArray = np.array(arr, dtype=float)
    if out.ndim != 2:
        raise ValueError(f"expected a 2-D matrix, found shape {out.shape}")
    return out


def _ring(gain: float, subs: Sequence[Subsystem], ns: list[int], ps: list[int], issue: Issue) -> tuple[FloatArray | None, list[SpecIssue]]:
    N = len(ns)
    bad = [i for i in range(N) if ps[i] != ns[i - 1]]
    if bad:
        i = bad[0]
        return None, [issue(("coupling", "G"), f"ring coupling w_i = gain * x_(i-1) needs p_i = n_(i-1); subsystem "
                                               f"{subs[i].name!r} has p = {ps[i]} but its predecessor has n = {ns[i - 1]}")]
    G = np.zeros((sum(ps), sum(ns)))
    xo = np.concatenate([[0], np.cumsum(ns)])
    wo = np.concatenate([[0], np.cumsum(ps)])
    for i in range(N):
        j = (i - 1) % N
        G[wo[i]:wo[i + 1], xo[j]:xo[j + 1]] = gain * np.eye(ns[j])
    return G, []


def build_coupling(raw: Any, subs: Sequence[Subsystem], source: FsPath | None, issue: Issue,
                   limits: SpecLimits) -> tuple[FloatArray | None, list[SpecIssue]]:
    """The dense G of ``coupling.G`` (as validated by the model) for the expanded ``subs``."""
    path: Path = ("coupling", "G")
    ns = [s.n for s in subs]
    ps = [s.p for s in subs]
    if sum(ns) * sum(ps) > limits.max_coupling_entries:
        return None, [issue(path, f"the coupling matrix would be (sum p_i) x (sum n_i) = {sum(ps)}x{sum(ns)} = {sum(ps) * sum(ns)} "
                                  f"entries, over the limit max_coupling_entries = {limits.max_coupling_entries}; "
                                  "use fewer or smaller subsystems, or lift the limit (SpecLimits)")]
    if isinstance(raw, np.ndarray):
        return raw, []
    if "file" in raw:
        f = (source.parent if source is not None else FsPath.cwd()) / raw["file"]
        try:
            return read_matrix_file(f, limits.max_coupling_entries), []
        except (OSError, ValueError, TypeError, IndexError, EOFError, OverflowError) as exc:
            return None, [issue(path + ("file",), f"cannot read coupling matrix {str(f)!r}: {exc}")]
    if "ring" in raw:
        return _ring(raw["ring"]["gain"], subs, ns, ps, issue)
    lap = raw["laplacian"]
    d = ns[0]
    if any(n != d for n in ns) or any(p != d for p in ps):
        return None, [issue(path, "laplacian coupling G = -tau * (L kron I) needs every subsystem to have the same "
                                  f"n_i = p_i; found n = {ns[:5]}..., p = {ps[:5]}...")]
    L = graph_laplacian(lap["graph"], len(ns))
    G: FloatArray = -lap["tau"] * np.kron(L, np.eye(d))
    return G, []


def interval_image(G: FloatArray, box: FloatArray) -> FloatArray:
    """Interval hull of ``G * box`` (exact for a box: each row is a linear form).

    Returns an array of shape (G.shape[0], 2).
    """
    lo, hi = box[:, 0], box[:, 1]
    Gp, Gm = np.maximum(G, 0.0), np.minimum(G, 0.0)
    return np.stack([Gp @ lo + Gm @ hi, Gp @ hi + Gm @ lo], axis=1)


def state_box(spec: Spec) -> FloatArray:
    """The product box prod_i X_i, shape (sum n_i, 2)."""
    return box_of(spec.subsystems)


def box_of(subs: Sequence[Subsystem]) -> FloatArray:
    """The product box prod_i X_i of ``subs``, shape (sum n_i, 2)."""
    return np.concatenate([s.sets.state for s in subs], axis=0)


def well_posedness_issues(G: FloatArray, subs: Sequence[Subsystem], origin: Sequence[int], issue: Issue) -> list[SpecIssue]:
    """A declared W_i must contain (G)_i * prod X_j (``interconnection constraint original``)."""
    img = interval_image(G, box_of(subs))
    out = []
    off = 0
    tol = 1e-12
    for i, s in enumerate(subs):
        rows = img[off:off + s.p]
        off += s.p
        W = s.sets.internal
        if W is None:
            continue
        scale = tol * max(1.0, float(np.abs(rows).max(initial=0.0)), float(np.abs(W).max()))
        bad = (rows[:, 0] < W[:, 0] - scale) | (rows[:, 1] > W[:, 1] + scale)
        if bad.any():
            d = int(np.argmax(bad))
            out.append(issue(("subsystems", origin[i], "sets", "internal"),
                             f"ill-posed interconnection for {s.name!r}: the declared internal set {W[d].tolist()} (dimension {d}) "
                             f"does not contain (G)_i * prod X_j = [{rows[d, 0]:.6g}, {rows[d, 1]:.6g}]; widen W_i or shrink the state sets"))
    return out
