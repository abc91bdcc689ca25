"""Loading a spec: bounded file reading, then three validation passes, each reporting every problem at once.

1. YAML parsing (:mod:`cfabs.spec.yaml_source`), with positions of every value;
2. the pydantic model (:class:`SpecModel`, strict, ``extra="forbid"``);
3. size caps (:mod:`cfabs.spec.caps`), then cross-field rules (shapes, grids
   against boxes, slopes, coupling, initial state, well-posedness).

The result is a frozen :class:`Spec` built once from the pieces. Every failure
while loading is a :class:`SpecError`.
"""

from __future__ import annotations

import codecs
import hashlib
import os
import stat
from collections.abc import Callable
from pathlib import Path as FsPath
from typing import Any, TypeVar

import numpy as np
from pydantic import ValidationError

from ..errors import SpecError, SpecIssue
from .caps import grid_issues, model_cap_issues
from .fields import describe
from .issues import pydantic_issues
from .limits import DEFAULT_LIMITS, ENV_MAX_SPEC_BYTES, SpecLimits
from .model import Spec, SpecModel, Subsystem
from .network import all_finite, build_coupling, interval_image, well_posedness_issues
from .rules import Issue, subsystem_issues
from .types import FloatArray
from .yaml_source import Path, SourceMap, format_path, load_yaml

T = TypeVar("T")

_BOMS = ((codecs.BOM_UTF32_LE, "UTF-32"), (codecs.BOM_UTF32_BE, "UTF-32"),
         (codecs.BOM_UTF16_LE, "UTF-16"), (codecs.BOM_UTF16_BE, "UTF-16"))


def _max_bytes(limits: SpecLimits, max_bytes: int | None, src: str) -> int:
    if max_bytes is not None:
        return max_bytes
    env = os.environ.get(ENV_MAX_SPEC_BYTES)
    if env is None:
        return limits.max_spec_bytes
    try:
        value = int(env)
    except ValueError:
        value = -1
    if value < 1:
        raise SpecError(f"{ENV_MAX_SPEC_BYTES} must be a positive number of bytes, found {env!r}", src)
    return value


def read_spec_bytes(path: FsPath, cap: int) -> bytes:
    """The bytes of a regular file of at most ``cap`` bytes (FIFOs, devices and directories are refused)."""
    src = str(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise SpecError(f"cannot read spec: {exc.strerror or exc}", src) from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            kind = "a directory" if stat.S_ISDIR(info.st_mode) else "not a regular file (a device, FIFO or socket)"
            raise SpecError(f"cannot read spec: it is {kind}; give the path of a YAML file", src)
        if info.st_size > cap:
            raise SpecError(f"the spec file has {info.st_size} bytes, over the limit of {cap} bytes; set "
                            f"{ENV_MAX_SPEC_BYTES} or pass max_bytes= to lift it", src)
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(cap + 1)
    except OSError as exc:
        raise SpecError(f"cannot read spec: {exc.strerror or exc}", src) from None
    finally:
        os.close(fd)
    if len(data) > cap:
        raise SpecError(f"the spec file grew over the limit of {cap} bytes while being read", src)
    return data


def decode_spec(data: bytes, source: str | None = None) -> str:
    """UTF-8 text with universal newlines; other encodings are located errors."""
    for bom, name in _BOMS:
        if data.startswith(bom):
            raise SpecError([SpecIssue("", f"the file is {name} (it starts with a {name} byte-order mark); save it as UTF-8", 1, 1)], source)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        start = exc.start
        line_start = data.rfind(b"\n", 0, start) + 1
        col = len(data[line_start:start].decode("utf-8", "replace")) + 1
        raise SpecError([SpecIssue("", f"byte 0x{data[start]:02x} is not valid UTF-8 ({exc.reason}); save the file as UTF-8",
                                   data.count(b"\n", 0, start) + 1, col)], source) from None
    return text.replace("\r\n", "\n").replace("\r", "\n")


def load_spec(path: str | FsPath, *, limits: SpecLimits = DEFAULT_LIMITS, max_bytes: int | None = None) -> Spec:
    """Read and validate a spec file.

    Parameters
    ----------
    path : str or Path
        The YAML file: a regular file of at most ``max_bytes`` bytes (default:
        ``$CFABS_MAX_SPEC_BYTES`` or ``limits.max_spec_bytes``, 16 MiB).
    limits : SpecLimits
        Size caps checked before anything is allocated.
    max_bytes : int, optional
        Cap on the file size, overriding the environment variable.

    Returns
    -------
    Spec

    Raises
    ------
    SpecError
        Listing every problem found, each with path, line and column.
    """
    p = FsPath(path)
    data = read_spec_bytes(p, _max_bytes(limits, max_bytes, str(p)))
    return parse_spec(decode_spec(data, str(p)), source=p, limits=limits)


def _guarded(src: str | None, fn: Callable[[], T]) -> T:
    """``fn()``, with the failures that hostile input can provoke turned into a :class:`SpecError`."""
    try:
        return fn()
    except SpecError:
        raise
    except RecursionError:
        raise SpecError("the spec is nested too deeply to be read", src) from None
    except MemoryError:
        raise SpecError("the spec needs more memory than is available; it is too large", src) from None
    except (ValueError, TypeError, ArithmeticError, IndexError, KeyError, UnicodeError, OSError) as exc:
        raise SpecError(f"the spec cannot be read: {type(exc).__name__}: {exc}", src) from None


def parse_spec(text: str | bytes, source: str | FsPath | None = None, *, limits: SpecLimits = DEFAULT_LIMITS) -> Spec:
    """Validate spec text; ``source`` names the file in messages and anchors ``{file: ...}``."""
    src = str(source) if source is not None else None
    if isinstance(text, bytes):
        text = decode_spec(text, src)
    return _guarded(src, lambda: _parse(text, FsPath(source) if source is not None else None, limits))


def _issue_factory(smap: SourceMap) -> Issue:
    def issue(path: Path, message: str) -> SpecIssue:
        line, col = smap.locate(path)
        return SpecIssue(format_path(path), message, line, col, smap.subject(path))

    return issue


def _parse(text: str, source: FsPath | None, limits: SpecLimits) -> Spec:
    src = str(source) if source is not None else None
    data, smap = load_yaml(text, src, max_nodes=limits.max_yaml_nodes, max_depth=limits.max_yaml_depth)
    if not isinstance(data, dict):
        raise SpecError([SpecIssue("", f"expected a mapping of keys (version, name, M, ...), found {describe(data)}", 1, 1)], src)
    issue = _issue_factory(smap)
    try:
        model = SpecModel.model_validate(data)
    except ValidationError as exc:
        issues = pydantic_issues(exc, data, smap)
        raise SpecError(issues + _issues_of_valid_subsystems(data, issue, issues), src) from None
    caps = model_cap_issues(model, limits, issue)
    if caps:
        raise SpecError(caps, src)
    subs, origin, issues = _expand(model, issue)
    for k, s in enumerate(model.subsystems):
        issues += grid_issues(k, s, s.sets.internal, model.M, limits, issue)
    if issues:
        raise SpecError(issues, src)  # later rules need consistent shapes
    x0, issues = _initial_state(model, subs, issue)
    net = model.network
    if net is not None and isinstance(net.mu, list) and len(net.mu) != len(subs):
        issues.append(issue(("network", "mu"), f"expected a scalar or {len(subs)} weights (one per subsystem after count "
                                               f"expansion), found {len(net.mu)}"))
    if model.coupling is None:
        G, g_issues = _no_coupling(subs, issue)
    else:
        G, g_issues = build_coupling(model.coupling.G, subs, source, issue, limits)
    issues += g_issues
    if G is not None:
        issues += _coupling_issues(G, subs, origin, model.M, limits, issue)
    if issues:
        raise SpecError(issues, src)
    assert G is not None
    return Spec(model=model, subsystems=subs, origin=origin, G=G, initial_state=x0, source=source,
                text_hash=hashlib.sha256(text.encode()).hexdigest(), source_map=smap)


def _expand(model: SpecModel, issue: Issue) -> tuple[list[Subsystem], list[int], list[SpecIssue]]:
    """Subsystems with ``count:`` replicated, their origins, and the cross-field issues of each entry."""
    issues: list[SpecIssue] = []
    names: dict[str, int] = {}
    subs: list[Subsystem] = []
    origin: list[int] = []
    for k, s in enumerate(model.subsystems):
        issues += subsystem_issues(k, s, model.M, issue)
        expanded = [s.name] if s.count == 1 else [f"{s.name}_{j + 1}" for j in range(s.count)]
        for nm in expanded:
            if nm in names:
                issues.append(issue(("subsystems", k, "name"), f"subsystem name {nm!r} is already used by subsystems[{names[nm]}]"))
            names[nm] = k
        full = _filled(s)
        for nm in expanded:
            subs.append(full if s.count == 1 else full.model_copy(update={"name": nm, "count": 1}))
            origin.append(k)
    return subs, origin, issues


def _filled(s: Subsystem) -> Subsystem:
    """``s`` with its optional parts explicit: D (n x 0), c (0) and, without internal inputs, X11, X12, X22 (0)."""
    n = s.n
    upd: dict[str, Any] = {}
    if s.D is None:
        upd["D"] = np.zeros((n, 0))
    if s.c is None:
        upd["c"] = np.zeros(n)
    cert = s.certificate
    if cert is not None and s.p == 0 and (cert.X11 is None or cert.X12 is None or cert.X22 is None):
        upd["certificate"] = cert.model_copy(update={
            "X11": np.zeros((0, 0)) if cert.X11 is None else cert.X11,
            "X12": np.zeros((0, n)) if cert.X12 is None else cert.X12,
            "X22": np.zeros((n, n)) if cert.X22 is None else cert.X22})
    return s.model_copy(update=upd) if upd else s


def _no_coupling(subs: list[Subsystem], issue: Issue) -> tuple[FloatArray | None, list[SpecIssue]]:
    """Without ``coupling:`` G is the empty (0 x sum n_i) matrix; that needs p_i = 0 (no D) everywhere."""
    coupled = [s.name for s in subs if s.p]
    if coupled:
        return None, [issue(("coupling",), f"required key is missing: coupling (w = G x) is needed because subsystem "
                                           f"{coupled[0]!r} has internal inputs (D); omit D for an uncoupled subsystem")]
    return np.zeros((0, sum(s.n for s in subs))), []


def _initial_state(model: SpecModel, subs: list[Subsystem], issue: Issue) -> tuple[FloatArray, list[SpecIssue]]:
    """The initial state of length sum n_i; it must be finite and lie in prod_i X_i."""
    n_tot = sum(s.n for s in subs)
    x0 = model.initial_state
    path: Path = ("initial_state",)
    if isinstance(x0, list):
        if len(x0) != n_tot:
            return np.zeros(n_tot), [issue(path, f"expected a scalar or {n_tot} values (sum of n_i), found {len(x0)}")]
        x = np.asarray(x0, dtype=float)
    else:
        x = np.full(n_tot, float(x0))
    if not np.all(np.isfinite(x)):
        return x, [issue(path, "initial state must be finite")]
    off = 0
    for s in subs:
        a, box = x[off:off + s.n], s.sets.state
        off += s.n
        if np.any((a < box[:, 0]) | (a > box[:, 1])):
            return x, [issue(path, f"initial state {a.tolist()} of {s.name!r} lies outside its state set {box.tolist()}; "
                                   "the guarantee needs a ∈ X: choose an initial state inside prod_i X_i")]
    return x, []


def _coupling_issues(G: FloatArray, subs: list[Subsystem], origin: list[int], M: int | str, limits: SpecLimits,
                     issue: Issue) -> list[SpecIssue]:
    """Shape and entries of G, the internal-grid caps for undeclared W_i, and well-posedness of declared W_i."""
    n_tot, p_tot = sum(s.n for s in subs), sum(s.p for s in subs)
    if G.shape != (p_tot, n_tot):
        return [issue(("coupling", "G"), f"G must be (sum p_i) x (sum n_i) = {p_tot}x{n_tot}, found {G.shape[0]}x{G.shape[1]}")]
    if not all_finite(G):
        return [issue(("coupling", "G"), "G must have finite entries")]
    out: list[SpecIssue] = []
    if M == 1:
        img = interval_image(G, np.concatenate([s.sets.state for s in subs], axis=0))
        off, seen = 0, set()
        for i, s in enumerate(subs):
            rows, off = img[off:off + s.p], off + s.p
            if s.sets.internal is None and origin[i] not in seen:
                seen.add(origin[i])
                out += grid_issues(origin[i], s, rows, M, limits, issue)
    return out + well_posedness_issues(G, subs, origin, issue)


def _issues_of_valid_subsystems(data: dict[Any, Any], issue: Issue, found: list[SpecIssue]) -> list[SpecIssue]:
    """Cross-field problems of the subsystems that *do* pass the model, when another part of the file does not.

    So that a file with an unknown key elsewhere still reports, say, a non-square A at the same time.
    """
    raw_M: Any = data.get("M")
    ok_M = (isinstance(raw_M, int) and not isinstance(raw_M, bool) and raw_M >= 1) or raw_M == "auto"
    M: int | str = raw_M if ok_M else 1
    seen = {(i.path, i.message) for i in found}
    out: list[SpecIssue] = []
    entries = data.get("subsystems")
    for k, entry in enumerate(entries if isinstance(entries, list) else []):
        try:
            sub = Subsystem.model_validate(entry)
        except ValidationError:
            continue  # its own problems are already in `found`
        for i in subsystem_issues(k, sub, M, issue):
            if (i.path, i.message) not in seen and not (i.path == "M" and not isinstance(raw_M, int)):
                out.append(i)
    return out
