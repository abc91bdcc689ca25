"""The typed spec (version 1): pydantic models of the file and the validated, expanded :class:`Spec`.

Every model is strict (no string-to-number or boolean-to-number coercion) and
forbids unknown keys. :class:`Spec` is frozen: it is built once, by
:func:`cfabs.spec.load.parse_spec`, from pieces computed beforehand.
"""

from __future__ import annotations

import difflib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..errors import SpecIssue
from ..network.nonlinear import parse_input_map
from .fields import describe, is_number, parse_box, parse_matrix, parse_vector, parse_widths
from .types import FloatArray
from .yaml_source import Path, SourceMap, format_path

#: Longest subsystem name (it becomes part of file names).
MAX_NAME_LENGTH = 100
_SAFE_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, frozen=True, strict=True)


class Nonlinear(_Model):
    """``x+ = A x + E phi(F x) + B u + D w + R noise`` (``Eq_58a``)."""

    E: FloatArray = Field(description="n x q matrix E of the term E phi(F x).")
    F: FloatArray = Field(description="q x n matrix F inside phi(F x).")
    phi: Literal["sin", "cos", "tanh", "atan", "sigmoid", "relu"] = Field(
        description="The scalar nonlinearity phi, applied to each entry of F x.")
    slope: tuple[float, float] = Field(
        description="Declared slope range [a, b] of phi (b may be .inf); it must contain phi's true range.")

    @field_validator("E", "F", mode="before")
    @classmethod
    def _matrices(cls, v: Any) -> FloatArray:
        return parse_matrix(v)

    @field_validator("slope", mode="before")
    @classmethod
    def _slope(cls, v: Any) -> tuple[float, float]:
        if not (isinstance(v, list) and len(v) == 2 and all(is_number(x) for x in v)):
            raise ValueError(f"expected a slope range [a, b] (b may be .inf), found {describe(v)}")
        a, b = float(v[0]), float(v[1])
        if not math.isfinite(a) or math.isnan(b) or b == -math.inf:
            raise ValueError(f"a must be finite and b finite or .inf, found [{a}, {b}]")
        if a > b:
            raise ValueError(f"inverted slope range [{a}, {b}]; expected a <= b")
        return (a, b)


class Sets(_Model):
    """Boxes: state set X_i, external input set U_i, declared internal set W_i."""

    state: FloatArray = Field(description="State set X_i: one [lo, hi] per state dimension.")
    input: FloatArray | None = Field(
        default=None, description="External input set U_i: one [lo, hi] per input dimension (required with B).")
    internal: FloatArray | None = Field(
        default=None, description="Declared internal-input set W_i (optional); it must contain (G)_i ∏X_j.")

    @field_validator("input", "internal", mode="before")
    @classmethod
    def _boxes(cls, v: Any) -> FloatArray | None:
        return None if v is None else parse_box(v)

    @field_validator("state", mode="before")
    @classmethod
    def _state(cls, v: Any) -> FloatArray:
        try:
            return parse_box(v)
        except ValueError as exc:
            if "must be finite" not in str(exc):
                raise
            raise ValueError(f"{exc}: a finite abstraction needs a bounded state set. For a free axis write a box wide "
                             "enough for it (e.g. its equilibrium ± 5 stationary standard deviations); `cfabs bound "
                             "--mdps` then reports the exit mass that box costs, and a safe set (`synthesize --safe`) "
                             "may still leave the axis unbounded with [-inf, inf]") from None


class InputPoints(_Model):
    """A finite external input set, one point per list entry."""

    points: FloatArray = Field(description="The finite input set: one point (a list of m numbers) per entry.")

    @field_validator("points", mode="before")
    @classmethod
    def _points(cls, v: Any) -> FloatArray:
        return parse_matrix(v)


class Grid(_Model):
    """Cell widths: δ for states, θ for inputs, β for internal inputs (``Eq_9a``-``Eq_10a`` grids)."""

    state: FloatArray = Field(
        description="State cell widths δ (one number, or one per dimension); each must divide its state interval.")
    input: FloatArray | InputPoints | None = Field(
        default=None, description="Input cell widths θ, or {points: [[...], ...]} for a finite input set.")
    internal: FloatArray | Literal["exact"] | None = Field(
        default=None, description="Internal-input cell widths β (ceil(width/β) cells centred on W̃_i), or \"exact\" "
        "for the lattice that holds every coupled grid state (β = 0).")

    @field_validator("state", mode="before")
    @classmethod
    def _state(cls, v: Any) -> FloatArray:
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


class DisturbancePoints(_Model):
    """Explicit representative disturbances d̂: one q-vector per list entry (for q = 1, plain numbers).

    With q > 1 the points must be every combination of their coordinates' values (a product grid).
    """

    points: FloatArray = Field(description="Representative disturbances: one q-vector per entry (plain numbers when q = 1), inside the set.")

    @field_validator("points", mode="before")
    @classmethod
    def _points(cls, v: Any) -> FloatArray:
        if isinstance(v, list) and v and all(is_number(x) for x in v):
            v = [[x] for x in v]
        return parse_matrix(v)


class Disturbance(_Model):
    """A bounded external disturbance d ∈ ``set`` entering as ``gain · d``, quantised by ``grid``.

    ``grid`` is a cell width (cells centred on the set, as for internal inputs) or
    ``{points: [...]}``, explicit values inside the set; Π_d maps d to the nearest one. The
    abstraction treats d̂ as an adversarial input (an extra internal-input dimension of the MDP);
    a one-point set (lo = hi) is allowed.
    """

    gain: FloatArray = Field(description="n x d gain of the disturbance d (it enters the update as gain · d).")
    set: FloatArray = Field(description="Disturbance set: one [lo, hi] per dimension of d (lo = hi allowed).")
    grid: FloatArray | DisturbancePoints = Field(description="Cell widths of the disturbance (one number, or one per dimension), or {points: [...]}: the finite values of d.")

    @field_validator("gain", mode="before")
    @classmethod
    def _gain(cls, v: Any) -> FloatArray:
        return parse_matrix(v)

    @field_validator("set", mode="before")
    @classmethod
    def _set(cls, v: Any) -> FloatArray:
        return parse_box(v, closed=True)

    @field_validator("grid", mode="before")
    @classmethod
    def _grid(cls, v: Any) -> Any:
        if isinstance(v, (dict, DisturbancePoints)):
            return v
        return parse_widths(v)


class Certificate(_Model):
    """A candidate storage-function certificate (``Eq_7a`` with ``Eq_888a``/``Eq_88a``)."""

    Mtilde: FloatArray = Field(description="M̃_i: n x n symmetric positive definite matrix of the storage function "
                               "V_i (eq. (5.6)).")
    K: FloatArray | None = Field(default=None, description="m x n interface gain, default zero "
                                 "(ν = K (x − x̂) + ν̂).")
    kappa_hat: float = Field(description="κ̂_i in (0, 1) of the local LMI (eq. (5.8) / eq. (5.7)).")
    pi: float = Field(gt=0, allow_inf_nan=False, description="π_i > 0 of the local LMI (eq. (5.8) / eq. (5.7)).")
    X11: FloatArray | None = Field(  # optional only without internal inputs (p' = 0: a single system)
        default=None, description="p' x p' block of the supply-rate matrix X_i (p' = internal inputs of the "
        "auxiliary subsystem: p for M = 1, n for M > 1).")
    X12: FloatArray | None = Field(default=None, description="p' x n block of X_i; X21 = X12ᵀ.")
    X22: FloatArray | None = Field(  # default 0 when p' = 0
        default=None, description="n x n block of X_i (default zero without internal inputs).")

    @field_validator("Mtilde", "K", "X11", "X12", "X22", mode="before")
    @classmethod
    def _matrices(cls, v: Any) -> FloatArray | None:
        return None if v is None else parse_matrix(v)

    @field_validator("kappa_hat")
    @classmethod
    def _kappa(cls, v: float) -> float:
        if not 0.0 < v < 1.0:
            raise ValueError(f"kappa_hat must lie in (0, 1), found {v}")
        return v


class Subsystem(_Model):
    """One subsystem ``x+ = A x + [E phi(F x)] + B u + D w + c + R noise`` (``B h(u)`` with ``input_map``).

    ``D`` is optional (no internal input: p = 0, e.g. a single system); ``c`` is an
    optional constant n-vector (default 0).
    """

    name: str = Field(min_length=1, description="Unique name (letters, digits, '_', '-', '.'; it becomes part of "
                      "file names).")
    count: int = Field(default=1, ge=1, description="Replicate the subsystem N times (named NAME_1 .. NAME_N); "
                       "default 1.")
    A: FloatArray = Field(description="n x n state matrix (a bare number is a 1x1 matrix).")
    B: FloatArray | None = Field(default=None, description="n x m external input matrix; omitted: no external input.")
    D: FloatArray | None = Field(default=None, description="n x p internal input matrix; omitted: no internal input "
                                 "(p = 0).")
    c: FloatArray | None = Field(default=None, description="Constant n-vector added at every step (default zero).")
    R: FloatArray = Field(description="n x r noise gain; the noise is N(0, I_r), independent at every step.")
    input_map: tuple[str, ...] | None = Field(
        default=None, description="Input map h: one expression in u0, u1, ... per column of B (the update has B h(u)).")
    disturbance: Disturbance | None = Field(
        default=None, description="A bounded external disturbance (treated as an adversarial input).")
    nonlinear: Nonlinear | None = Field(default=None, description="The term E phi(F x) of a nonlinear subsystem "
                                        "(eq. (5.4); M = 1 only).")
    sets: Sets = Field(description="The boxes X_i, U_i and (optionally) W_i.")
    grid: Grid = Field(description="The grids of states, inputs and internal inputs.")
    certificate: Certificate | None = Field(
        default=None, description="A storage-function certificate (optional; `cfabs certify` fills it in).")

    @field_validator("A", "B", "D", "R", mode="before")
    @classmethod
    def _matrices(cls, v: Any) -> FloatArray | None:
        return None if v is None else parse_matrix(v)

    @field_validator("c", mode="before")
    @classmethod
    def _constant(cls, v: Any) -> FloatArray | None:
        return None if v is None else parse_vector(v)

    @field_validator("input_map", mode="before")
    @classmethod
    def _input_map(cls, v: Any) -> tuple[str, ...] | None:
        return None if v is None else parse_input_map(v)

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if len(v) > MAX_NAME_LENGTH or not _SAFE_NAME.fullmatch(v):
            raise ValueError(f"subsystem name {v[:40]!r}{'...' if len(v) > 40 else ''} is not safe as a file name; use at most "
                             f"{MAX_NAME_LENGTH} letters, digits, '_', '-' and '.', not starting with '.'")
        return v

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        return 0 if self.B is None else int(self.B.shape[1])

    @property
    def p(self) -> int:
        return 0 if self.D is None else int(self.D.shape[1])

    @property
    def D_matrix(self) -> FloatArray:
        """D, or the n x 0 matrix without internal inputs."""
        return np.zeros((self.n, 0)) if self.D is None else self.D

    @property
    def constant(self) -> FloatArray:
        """c, or the zero n-vector."""
        return np.zeros(self.n) if self.c is None else self.c


class Network(_Model):
    """Compositional weights μ_i (``eq:V_comp``) and μ̄ (``Con111``)."""

    mu: float | list[float] | None = Field(
        default=None, description="Weights μ_i of V = Σ μ_i V_i (eq. (4.5)): one number, or one per subsystem after "
        "count: is expanded; default 1.")
    mu_bar: float | None = Field(
        default=None, description="μ̄ in (0, 1) of eq. (4.6); needed when some internal grid has β > 0.")

    @field_validator("mu")
    @classmethod
    def _mu(cls, v: Any) -> Any:
        vals = [v] if is_number(v) else (v or [])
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

    G: Any = Field(description="w = G x: a dense (Σ p_i) x (Σ n_i) matrix, {file: ...}, {ring: {gain: ...}} or "
                   "{laplacian: {graph: ..., tau: ...}}.")

    @field_validator("G", mode="before")
    @classmethod
    def _g(cls, v: Any) -> Any:
        if isinstance(v, dict):
            keys = set(v)
            if keys == {"file"}:
                if not isinstance(v["file"], str):
                    raise ValueError(f"file must be a path string, found {describe(v['file'])}")
                return v
            if keys == {"ring"}:
                ring = v["ring"]
                if not (isinstance(ring, dict) and set(ring) <= {"gain"} and is_number(ring.get("gain", 1.0))):
                    raise ValueError("ring expects {gain: <number>}, e.g. {ring: {gain: 1.0}}")
                return {"ring": {"gain": float(ring.get("gain", 1.0))}}
            if keys == {"laplacian"}:
                lap = v["laplacian"]
                graphs = ("complete", "cycle", "path", "star")
                if not (isinstance(lap, dict) and set(lap) == {"graph", "tau"} and lap["graph"] in graphs and is_number(lap["tau"])):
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

    version: Literal[1] = Field(description="The version of the spec format: 1.")
    name: str = Field(min_length=1, description="The network's name (printed in every report).")
    M: int | Literal["auto"] = Field(description="Lifting horizon M (an integer >= 1), or \"auto\": "
                                     "`cfabs certify` chooses M up to max_M.")
    max_M: int = Field(default=10, ge=1, description="The largest M that M: auto tries (default 10).")
    horizon: int = Field(ge=1, description="T_d: the guarantee holds at the times k = jM, j = 0..T_d.")
    epsilon: float = Field(gt=0, allow_inf_nan=False, description="The default ε of `cfabs bound`: how close network and abstraction "
                           "stay.")
    initial_state: float | list[float] = Field(
        description="The initial state: one number (every state dimension) or a list of length Σ n_i.")
    subsystems: list[Subsystem] = Field(min_length=1, description="The subsystems (at least one).")
    coupling: Coupling | None = Field(  # optional when no subsystem has internal inputs (G is then (0 x sum n_i))
        default=None, description="The interconnection w = G x (optional when no subsystem has internal inputs).")
    network: Network | None = Field(default=None, description="The compositional weights μ_i and μ̄ (optional).")

    @field_validator("version", mode="before")
    @classmethod
    def _version(cls, v: Any) -> int:
        if type(v) is not int or v != 1:
            raise ValueError(f"expected version: 1, found {describe(v)}")
        return v

    @field_validator("M")
    @classmethod
    def _m(cls, v: Any) -> Any:
        if isinstance(v, int) and v < 1:
            raise ValueError(f"M must be an integer >= 1 or \"auto\", found {v}")
        return v


@dataclass(frozen=True, eq=False)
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
    G: FloatArray
    initial_state: FloatArray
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
    def mu(self) -> FloatArray | None:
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
        return SpecIssue(format_path(path), message, line, col, self.source_map.subject(path))

    def path_of(self, i: int, *rest: str | int) -> Path:
        """YAML path of field ``rest`` of expanded subsystem ``i``."""
        return ("subsystems", self.origin[i], *rest)
