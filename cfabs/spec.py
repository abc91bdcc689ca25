"""The network spec (version 1): one typed pydantic model is the truth.

Loading a spec goes in three passes, and every problem found in a pass is
reported at once, each with its YAML path and line:column:

1. YAML parsing (:mod:`cfabs.yaml_source`), with positions of every value;
2. the pydantic model (:class:`SpecModel`, ``extra="forbid"``): keys, types,
   matrices, boxes and scalar ranges;
3. cross-field rules (shapes against each other, grids against boxes, slope
   ranges, coupling shape, declared internal sets containing ``(G)_i * prod X_j``).

The result is a :class:`Spec`: the validated model plus the expanded list of
subsystems (``count:`` replicated) and the dense coupling matrix ``G``.
"""

from __future__ import annotations

import difflib
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import SpecError, SpecIssue
from .nonlinear import true_slope_range
from .yaml_source import Path, SourceMap, format_path, load_yaml

# ---------------------------------------------------------------------------
# Field parsers (used as pydantic "before" validators)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _describe(x: Any) -> str:
    if isinstance(x, list):
        return f"a list of length {len(x)}"
    if isinstance(x, dict):
        return f"a mapping with keys {sorted(map(str, x))}"
    return f"{type(x).__name__} {x!r}"


def parse_matrix(v: Any, *, allow_inf: bool = False) -> np.ndarray:
    """A number (1x1) or a non-empty rectangular list of rows of numbers."""
    if isinstance(v, np.ndarray):
        arr = np.asarray(v, dtype=float)
        if arr.ndim != 2:
            raise ValueError(f"expected a 2-D matrix, found an array of shape {arr.shape}")
    elif _is_number(v):
        arr = np.array([[float(v)]])
    elif isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        widths = {len(r) for r in v}
        if len(widths) != 1:
            raise ValueError(f"rows have different lengths {sorted(widths)}; every row needs the same number of columns")
        for i, row in enumerate(v):
            for j, x in enumerate(row):
                if not _is_number(x):
                    raise ValueError(f"entry [{i}][{j}] must be a number, found {_describe(x)}")
        arr = np.array(v, dtype=float)
        if arr.size == 0:
            raise ValueError("expected a non-empty matrix, found empty rows")
    else:
        raise ValueError(f"expected a matrix (a number, or a list of rows like [[1.0, 0.0]]), found {_describe(v)}")
    if not allow_inf and not np.all(np.isfinite(arr)):
        i, j = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"entries must be finite, found {arr[i, j]} at [{i}][{j}]")
    return arr


def parse_box(v: Any) -> np.ndarray:
    """A list of ``[lo, hi]`` pairs, one per dimension, with finite lo < hi."""
    if not (isinstance(v, list) and v):
        raise ValueError(f"expected a box: a list of [lo, hi] pairs such as [[0.0, 0.5]], found {_describe(v)}")
    for d, pair in enumerate(v):
        if not (isinstance(pair, list) and len(pair) == 2 and all(_is_number(x) for x in pair)):
            raise ValueError(f"dimension {d}: expected a pair [lo, hi] of numbers, found {_describe(pair)}")
    arr = np.array(v, dtype=float)
    if not np.all(np.isfinite(arr)):
        d = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise ValueError(f"dimension {d}: bounds must be finite, found {v[d]}")
    bad = np.nonzero(arr[:, 0] >= arr[:, 1])[0]
    if bad.size:
        d = int(bad[0])
        raise ValueError(f"dimension {d}: empty or inverted interval [{v[d][0]}, {v[d][1]}]; expected lo < hi")
    return arr


def parse_widths(v: Any) -> np.ndarray:
    """A positive finite cell width: a number, or one per dimension."""
    if _is_number(v):
        arr = np.array([float(v)])
    elif isinstance(v, list) and v and all(_is_number(x) for x in v):
        arr = np.array(v, dtype=float)
    else:
        raise ValueError(f"expected a cell width (a number or a list of numbers), found {_describe(v)}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"cell widths must be positive and finite, found {v}")
    return arr


# ---------------------------------------------------------------------------
# The pydantic model


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, frozen=True)


class Nonlinear(_Model):
    """``x+ = A x + E phi(F x) + B u + D w + R noise`` (``Eq_58a``)."""

    E: np.ndarray
    F: np.ndarray
    phi: Literal["sin", "cos", "tanh", "atan", "sigmoid", "relu"]
    slope: tuple[float, float]

    @field_validator("E", "F", mode="before")
    @classmethod
    def _matrices(cls, v: Any) -> np.ndarray:
        return parse_matrix(v)

    @field_validator("slope", mode="before")
    @classmethod
    def _slope(cls, v: Any) -> tuple[float, float]:
        if not (isinstance(v, list) and len(v) == 2 and all(_is_number(x) for x in v)):
            raise ValueError(f"expected a slope range [a, b] (b may be .inf), found {_describe(v)}")
        a, b = float(v[0]), float(v[1])
        if not math.isfinite(a) or math.isnan(b) or b == -math.inf:
            raise ValueError(f"a must be finite and b finite or .inf, found [{a}, {b}]")
        if a > b:
            raise ValueError(f"inverted slope range [{a}, {b}]; expected a <= b")
        return (a, b)


class Sets(_Model):
    """Boxes: state set X_i, external input set U_i, declared internal set W_i."""

    state: np.ndarray
    input: np.ndarray | None = None
    internal: np.ndarray | None = None

    @field_validator("state", "input", "internal", mode="before")
    @classmethod
    def _boxes(cls, v: Any) -> np.ndarray | None:
        return None if v is None else parse_box(v)


class InputPoints(_Model):
    """A finite external input set, one point per list entry."""

    points: np.ndarray

    @field_validator("points", mode="before")
    @classmethod
    def _points(cls, v: Any) -> np.ndarray:
        return parse_matrix(v)


class Grid(_Model):
    """Cell widths (convention 4): δ for states, θ for inputs, β for internal inputs."""

    state: np.ndarray
    input: np.ndarray | InputPoints | None = None
    internal: np.ndarray | Literal["exact"] | None = None

    @field_validator("state", mode="before")
    @classmethod
    def _state(cls, v: Any) -> np.ndarray:
        return parse_widths(v)

    @field_validator("input", mode="before")
    @classmethod
    def _input(cls, v: Any) -> Any:
        if v is None or isinstance(v, (dict, InputPoints)):
            return v
        return parse_widths(v)

    @field_validator("internal", mode="before")
    @classmethod
    def _internal(cls, v: Any) -> Any:
        if v is None or v == "exact":
            return v
        if isinstance(v, str):
            raise ValueError(f"expected a cell width or \"exact\", found {v!r}")
        return parse_widths(v)


class Certificate(_Model):
    """A candidate storage-function certificate (``Eq_7a`` with ``Eq_888a``/``Eq_88a``)."""

    Mtilde: np.ndarray
    K: np.ndarray | None = None
    kappa_hat: float
    pi: float = Field(gt=0)
    X11: np.ndarray
    X12: np.ndarray
    X22: np.ndarray

    @field_validator("Mtilde", "K", "X11", "X12", "X22", mode="before")
    @classmethod
    def _matrices(cls, v: Any) -> np.ndarray | None:
        return None if v is None else parse_matrix(v)

    @field_validator("kappa_hat")
    @classmethod
    def _kappa(cls, v: float) -> float:
        if not 0.0 < v < 1.0:
            raise ValueError(f"kappa_hat must lie in (0, 1), found {v}")
        return v


class Subsystem(_Model):
    """One subsystem ``x+ = A x + [E phi(F x)] + B u + D w + R noise``."""

    name: str = Field(min_length=1)
    count: int = Field(default=1, ge=1)
    A: np.ndarray
    B: np.ndarray | None = None
    D: np.ndarray
    R: np.ndarray
    nonlinear: Nonlinear | None = None
    sets: Sets
    grid: Grid
    certificate: Certificate | None = None

    @field_validator("A", "B", "D", "R", mode="before")
    @classmethod
    def _matrices(cls, v: Any) -> np.ndarray | None:
        return None if v is None else parse_matrix(v)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return 0 if self.B is None else self.B.shape[1]

    @property
    def p(self) -> int:
        return self.D.shape[1]


class Network(_Model):
    """Compositional weights μ_i (``eq:V_comp``) and μ̄ (``Con111``)."""

    mu: float | list[float] | None = None
    mu_bar: float | None = None

    @field_validator("mu")
    @classmethod
    def _mu(cls, v: Any) -> Any:
        vals = [v] if _is_number(v) else (v or [])
        if any(not (math.isfinite(x) and x > 0) for x in vals):
            raise ValueError(f"mu must be positive and finite, found {v}")
        return v

    @field_validator("mu_bar")
    @classmethod
    def _mu_bar(cls, v: Any) -> Any:
        if v is not None and not 0.0 < v < 1.0:
            raise ValueError(f"mu_bar must lie in (0, 1), found {v}")
        return v


class Coupling(_Model):
    """``w = G x`` (``interconnection constraint original``)."""

    G: Any

    @field_validator("G", mode="before")
    @classmethod
    def _g(cls, v: Any) -> Any:
        if isinstance(v, dict):
            keys = set(v)
            if keys == {"file"}:
                if not isinstance(v["file"], str):
                    raise ValueError(f"file must be a path string, found {_describe(v['file'])}")
                return v
            if keys == {"ring"}:
                ring = v["ring"]
                if not (isinstance(ring, dict) and set(ring) <= {"gain"} and _is_number(ring.get("gain", 1.0))):
                    raise ValueError("ring expects {gain: <number>}, e.g. {ring: {gain: 1.0}}")
                return {"ring": {"gain": float(ring.get("gain", 1.0))}}
            if keys == {"laplacian"}:
                lap = v["laplacian"]
                graphs = ("complete", "cycle", "path", "star")
                if not (isinstance(lap, dict) and set(lap) == {"graph", "tau"} and lap["graph"] in graphs and _is_number(lap["tau"])):
                    raise ValueError(f"laplacian expects {{graph: one of {list(graphs)}, tau: <number>}}, found {v['laplacian']!r}")
                return {"laplacian": {"graph": lap["graph"], "tau": float(lap["tau"])}}
            hint = difflib.get_close_matches(next(iter(keys), ""), ["file", "ring", "laplacian"], n=1)
            raise ValueError(
                "expected a dense matrix, {file: ...}, {ring: {gain: ...}} or {laplacian: {graph: ..., tau: ...}}, "
                f"found keys {sorted(keys)}" + (f"; did you mean {hint[0]!r}?" if hint else "")
            )
        return parse_matrix(v)


class SpecModel(_Model):
    """The whole spec file, version 1."""

    version: Literal[1]
    name: str = Field(min_length=1)
    M: int | Literal["auto"]
    max_M: int = Field(default=10, ge=1)
    horizon: int = Field(ge=1)
    epsilon: float = Field(gt=0)
    initial_state: float | list[float]
    subsystems: list[Subsystem] = Field(min_length=1)
    coupling: Coupling
    network: Network | None = None

    @field_validator("M")
    @classmethod
    def _m(cls, v: Any) -> Any:
        if isinstance(v, int) and v < 1:
            raise ValueError(f"M must be an integer >= 1 or \"auto\", found {v}")
        return v


# ---------------------------------------------------------------------------
# The validated, expanded spec


@dataclass
class Spec:
    """A validated spec with ``count:`` expanded and the coupling matrix built.

    Attributes
    ----------
    model : SpecModel
        The validated model as written in the file.
    subsystems : list of Subsystem
        The expanded subsystems, in network order.
    origin : list of int
        For each expanded subsystem, its index in ``model.subsystems``.
    G : ndarray
        Dense coupling matrix, shape (sum p_i, sum n_i).
    initial_state : ndarray
        Length sum n_i.
    """

    model: SpecModel
    subsystems: list[Subsystem]
    origin: list[int]
    G: np.ndarray
    initial_state: np.ndarray
    source: FsPath | None = None
    text_hash: str = ""
    source_map: SourceMap = field(default_factory=SourceMap)

    @property
    def name(self) -> str:
        return self.model.name

    @property
    def M(self) -> int | str:
        return self.model.M

    @property
    def horizon(self) -> int:
        return self.model.horizon

    @property
    def epsilon(self) -> float:
        return self.model.epsilon

    @property
    def N(self) -> int:
        return len(self.subsystems)

    @property
    def mu(self) -> np.ndarray | None:
        net = self.model.network
        if net is None or net.mu is None:
            return None
        return np.broadcast_to(np.asarray(net.mu, dtype=float), (self.N,)).copy()

    @property
    def mu_bar(self) -> float | None:
        net = self.model.network
        return None if net is None else net.mu_bar

    def issue(self, path: Path, message: str) -> SpecIssue:
        """A :class:`SpecIssue` positioned at ``path`` in this spec's file."""
        line, col = self.source_map.locate(path)
        return SpecIssue(format_path(path), message, line, col)

    def path_of(self, i: int, *rest: str | int) -> Path:
        """YAML path of field ``rest`` of expanded subsystem ``i``."""
        return ("subsystems", self.origin[i], *rest)


# ---------------------------------------------------------------------------
# Loading


def _yaml_loc(loc: tuple, data: Any) -> tuple:
    """``loc`` without pydantic's union-branch tags (``int``, ``list[float]``, ``InputPoints``), which are no YAML keys."""
    out: list = []
    node = data
    for part in loc:
        if (isinstance(node, dict) and part in node) or (isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node)):
            out.append(part)
            node = node[part]
    return tuple(out)


def _pydantic_issues(exc: ValidationError, data: Any, smap: SourceMap) -> list[SpecIssue]:
    issues = []
    errors = exc.errors()
    for err in errors:
        loc = tuple(err["loc"])
        kind = err["type"]
        loc = _yaml_loc(loc[:-1], data) + loc[-1:] if kind == "missing" else _yaml_loc(loc, data)
        if kind == "is_instance_of" and any(e is not err and _yaml_loc(tuple(e["loc"]), data)[:len(loc)] == loc for e in errors):
            continue  # the numpy branch of a union (e.g. grid.input) when the other branch explains the problem
        msg = err["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if kind == "extra_forbidden":
            parent = _model_for(loc[:-1], data)
            key = str(loc[-1])
            hint = difflib.get_close_matches(key, parent, n=1, cutoff=0.5) if parent else []
            msg = f"unknown key {key!r}" + (f"; did you mean {hint[0]!r}?" if hint else "")
            if parent:
                msg += f" (allowed: {', '.join(parent)})"
            line, col = smap.locate(loc, key=True)
        elif kind == "missing":
            msg = "required key is missing"
            line, col = smap.locate(loc[:-1])
        else:
            if "input" in err and kind not in ("value_error",) and not isinstance(err["input"], (dict, list)):
                msg += f", found {err['input']!r}"
            line, col = smap.locate(loc)
        issues.append(SpecIssue(format_path(loc), msg, line, col))
    return issues


_FIELDS: dict[str, list[str]] = {
    "": list(SpecModel.model_fields),
    "subsystems": list(Subsystem.model_fields),
    "nonlinear": list(Nonlinear.model_fields),
    "sets": list(Sets.model_fields),
    "grid": list(Grid.model_fields),
    "certificate": list(Certificate.model_fields),
    "coupling": list(Coupling.model_fields),
    "network": list(Network.model_fields),
    "input": list(InputPoints.model_fields),
}


def _model_for(loc: tuple, data: Any) -> list[str]:
    names = [p for p in loc if isinstance(p, str)]
    return _FIELDS.get(names[-1] if names else "", [])


def load_spec(path: str | FsPath) -> Spec:
    """Read and validate a spec file.

    Parameters
    ----------
    path : str or Path
        The YAML file.

    Returns
    -------
    Spec

    Raises
    ------
    SpecError
        Listing every problem found, each with path, line and column.
    """
    p = FsPath(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SpecError(f"cannot read spec: {exc.strerror}", str(p)) from None
    return parse_spec(text, source=p)


def parse_spec(text: str, source: str | FsPath | None = None) -> Spec:
    """Validate spec text; ``source`` names the file in messages and anchors ``{file: ...}``."""
    src = str(source) if source is not None else None
    data, smap = load_yaml(text, src)
    if not isinstance(data, dict):
        raise SpecError([SpecIssue("", f"expected a mapping of keys (version, name, M, ...), found {_describe(data)}", 1, 1)], src)
    try:
        model = SpecModel.model_validate(data)
    except ValidationError as exc:
        issues = _pydantic_issues(exc, data, smap)
        raise SpecError(issues + _issues_of_valid_subsystems(data, smap, issues), src) from None
    spec = Spec(
        model=model,
        subsystems=[],
        origin=[],
        G=np.zeros((0, 0)),
        initial_state=np.zeros(0),
        source=FsPath(source) if source is not None else None,
        text_hash=hashlib.sha256(text.encode()).hexdigest(),
        source_map=smap,
    )
    issues = _cross_field_issues(spec)
    if issues:
        raise SpecError(issues, src)
    return spec


# ---------------------------------------------------------------------------
# Cross-field rules


def _shape(arr: np.ndarray | None) -> str:
    return "absent" if arr is None else f"{arr.shape[0]}x{arr.shape[1]}"


def _widths_fit(widths: np.ndarray, box: np.ndarray) -> tuple[bool, np.ndarray]:
    counts = (box[:, 1] - box[:, 0]) / widths
    ok = np.abs(counts - np.round(counts)) <= 1e-9 * np.maximum(1.0, counts)
    return bool(np.all(ok & (np.round(counts) >= 1))), counts


def _issues_of_valid_subsystems(data: dict, smap: SourceMap, found: list[SpecIssue]) -> list[SpecIssue]:
    """Cross-field problems of the subsystems that *do* pass the model, when another part of the file does not.

    So that a file with an unknown key elsewhere still reports, say, a non-square A at the same time.
    """
    from types import SimpleNamespace

    M = data.get("M")
    M = M if (isinstance(M, int) and not isinstance(M, bool) and M >= 1) or M == "auto" else 1

    def issue(path: Path, message: str) -> SpecIssue:
        line, col = smap.locate(path)
        return SpecIssue(format_path(path), message, line, col)

    shim = SimpleNamespace(model=SimpleNamespace(M=M), issue=issue)
    seen = {(i.path, i.message) for i in found}
    out: list[SpecIssue] = []
    entries = data.get("subsystems")
    for k, entry in enumerate(entries if isinstance(entries, list) else []):
        try:
            sub = Subsystem.model_validate(entry)
        except ValidationError:
            continue  # its own problems are already in `found`
        for i in _subsystem_issues(shim, k, sub):  # type: ignore[arg-type]
            if (i.path, i.message) not in seen and not (i.path == "M" and not isinstance(data.get("M"), int)):
                out.append(i)
    return out


def _subsystem_issues(spec: Spec, k: int, s: Subsystem) -> list[SpecIssue]:
    out: list[SpecIssue] = []
    base: Path = ("subsystems", k)
    M = spec.model.M

    def bad(rel: tuple, msg: str) -> None:
        out.append(spec.issue(base + rel, msg))

    n = s.A.shape[0]
    if s.A.shape[1] != n:
        bad(("A",), f"A must be square (n x n), found {_shape(s.A)}")
    m = s.m
    if s.B is not None and s.B.shape[0] != n:
        bad(("B",), f"B must have n = {n} rows (n x m), found {_shape(s.B)}")
    if s.D.shape[0] != n:
        bad(("D",), f"D must have n = {n} rows (n x p), found {_shape(s.D)}")
    if s.R.shape[0] != n:
        bad(("R",), f"R must have n = {n} rows (n x r), found {_shape(s.R)}")
    if s.nonlinear is not None:
        nl = s.nonlinear
        q = nl.E.shape[1]
        if nl.E.shape[0] != n:
            bad(("nonlinear", "E"), f"E must be n x q with n = {n}, found {_shape(nl.E)}")
        if nl.F.shape != (q, n):
            bad(("nonlinear", "F"), f"F must be q x n = {q}x{n} (q from E), found {_shape(nl.F)}")
        ta, tb = true_slope_range(nl.phi)
        a, b = nl.slope
        if not (a <= ta and b >= tb):
            bad(("nonlinear", "slope"),
                f"declared slope range [{a}, {b}] does not contain the true slope range [{ta}, {tb}] of {nl.phi}; "
                f"declare [{ta}, {tb}] or wider")
        if M != 1:
            out.append(spec.issue(("M",), f"subsystem {s.name!r} is nonlinear, which needs M = 1 (the slope-restricted "
                                          f"construction Eq_88a is one-step), found M = {M}"))
    # sets
    if s.sets.state.shape[0] != n:
        bad(("sets", "state"), f"state box needs one [lo, hi] per state dimension: expected {n}, found {s.sets.state.shape[0]}")
    if m and s.sets.input is None:
        bad(("sets",), f"sets.input is required because B has m = {m} input(s)")
    if s.sets.input is not None and s.sets.input.shape[0] != m:
        bad(("sets", "input"), f"input box needs one [lo, hi] per input: expected m = {m}, found {s.sets.input.shape[0]}")
    if s.sets.internal is not None and s.sets.internal.shape[0] != s.p:
        bad(("sets", "internal"), f"internal box needs one [lo, hi] per internal input: expected p = {s.p}, found {s.sets.internal.shape[0]}")
    # grids
    g = s.grid
    if g.state.size not in (1, n):
        bad(("grid", "state"), f"expected one width or {n} widths, found {g.state.size}")
    elif s.sets.state.shape[0] == n:
        ok, counts = _widths_fit(np.broadcast_to(g.state, (n,)), s.sets.state)
        if not ok:
            bad(("grid", "state"), f"cell width {g.state.tolist()} does not divide the state box {s.sets.state.tolist()} "
                                   f"(that gives {np.round(counts, 6).tolist()} cells); choose a width that divides hi - lo")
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
            ok, counts = _widths_fit(np.broadcast_to(g.input, (m,)), s.sets.input)
            if not ok:
                bad(("grid", "input"), f"cell width {g.input.tolist()} does not divide the input box {s.sets.input.tolist()} "
                                       f"(that gives {np.round(counts, 6).tolist()} cells); choose a width that divides hi - lo")
    p_aux = s.p if M == 1 else n
    if isinstance(g.internal, np.ndarray) and isinstance(M, int) and g.internal.size not in (1, p_aux):
        bad(("grid", "internal"), f"expected one width or {p_aux} widths (internal inputs of the auxiliary subsystem), found {g.internal.size}")
    # certificate
    c = s.certificate
    if c is not None:
        cb = base + ("certificate",)
        if c.Mtilde.shape != (n, n):
            out.append(spec.issue(cb + ("Mtilde",), f"Mtilde must be n x n = {n}x{n}, found {_shape(c.Mtilde)}"))
        elif not np.allclose(c.Mtilde, c.Mtilde.T, rtol=0, atol=1e-12 * max(1.0, np.abs(c.Mtilde).max())):
            out.append(spec.issue(cb + ("Mtilde",), "Mtilde must be symmetric"))
        else:
            lmin = float(np.linalg.eigvalsh(c.Mtilde).min())
            if lmin <= 0:
                out.append(spec.issue(cb + ("Mtilde",), f"Mtilde must be positive definite, found smallest eigenvalue {lmin:.6g}"))
        if c.K is not None and c.K.shape != (m, n):
            out.append(spec.issue(cb + ("K",), f"K must be m x n = {m}x{n}, found {_shape(c.K)}"
                                  + ("; this subsystem has no input, so omit K" if m == 0 else "")))
        if isinstance(M, int):
            for key, shape in (("X11", (p_aux, p_aux)), ("X12", (p_aux, n)), ("X22", (n, n))):
                arr = getattr(c, key)
                if arr.shape != shape:
                    out.append(spec.issue(cb + (key,), f"{key} must be {shape[0]}x{shape[1]} (p' = {p_aux} internal inputs "
                                                       f"of the auxiliary subsystem for M = {M}, n = {n}), found {_shape(arr)}"))
                elif key != "X12" and not np.allclose(arr, arr.T, rtol=0, atol=1e-12 * max(1.0, np.abs(arr).max())):
                    out.append(spec.issue(cb + (key,), f"{key} must be symmetric"))
    return out


def _cross_field_issues(spec: Spec) -> list[SpecIssue]:
    model = spec.model
    issues: list[SpecIssue] = []
    names: dict[str, int] = {}
    for k, s in enumerate(model.subsystems):
        issues += _subsystem_issues(spec, k, s)
        expanded = [s.name] if s.count == 1 else [f"{s.name}_{j + 1}" for j in range(s.count)]
        for nm in expanded:
            if nm in names:
                issues.append(spec.issue(("subsystems", k, "name"), f"subsystem name {nm!r} is already used by subsystems[{names[nm]}]"))
            names[nm] = k
        for nm in expanded:
            spec.subsystems.append(s if s.count == 1 else s.model_copy(update={"name": nm, "count": 1}))
            spec.origin.append(k)
    if issues:
        return issues  # later rules need consistent shapes
    ns = [s.n for s in spec.subsystems]
    ps = [s.p for s in spec.subsystems]
    n_tot, p_tot = sum(ns), sum(ps)
    # initial state
    x0 = model.initial_state
    if isinstance(x0, list):
        if len(x0) != n_tot:
            issues.append(spec.issue(("initial_state",), f"expected a scalar or {n_tot} values (sum of n_i), found {len(x0)}"))
        spec.initial_state = np.asarray(x0, dtype=float)
    else:
        spec.initial_state = np.full(n_tot, float(x0))
    if not np.all(np.isfinite(spec.initial_state)):
        issues.append(spec.issue(("initial_state",), "initial state must be finite"))
    # network weights
    net = model.network
    if net is not None and isinstance(net.mu, list) and len(net.mu) != spec.N:
        issues.append(spec.issue(("network", "mu"), f"expected a scalar or {spec.N} weights (one per subsystem after count expansion), found {len(net.mu)}"))
    # coupling
    G, g_issues = _build_coupling(spec, ns, ps)
    issues += g_issues
    if G is not None:
        if G.shape != (p_tot, n_tot):
            issues.append(spec.issue(("coupling", "G"), f"G must be (sum p_i) x (sum n_i) = {p_tot}x{n_tot}, found {G.shape[0]}x{G.shape[1]}"))
        elif not np.all(np.isfinite(G)):
            issues.append(spec.issue(("coupling", "G"), "G must have finite entries"))
        else:
            spec.G = G
            issues += _well_posedness_issues(spec)
    return issues


def _build_coupling(spec: Spec, ns: list[int], ps: list[int]) -> tuple[np.ndarray | None, list[SpecIssue]]:
    raw = spec.model.coupling.G
    path = ("coupling", "G")
    if isinstance(raw, np.ndarray):
        return raw, []
    if "file" in raw:
        base = spec.source.parent if spec.source is not None else FsPath.cwd()
        f = base / raw["file"]
        try:
            G = read_matrix_file(f)
        except (OSError, ValueError) as exc:
            return None, [spec.issue(path + ("file",), f"cannot read coupling matrix {str(f)!r}: {exc}")]
        return G, []
    if "ring" in raw:
        gain = raw["ring"]["gain"]
        N = len(ns)
        bad = [i for i in range(N) if ps[i] != ns[i - 1]]
        if bad:
            i = bad[0]
            return None, [spec.issue(path, f"ring coupling w_i = gain * x_(i-1) needs p_i = n_(i-1); subsystem "
                                           f"{spec.subsystems[i].name!r} has p = {ps[i]} but its predecessor has n = {ns[i - 1]}")]
        G = np.zeros((sum(ps), sum(ns)))
        xo = np.concatenate([[0], np.cumsum(ns)])
        wo = np.concatenate([[0], np.cumsum(ps)])
        for i in range(N):
            j = (i - 1) % N
            G[wo[i]:wo[i + 1], xo[j]:xo[j + 1]] = gain * np.eye(ns[j])
        return G, []
    lap = raw["laplacian"]
    d = ns[0]
    if any(n != d for n in ns) or any(p != d for p in ps):
        return None, [spec.issue(path, "laplacian coupling G = -tau * (L kron I) needs every subsystem to have the same "
                                       f"n_i = p_i; found n = {ns[:5]}..., p = {ps[:5]}...")]
    L = graph_laplacian(lap["graph"], len(ns))
    return -lap["tau"] * np.kron(L, np.eye(d)), []


def graph_laplacian(graph: str, N: int) -> np.ndarray:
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
    return np.diag(adj.sum(axis=1)) - adj


def read_matrix_file(path: FsPath) -> np.ndarray:
    """Read a dense matrix from ``.mtx`` (Matrix Market), ``.npy`` or ``.csv``."""
    suffix = path.suffix.lower()
    if suffix == ".mtx":
        import scipy.io

        arr = scipy.io.mmread(str(path))
        arr = arr.toarray() if hasattr(arr, "toarray") else np.asarray(arr)
    elif suffix == ".npy":
        arr = np.load(path, allow_pickle=False)
    elif suffix == ".csv":
        arr = np.loadtxt(path, delimiter=",", ndmin=2)
    else:
        raise ValueError(f"unsupported extension {suffix!r}; use .mtx, .npy or .csv")
    arr = np.asarray(arr, dtype=float)
    if arr.ndim != 2:
        raise ValueError(f"expected a 2-D matrix, found shape {arr.shape}")
    return arr


def interval_image(G: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Interval hull of ``G * box`` (exact for a box: each row is a linear form).

    Returns an array of shape (G.shape[0], 2).
    """
    lo, hi = box[:, 0], box[:, 1]
    Gp, Gm = np.maximum(G, 0.0), np.minimum(G, 0.0)
    return np.stack([Gp @ lo + Gm @ hi, Gp @ hi + Gm @ lo], axis=1)


def state_box(spec: Spec) -> np.ndarray:
    """The product box prod_i X_i, shape (sum n_i, 2)."""
    return np.concatenate([s.sets.state for s in spec.subsystems], axis=0)


def _well_posedness_issues(spec: Spec) -> list[SpecIssue]:
    """A declared W_i must contain (G)_i * prod X_j (``interconnection constraint original``)."""
    img = interval_image(spec.G, state_box(spec))
    out = []
    off = 0
    tol = 1e-12
    for i, s in enumerate(spec.subsystems):
        rows = img[off:off + s.p]
        off += s.p
        W = s.sets.internal
        if W is None:
            continue
        scale = tol * max(1.0, float(np.abs(rows).max(initial=0.0)), float(np.abs(W).max()))
        bad = (rows[:, 0] < W[:, 0] - scale) | (rows[:, 1] > W[:, 1] + scale)
        if bad.any():
            d = int(np.argmax(bad))
            out.append(spec.issue(spec.path_of(i, "sets", "internal"),
                                  f"ill-posed interconnection for {s.name!r}: the declared internal set {W[d].tolist()} (dimension {d}) "
                                  f"does not contain (G)_i * prod X_j = [{rows[d, 0]:.6g}, {rows[d, 1]:.6g}]; widen W_i or shrink the state sets"))
    return out
