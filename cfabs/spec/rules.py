"""Cross-field rules of one subsystem: shapes against each other, grids against boxes, slopes, certificates.

Each rule returns located :class:`SpecIssue` objects through an ``Issue``
factory (YAML path, message) so that the rules need no :class:`Spec`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..errors import SpecIssue
from ..network.grid import value_grid_from_points
from ..network.nonlinear import input_map_dims, true_slope_range
from .model import DisturbancePoints, InputPoints, Subsystem
from .types import FloatArray
from .yaml_source import Path

Issue = Callable[[Path, str], SpecIssue]
MValue = int | str


def shape_of(arr: FloatArray | None) -> str:
    """``"n x m"`` or ``"absent"``."""
    return "absent" if arr is None else f"{arr.shape[0]}x{arr.shape[1]}"


def cell_counts(widths: FloatArray, box: FloatArray) -> FloatArray:
    """Cells per dimension, (hi - lo) / width, as floats (nothing allocated per cell)."""
    return np.asarray((box[:, 1] - box[:, 0]) / widths, dtype=float)


def widths_fit(widths: FloatArray, box: FloatArray) -> tuple[bool, FloatArray]:
    """Whether every width divides its interval (to 1e-9 relative), and the cell counts."""
    counts = cell_counts(widths, box)
    ok = np.abs(counts - np.round(counts)) <= 1e-9 * np.maximum(1.0, counts)
    return bool(np.all(ok & (np.round(counts) >= 1))), counts


def _dynamics_issues(s: Subsystem, M: MValue, bad: Callable[[Path, str], None], out: list[SpecIssue], top: Issue) -> None:
    n = s.A.shape[0]
    if s.A.shape[1] != n:
        bad(("A",), f"A must be square (n x n), found {shape_of(s.A)}")
    if s.B is not None and s.B.shape[0] != n:
        bad(("B",), f"B must have n = {n} rows (n x m), found {shape_of(s.B)}")
    if s.D is not None and s.D.shape[0] != n:
        bad(("D",), f"D must have n = {n} rows (n x p), found {shape_of(s.D)}")
    if s.D is None and (s.sets.internal is not None or s.grid.internal is not None):
        bad(("D",), "required key is missing: D (n x p) is needed because the subsystem declares an internal "
                    f"{'set' if s.sets.internal is not None else 'grid'}; omit those too for an uncoupled subsystem")
    if s.c is not None and s.c.size != n:
        bad(("c",), f"c must be an n-vector with n = {n} entries, found {s.c.size}")
    if s.disturbance is not None:
        dist = s.disturbance
        q = dist.set.shape[0]
        if dist.gain.shape != (n, q):
            bad(("disturbance", "gain"), f"gain must be n x q = {n}x{q} (q from the set), found {shape_of(dist.gain)}")
        if isinstance(dist.grid, DisturbancePoints):
            _disturbance_points(dist.grid.points, dist.set, bad)
        elif dist.grid.size not in (1, q):
            bad(("disturbance", "grid"), f"expected one width or {q} widths, found {dist.grid.size}")
        if M != 1:
            out.append(top(("M",), f"subsystem {s.name!r} has a disturbance, which cfabs supports for M = 1 only "
                                   f"(over M steps it would enter through Φ^n · gain), found M = {M}"))
    if s.input_map is not None:
        if s.B is None:
            bad(("input_map",), "input_map needs B (x+ = ... + B h(u)): B must have one column per component of h")
        elif s.B.shape[1] != len(s.input_map):
            bad(("input_map",), f"input_map has {len(s.input_map)} component(s) but B has m = {s.B.shape[1]} column(s); "
                                "B needs one column per component of h")
    if s.R.shape[0] != n:
        bad(("R",), f"R must have n = {n} rows (n x r), found {shape_of(s.R)}")
    if s.nonlinear is not None:
        nl = s.nonlinear
        q = nl.E.shape[1]
        if nl.E.shape[0] != n:
            bad(("nonlinear", "E"), f"E must be n x q with n = {n}, found {shape_of(nl.E)}")
        if nl.F.shape != (q, n):
            bad(("nonlinear", "F"), f"F must be q x n = {q}x{n} (q from E), found {shape_of(nl.F)}")
        ta, tb = true_slope_range(nl.phi)
        a, b = nl.slope
        if not (a <= ta and b >= tb):
            bad(("nonlinear", "slope"),
                f"declared slope range [{a}, {b}] does not contain the true slope range [{ta}, {tb}] of {nl.phi}; "
                f"declare [{ta}, {tb}] or wider")
        if M != 1:
            out.append(top(("M",), f"subsystem {s.name!r} is nonlinear, which needs M = 1 (the slope-restricted "
                                   f"construction eq. (5.7) is one-step), found M = {M}"))


def _disturbance_points(pts: FloatArray, box: FloatArray, bad: Callable[[Path, str], None]) -> None:
    """``disturbance.grid.points``: q-vectors inside the set, each once, a product grid when q > 1."""
    where = ("disturbance", "grid", "points")
    q = box.shape[0]
    if pts.shape[1] != q:
        bad(where, f"each point needs q = {q} coordinates (q from the set), found {pts.shape[1]}")
        return
    outside = np.flatnonzero(np.any((pts < box[:, 0]) | (pts > box[:, 1]), axis=1))
    if outside.size:
        bad(where + (int(outside[0]),), f"point {pts[outside[0]].tolist()} lies outside the disturbance set "
                                         f"{box.tolist()}; representative values must be points of the set")
        return
    try:
        value_grid_from_points(pts, box)
    except ValueError as exc:
        bad(where, str(exc))


def input_dim(s: Subsystem) -> int:
    """Dimension of the external input u: m, or the input box's with ``input_map`` (h maps it to B's m columns)."""
    if s.input_map is not None and s.sets.input is not None:
        return int(s.sets.input.shape[0])
    return s.m


def p_aux(s: Subsystem, M: MValue) -> int:
    """Internal inputs of the auxiliary subsystem: p for M = 1, n for M > 1, 0 without internal inputs."""
    return 0 if s.p == 0 else (s.p if M == 1 else s.A.shape[0])


def _set_issues(s: Subsystem, bad: Callable[[Path, str], None]) -> None:
    n, m = s.A.shape[0], input_dim(s)
    if s.sets.state.shape[0] != n:
        bad(("sets", "state"), f"state box needs one [lo, hi] per state dimension: expected {n}, found {s.sets.state.shape[0]}")
    if m and s.sets.input is None:
        bad(("sets",), f"sets.input is required because B has m = {m} input(s)")
    if s.input_map is not None and s.sets.input is not None:
        used = input_map_dims(s.input_map)
        if used > m:
            bad(("input_map",), f"input_map uses u{used - 1} but the input box has {m} dimension(s)")
    elif s.sets.input is not None and s.sets.input.shape[0] != m:
        bad(("sets", "input"), f"input box needs one [lo, hi] per input: expected m = {m}, found {s.sets.input.shape[0]}")
    if s.sets.internal is not None and s.D is not None and s.sets.internal.shape[0] != s.p:
        bad(("sets", "internal"), f"internal box needs one [lo, hi] per internal input: expected p = {s.p}, found {s.sets.internal.shape[0]}")


def _input_grid_issues(s: Subsystem, bad: Callable[[Path, str], None]) -> None:
    g, m = s.grid, input_dim(s)
    if m and g.input is None:
        bad(("grid",), f"grid.input is required because B has m = {m} input(s)")
    if isinstance(g.input, InputPoints):
        pts = g.input.points
        if pts.shape[1] != m:
            bad(("grid", "input", "points"), f"each input point needs m = {m} coordinates, found {pts.shape[1]}")
        elif s.sets.input is not None and s.sets.input.shape[0] == m:
            box = s.sets.input
            outside = np.any((pts < box[:, 0]) | (pts > box[:, 1]), axis=1)
            if outside.any():
                bad(("grid", "input", "points"), f"point {pts[np.argmax(outside)].tolist()} lies outside the input box {box.tolist()}")
    elif g.input is not None:
        if g.input.size not in (1, m):
            bad(("grid", "input"), f"expected one width or {m} widths, found {g.input.size}")
        elif s.sets.input is not None and s.sets.input.shape[0] == m:
            ok, counts = widths_fit(np.broadcast_to(g.input, (m,)), s.sets.input)
            if not ok:
                bad(("grid", "input"), f"cell width {g.input.tolist()} does not divide the input box {s.sets.input.tolist()} "
                                       f"(that gives {np.round(counts, 6).tolist()} cells); choose a width that divides hi - lo")


def _grid_issues(s: Subsystem, M: MValue, bad: Callable[[Path, str], None]) -> None:
    g, n = s.grid, s.A.shape[0]
    if g.state.size not in (1, n):
        bad(("grid", "state"), f"expected one width or {n} widths, found {g.state.size}")
    elif s.sets.state.shape[0] == n:
        ok, counts = widths_fit(np.broadcast_to(g.state, (n,)), s.sets.state)
        if not ok:
            bad(("grid", "state"), f"cell width {g.state.tolist()} does not divide the state box {s.sets.state.tolist()} "
                                   f"(that gives {np.round(counts, 6).tolist()} cells); choose a width that divides hi - lo")
    _input_grid_issues(s, bad)
    pa = p_aux(s, M)
    if isinstance(g.internal, np.ndarray) and isinstance(M, int) and g.internal.size not in (1, pa):
        bad(("grid", "internal"), f"expected one width or {pa} widths (internal inputs of the auxiliary subsystem), found {g.internal.size}")


def _symmetric(arr: FloatArray) -> bool:
    if np.array_equal(arr, arr.T):  # exactly symmetric (e.g. 1x1): the tolerance test is not needed
        return True
    return bool(np.allclose(arr, arr.T, rtol=0, atol=1e-12 * max(1.0, float(np.abs(arr).max()))))


def _certificate_issues(s: Subsystem, M: MValue, bad: Callable[[Path, str], None]) -> None:
    c = s.certificate
    if c is None:
        return
    n, m = s.A.shape[0], s.m
    pa = p_aux(s, M)
    if c.Mtilde.shape != (n, n):
        bad(("certificate", "Mtilde"), f"Mtilde must be n x n = {n}x{n}, found {shape_of(c.Mtilde)}")
    elif not _symmetric(c.Mtilde):
        bad(("certificate", "Mtilde"), "Mtilde must be symmetric")
    else:
        lmin = float(np.linalg.eigvalsh(c.Mtilde).min())
        if lmin <= 0:
            bad(("certificate", "Mtilde"), f"Mtilde must be positive definite, found smallest eigenvalue {lmin:.6g}")
    if c.K is not None and c.K.shape != (m, n):
        bad(("certificate", "K"), f"K must be m x n = {m}x{n}, found {shape_of(c.K)}"
                                  + ("; this subsystem has no input, so omit K" if m == 0 else ""))
    if s.input_map is not None and c.K is not None and np.any(c.K):
        bad(("certificate", "K"), "with input_map the interface eq. (8.15) is nu = nu_hat (K = 0): h(nu_hat + K (x - x_hat)) "
                                  "is not B-linear in x - x_hat; omit K (a linear map belongs in B)")
    if isinstance(M, int):
        for key, shape in (("X11", (pa, pa)), ("X12", (pa, n)), ("X22", (n, n))):
            got: FloatArray | None = getattr(c, key)
            if got is None:
                if pa:
                    bad(("certificate", key), f"required key is missing: the auxiliary subsystem has p' = {pa} internal "
                                              "input(s) (only a subsystem without internal inputs may omit X11, X12, X22)")
                continue
            arr: FloatArray = got
            if arr.shape != shape:
                bad(("certificate", key), f"{key} must be {shape[0]}x{shape[1]} (p' = {pa} internal inputs "
                                          f"of the auxiliary subsystem for M = {M}, n = {n}), found {shape_of(arr)}")
            elif key != "X12" and not _symmetric(arr):
                bad(("certificate", key), f"{key} must be symmetric")


def subsystem_issues(k: int, s: Subsystem, M: MValue, issue: Issue) -> list[SpecIssue]:
    """Every cross-field problem of ``subsystems[k]`` (shapes, sets, grids, certificate) for this ``M``."""
    out: list[SpecIssue] = []
    base: Path = ("subsystems", k)

    def bad(rel: Path, msg: str) -> None:
        out.append(issue(base + rel, msg))

    suspect_A = _A_disagrees(s)
    if suspect_A is not None:  # one wrong A, not a wrong D, R and sets: report A alone
        bad(("A",), suspect_A)
        return out
    _dynamics_issues(s, M, bad, out, issue)
    _set_issues(s, bad)
    _grid_issues(s, M, bad)
    _certificate_issues(s, M, bad)
    return out


def _A_disagrees(s: Subsystem) -> str | None:
    """A message when A's size disagrees with every other field that fixes n (at least two, all agreeing), else None.

    The state dimension n is read from A, so a mistyped A would otherwise be reported as wrong rows of D, R,
    B, c and a wrong number of state intervals.
    """
    others: dict[str, int] = {"R": s.R.shape[0], "sets.state": s.sets.state.shape[0]}
    if s.B is not None:
        others["B"] = s.B.shape[0]
    if s.D is not None:
        others["D"] = s.D.shape[0]
    if s.c is not None:
        others["c"] = s.c.size
    sizes = set(others.values())
    n = s.A.shape[0]
    if len(sizes) != 1 or s.A.shape[1] != n or n in sizes:  # a non-square A is reported as such
        return None
    (m,) = sizes
    return (f"A is {shape_of(s.A)}, but {', '.join(others)} all describe n = {m} state(s): expected A to be {m}x{m}; "
            f"fix A (or, if the subsystem really has {n} states, {', '.join(others)})")
