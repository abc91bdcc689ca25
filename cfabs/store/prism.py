"""PRISM/Storm explicit export, streamed: transition lines ``s c t p`` formatted by numpy, block by block.

A chunk of ``P[x, w, u, x']`` becomes text without a Python loop per line: every field is
rendered right-aligned into a fixed-width byte matrix whose padding bytes are NUL, and the NULs
are then removed in one pass. Probabilities are printed with 17 significant digits, correctly
rounded (an error-free product), so that every float64 reads back exactly. ``cutoff`` drops entries below
it into the sink, like ``--format sparse``. Worker processes write each chunk's text to its own file
(no pipe); :class:`PrismWriter` appends them in order to the Storm file (``copy_file_range``) and
writes the PRISM files (whose header needs the transition count) at the end.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ..errors import InternalError, UsageError
from .digest import hash_bytes

#: lines formatted at a time inside one chunk (bounds the byte matrix: about 60 bytes a line)
BLOCK_LINES = 1 << 18
#: bytes of one probability: ``d.dddddddddddddddde-ddd``
_PROB_WIDTH = 23
_SPACE, _DOT, _E, _NL = (ord(c) for c in " .e\n")
_MINUS, _PLUS, _ZERO = ord("-"), ord("+"), ord("0")
#: True where longdouble has at least 64 mantissa bits (x86 extended, IEEE quad): exact 17-digit mantissas
_EXTENDED = np.finfo(np.longdouble).nmant >= 63
_POW10 = np.array([np.longdouble(f"1e{k}") for k in range(0, 360)]) if _EXTENDED else np.zeros(0)


def int_width(n: int) -> int:
    """Decimal digits of the largest index ``n`` (at least 1)."""
    return len(str(max(int(n), 0)))


def line_width(n_states: int, n_choices: int) -> int:
    """Most bytes of one transition line: three indices, a probability, three spaces and a newline."""
    d = int_width(n_states)
    return 2 * d + int_width(n_choices) + _PROB_WIDTH + 4


#: the four ASCII digits of 0 .. 9999 as one native uint32 each, gathered by :func:`_digits`
_QUADS = np.frombuffer("".join(f"{k:04d}" for k in range(10000)).encode(), dtype=np.uint32)


def _digits(out: np.ndarray, v: np.ndarray, *, keep_zeros: bool = False) -> None:
    """Write the decimal digits of ``v`` (non-negative ints) right-aligned into ``out`` (n, D) uint8.

    Leading zeros become NUL (removed later) unless ``keep_zeros``; the last digit is always written.
    """
    D = out.shape[1]
    G = -(-D // 4)
    dt = np.uint32 if D <= 9 else np.uint64
    v = v.astype(dt)
    rest = v
    quads = np.empty((v.size, G), dtype=np.uint32)
    for g in range(G - 1, -1, -1):
        q = rest // dt(10000)
        quads[:, g] = _QUADS[rest - q * dt(10000)]
        rest = q
    out[:] = quads.view(np.uint8).reshape(v.size, 4 * G)[:, 4 * G - D:]
    if not keep_zeros:
        for j in range(D - 1):  # digit j is shown when the value has more than D - 1 - j digits
            out[:, j] *= v >= dt(10 ** (D - 1 - j))


def _pow10_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """10^k (k = 0 .. 308) as bh1 + bh2 + bl: bh1 + bh2 = float(10^k) split into halves of 26 bits
    (Dekker), bl the rounded remainder 10^k − float(10^k) (0 for k ≤ 22)."""
    h1, h2, lo = np.empty(309), np.empty(309), np.empty(309)
    for k in range(309):
        B = 10**k
        Bh = float(B)
        m, ex = math.frexp(Bh)
        h1[k] = math.ldexp(math.floor(m * 2**26) / 2**26, ex)
        h2[k] = Bh - h1[k]
        lo[k] = float(B - int(Bh))
    return h1, h2, lo


_P10_H1, _P10_H2, _P10_LO = _pow10_tables()
_SPLIT = 134217729.0  # 2^27 + 1 (Veltkamp)


def _mantissas(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """17-digit integer mantissas ``m`` in [1e16, 1e17) and exponents ``e`` with ``p ≈ m·10^(e-16)``.

    ``m`` is ``p·10^(16-e)`` rounded to the nearest integer: for p ≥ 1e-290 from an error-free
    product (Dekker's two-product of p and float(10^k), plus p times the remainder of 10^k), else
    in extended precision. The decimal ``m/1e16 · 10^e`` is within half a float64 spacing of ``p``
    and so reads back as ``p``.
    """
    e = np.floor(np.log10(p)).astype(np.int64)
    m = _scaled(p, 16 - e)
    for _ in range(2):  # log10 can be off by one next to a power of ten
        hi, lo = m >= np.uint64(10**17), m < np.uint64(10**16)
        if not (hi.any() or lo.any()):
            break
        e[hi] += 1
        e[lo] -= 1
        fix = hi | lo
        m[fix] = _scaled(p[fix], 16 - e[fix])
    return m, e


def _scaled(p: np.ndarray, k: np.ndarray) -> np.ndarray:
    """round(p · 10^k) as uint64 (p · 10^k < 2^63)."""
    out = np.empty(p.size, dtype=np.uint64)
    fast = (p >= 1e-290) & (k <= 308)
    if fast.all():
        idx = None
    else:
        idx = np.flatnonzero(fast)
        slow = ~fast
        out[slow] = np.rint(p[slow].astype(np.longdouble) * _POW10[k[slow]]).astype(np.uint64)
        p, k = p[idx], k[idx]
    b1, b2, bl = _P10_H1[k], _P10_H2[k], _P10_LO[k]
    x = p * (b1 + b2)
    c = _SPLIT * p
    a1 = c - (c - p)
    a2 = p - a1
    tail = (((a1 * b1 - x) + a1 * b2 + a2 * b1) + a2 * b2) + p * bl  # x + tail = p · 10^k to ~1e-15
    r = np.rint(x)
    m = r.astype(np.uint64) + np.rint((x - r) + tail).astype(np.int64).astype(np.uint64)
    if idx is None:
        return m
    out[idx] = m
    return out


def format_probabilities(out: np.ndarray, p: np.ndarray) -> None:
    """Write ``p`` (positive float64, at most 1) as ``d.dddddddddddddddde±dd[d]`` into ``out`` (n, 23) uint8."""
    if not _EXTENDED:  # no extended precision here: Python's shortest round-trip repr, one value at a time
        out[:] = 0
        for i, v in enumerate(p.tolist()):
            s = repr(float(v)).encode()
            out[i, _PROB_WIDTH - len(s):] = np.frombuffer(s, dtype=np.uint8)
        return
    m, e = _mantissas(p)
    lead = m // np.uint64(10**16)
    r = m - lead * np.uint64(10**16)
    hi = (r // np.uint64(10**8)).astype(np.uint32)
    lo = (r - hi.astype(np.uint64) * np.uint64(10**8)).astype(np.uint32)
    out[:, 0] = lead.astype(np.uint8) + _ZERO
    out[:, 1] = _DOT
    _digits(out[:, 2:10], hi, keep_zeros=True)
    _digits(out[:, 10:18], lo, keep_zeros=True)
    out[:, 18] = _E
    out[:, 19] = np.where(e < 0, _MINUS, _PLUS)
    a = np.abs(e)
    _digits(out[:, 20:23], a)
    out[:, 21] = np.where(a < 10, _ZERO, out[:, 21])  # two exponent digits at least (e-05)


def _field_table(values: list[np.ndarray], widths: list[int]) -> np.ndarray:
    """Rows ``"a b ... "`` (each field right-aligned and followed by a space), NUL-padded on the left to a
    multiple of 8 bytes so that rows can be gathered as uint64 words; shape (n, W) uint8."""
    need = sum(w + 1 for w in widths)
    W = -(-need // 8) * 8
    out = np.zeros((values[0].size, W), dtype=np.uint8)
    c = W - need
    for v, w in zip(values, widths):
        _digits(out[:, c:c + w], v)
        out[:, c + w] = _SPACE
        c += w + 1
    return out


def _assemble(head: np.ndarray, hi: np.ndarray, mid: np.ndarray, mi: np.ndarray, p: np.ndarray) -> bytes:
    """Lines ``head[hi] mid[mi] p``: two gathered field tables (:func:`_field_table`), the probability, a newline."""
    HW, MW = head.shape[1], mid.shape[1]
    h64, m64 = head.view(np.uint64), mid.view(np.uint64)
    W = HW + MW + _PROB_WIDTH + 1
    parts = []
    for a in range(0, p.size, BLOCK_LINES):
        b = min(p.size, a + BLOCK_LINES)
        mat = np.empty((b - a, W), dtype=np.uint8)
        w64 = mat.view(np.uint64)  # W is a multiple of 8: HW, MW are, and a probability with its newline is 24
        w64[:, :HW // 8] = h64[hi[a:b]]
        w64[:, HW // 8:(HW + MW) // 8] = m64[mi[a:b]]
        format_probabilities(mat[:, HW + MW:W - 1], p[a:b])
        mat[:, -1] = _NL
        flat = mat.reshape(-1)
        parts.append(flat[flat != 0].tobytes())
    return b"".join(parts)


def transition_lines(src: np.ndarray, choice: np.ndarray, dst: np.ndarray, p: np.ndarray,
                     widths: tuple[int, int, int]) -> bytes:
    """The lines ``src choice dst p`` (PRISM ``.tra`` and Storm explicit bodies) of equally long arrays."""
    ids = np.arange(p.size)
    return _assemble(_field_table([src, choice], list(widths[:2])), ids, _field_table([dst], [widths[2]]), ids, p)


def chunk_text(P: np.ndarray, xs: int, nw: int, nu: int, ws: int = 0, cutoff: float = 0.0,
               digest: bool = False) -> tuple[bytes, int, float, str | None]:
    """Transition lines of the rows ``P`` (r, n_w', n_u, n_x + 1) of x̂ ``xs ...``, internal inputs ``ws ...``.

    Returns ``(text, lines, dropped, hexdigest)``: entries below ``cutoff`` (> 0) are moved into the
    sink (last column), ``dropped`` is the largest mass moved from one row; with ``digest`` the text's
    hash (store.digest), computed here so that the parent need not read the files back. ``P`` is overwritten.
    The ``"s c "`` prefix of each row and the ``"t "`` of each column are formatted once and gathered.
    """
    r, nwc, _, nxp = P.shape
    nx = nxp - 1
    flat = P.reshape(r * nwc * nu, nxp)
    dropped_max = 0.0
    if cutoff > 0:
        body = flat[:, :nx]
        small = body < cutoff
        dropped = np.einsum("ij,ij->i", body, small)
        body[small] = 0.0
        flat[:, nx] += dropped
        dropped_max = float(dropped.max(initial=0.0))
    rows, cols = np.nonzero(flat > 0)
    vals = flat[rows, cols]
    per = nwc * nu
    ids = np.arange(flat.shape[0])
    head = _field_table([xs + ids // per, ws * nu + ids % per], [int_width(nx), int_width(nw * nu)])
    text = _assemble(head, rows, _field_table([np.arange(nxp)], [int_width(nx)]), cols, vals)
    return text, int(rows.size), dropped_max, hash_bytes(text) if digest else None


def spool_chunk(text: bytes, path: str) -> tuple[str, int]:
    """Write a worker's chunk text to its own file ``path`` (the parent copies it in order): ``(path, bytes)``."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        _write_all(fd, text)
    finally:
        os.close(fd)
    return path, len(text)


def _write_all(fd: int, data: bytes) -> None:
    mv = memoryview(data)
    while mv.nbytes:
        mv = mv[os.write(fd, mv):]


def _copy_range(src: str | Path, offset: int, n: int, fd: int) -> None:
    """Append ``n`` bytes of ``src`` from ``offset`` to ``fd`` (``copy_file_range``: in the kernel, where the OS has it)."""
    with open(src, "rb") as f:
        s = f.fileno()
        done = 0
        if hasattr(os, "copy_file_range"):
            try:
                while done < n:
                    k = os.copy_file_range(s, fd, n - done, offset + done)
                    if k <= 0:
                        break
                    done += k
            except OSError:  # not on this file system: copy through user space below
                pass
        os.lseek(s, offset + done, os.SEEK_SET)
        while done < n:
            chunk = os.read(s, min(n - done, 2**22))
            if not chunk:
                raise InternalError(f"{src} ended {n - done} bytes early while copying")
            _write_all(fd, chunk)
            done += len(chunk)


class PrismWriter:
    """Appends chunk texts in order to ``<stem>.storm.tra``; :meth:`close` writes ``.tra``, ``.sta``, ``.lab``.

    ``segments`` maps each transition file to the digest segments of its chunks (store.digest). With ``grid``
    (the subsystem's :class:`~cfabs.network.grid.BoxGrid`) the ``.sta`` lists every cell's representative point
    and names the sink ``outside`` (:func:`states_text`); without it, the cell index tuples and ``(-1)``.
    """

    def __init__(self, d: Path, stem: str, shape: tuple[int, int, int, int], init: list[int], counts: tuple[int, ...],
                 grid: Any = None):
        self.d, self.stem, self.shape, self.init, self.counts = d, stem, shape, init, counts
        self.grid = grid
        self.nnz = 0
        self.truncation = 0.0
        self.fd = os.open(d / f"{stem}.storm.tra", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        _write_all(self.fd, b"mdp\n")
        self.pos = 4
        self._chunks: list[tuple[int, int, str]] = []  # (offset in .storm.tra, bytes, hexdigest)
        self.segments: dict[str, list[tuple[int, int, str]]] = {}

    def add(self, payload: object) -> None:
        """Append one chunk's ``(text or (spool file, bytes), lines, dropped, hexdigest)`` (:func:`chunk_text`)."""
        if not (isinstance(payload, tuple) and len(payload) == 4 and isinstance(payload[0], (bytes, tuple))):
            raise InternalError(f"prism chunk payload is a {type(payload).__name__}, expected (text, lines, dropped, digest)")
        text, lines, dropped, h = payload
        if isinstance(text, bytes):
            _write_all(self.fd, text)
            n = len(text)
        else:  # a worker's spool file, copied and removed
            path, n = text
            _copy_range(path, 0, n, self.fd)
            os.unlink(path)
        if h is not None and n:
            self._chunks.append((self.pos, n, h))
        self.pos += n
        self.nnz += int(lines)
        self.truncation = max(self.truncation, float(dropped))

    def close(self) -> None:
        nx, nw, nu, _ = self.shape
        _write_all(self.fd, f"{nx} 0 {nx} 1\n".encode())
        os.close(self.fd)
        head = f"{nx + 1} {nx * nw * nu + 1} {self.nnz + 1}\n".encode()
        storm = self.d / f"{self.stem}.storm.tra"
        fd = os.open(self.d / f"{self.stem}.tra", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            _write_all(fd, head)
            _copy_range(storm, 4, storm.stat().st_size - 4, fd)
        finally:
            os.close(fd)
        self.segments = {str(storm): list(self._chunks),
                         str(self.d / f"{self.stem}.tra"): [(o - 4 + len(head), n, h) for o, n, h in self._chunks]}
        self._write_states()
        self._write_labels()

    def _write_states(self) -> None:
        if self.grid is not None:
            (self.d / f"{self.stem}.sta").write_bytes(states_text(self.grid.centres()))
            return
        nx, counts = self.shape[0], self.counts
        names = ",".join(f"x{k}" for k in range(len(counts))) if len(counts) > 1 else "x"
        idx = np.array(np.unravel_index(np.arange(nx), counts)).T
        with open(self.d / f"{self.stem}.sta", "wb") as f:
            f.write(f"({names})\n".encode())
            # "s:(i,j,...)" for every state, built like the transition lines
            k = len(counts)
            w = [int_width(nx)] + [int_width(c) for c in counts]
            for a in range(0, nx, BLOCK_LINES):
                b = min(nx, a + BLOCK_LINES)
                mat = np.zeros((b - a, sum(w) + k + 3), dtype=np.uint8)
                _digits(mat[:, :w[0]], np.arange(a, b))
                mat[:, w[0]], mat[:, w[0] + 1] = ord(":"), ord("(")
                c = w[0] + 2
                for j in range(k):
                    _digits(mat[:, c:c + w[j + 1]], idx[a:b, j])
                    mat[:, c + w[j + 1]] = ord(",") if j < k - 1 else ord(")")
                    c += w[j + 1] + 1
                mat[:, -1] = _NL
                flat = mat.reshape(-1)
                f.write(flat[flat != 0].tobytes())
            f.write(f"{nx}:({','.join('-1' for _ in counts)})\n".encode())

    def _write_labels(self) -> None:
        nx = self.shape[0]
        init = sorted(set(self.init))
        with open(self.d / f"{self.stem}.lab", "w") as f:
            f.write('0="init" 1="sink"\n')
            f.write("".join(f"{s}: 0\n" for s in init))
            f.write(f"{nx}: 1\n")
        with open(self.d / f"{self.stem}.storm.lab", "w") as f:
            f.write("#DECLARATION\ninit sink\n#END\n")
            f.write("".join(f"{s} init\n" for s in init))
            f.write(f"{nx} sink\n")


# ----------------------------------------------------------------------------- readable states (.sta)


def state_names(dim: int) -> list[str]:
    """The ``.sta`` state variables of an ``dim``-dimensional cell grid: ``x`` (1-D) or ``x0, x1, ...``."""
    return ["x"] if dim == 1 else [f"x{k}" for k in range(dim)]


def states_text(points: np.ndarray) -> bytes:
    """A PRISM ``.sta`` of the cells and the sink: ``(x0,x1,...)``, then ``s:(p0,p1,...)`` per cell and ``n:(outside)``.

    ``p`` is cell ``s``'s representative point x̂ (its centre, ``BoxGrid.centres``) printed with ``repr``, which
    reads back as the same float64; cells are numbered with the last dimension fastest; the sink ``n = n_x``
    stands for every state outside the state set.
    """
    pts = np.asarray(points, dtype=float)
    n = pts.shape[0]
    head = f"({','.join(state_names(pts.shape[1]))})\n"
    body = "".join(f"{s}:({','.join(map(repr, row))})\n" for s, row in enumerate(pts.tolist()))
    return (head + body + f"{n}:(outside)\n").encode()


# ----------------------------------------------------------------------------- the adversarial (max-min) export

#: version of the ``.game.json`` legend
GAME_VERSION = 1

_Seg = bytes | tuple[np.ndarray, np.ndarray] | np.ndarray


def _ints(v: np.ndarray) -> np.ndarray:
    """Decimal digits of ``v`` (non-negative ints) as an (n, D) NUL-padded byte table."""
    v = np.asarray(v, dtype=np.int64)
    out = np.zeros((v.size, int_width(int(v.max(initial=0)))), dtype=np.uint8)
    _digits(out, v)
    return out


def _compose(n: int, segs: list[_Seg]) -> np.ndarray:
    """(n, W) bytes: per row the segments side by side: constant bytes, row ``idx[i]`` of ``table``, or row i of an array."""
    widths = [len(s) if isinstance(s, bytes) else (s[0].shape[1] if isinstance(s, tuple) else s.shape[1]) for s in segs]
    mat = np.empty((n, sum(widths)), dtype=np.uint8)
    c = 0
    for s, w in zip(segs, widths):
        if isinstance(s, bytes):
            mat[:, c:c + w] = np.frombuffer(s, dtype=np.uint8)
        elif isinstance(s, tuple):
            mat[:, c:c + w] = s[0][s[1]]
        else:
            mat[:, c:c + w] = s
        c += w
    return mat


def _strip(mat: np.ndarray) -> bytes:
    flat = mat.reshape(-1)
    return flat[flat != 0].tobytes()


def _with_blank(table: np.ndarray) -> np.ndarray:
    """``table`` with one more row of NULs (index ``len(table)``: the segment is left out on that line)."""
    return np.vstack([table, np.zeros((1, table.shape[1]), dtype=np.uint8)])


class GameSource(Protocol):
    """What :func:`write_game` reads: a subsystem MDP ``P[x, w, u, x']`` (sink last) with its grids (:class:`SubsystemMDP`)."""

    @property
    def shape(self) -> tuple[int, int, int, int]: ...

    @property
    def state_grid(self) -> Any: ...

    @property
    def internal_inputs(self) -> np.ndarray: ...

    @property
    def inputs(self) -> np.ndarray: ...

    def blocks(self, max_bytes: int = ...) -> Iterator[tuple[int, int, np.ndarray]]: ...


def game_state(nx: int, nw: int, nu: int, ix: Any, iw: Any, iu: Any) -> Any:
    """State number of the choice state (x̂_ix, ŵ_iw, ν̂_iu) in the game export: ``n_x + 1 + (ix·n_w + iw)·n_u + iu``."""
    return nx + 1 + (np.asarray(ix) * nw + np.asarray(iw)) * nu + np.asarray(iu)


def _mask(m: Any, nx: int, what: str, name: str) -> np.ndarray | None:
    if m is None:
        return None
    a = np.asarray(m)
    if a.dtype != bool or a.shape != (nx,):
        raise UsageError(f"{what} of subsystem {name!r}: expected {nx} booleans (one per cell), found an array of "
                         f"{a.dtype} {a.shape}; give a boolean mask over the cells (e.g. cfabs.dp.safety.safe_cells)", what)
    return a


def _game_properties(name: str, stem: str, T: int, has_safe: bool, has_target: bool) -> tuple[str, list[dict[str, str]]]:
    """The ``.game.props`` text and its legend entries."""
    k = 2 * T
    where = "the safe cells" if has_safe else "the state set"
    props = [{"name": "exit", "formula": f'Pmin=? [ F<={k} "unsafe" ]',
              "value": f"1 - result = max over ν̂ of min over ŵ of P(x̂_0, ..., x̂_{T} all in {where}): the safety value "
                       f"of cfabs's max-min programme over T = {T} M-steps (cfabs.dp.streamed.safety_dp, value[0])"}]
    if has_target:
        props.append({"name": "reach_avoid", "formula": f'Pmax=? [ !"avoid" U<={k} "target" ]',
                      "value": f"max over ν̂ of min over ŵ of P(reach a target cell within T = {T} M-steps, avoiding "
                               "the avoid cells and the outside): cfabs.dp.streamed.reach_avoid_dp, value[0]"})
    lines = [f"// cfabs: the max-min properties of {stem}.game.drn (subsystem {name!r}); legend in {stem}.game.json.",
             "// Check them with the uncertainty resolved ROBUSTLY (nature against the optimiser): stormpy",
             "//   model_checking(model, prop, uncertainty_resolution_mode=stormpy.UncertaintyResolutionMode.ROBUST),",
             "// the storm binary --uncertainty-resolution robust. One M-step of the subsystem is 2 model steps,",
             f"// so T = {T} M-steps is the step bound {k}. Robust Pmax = max over ν̂ of min over ŵ; robust Pmin = min",
             "// over ν̂ of max over ŵ. (Storm has no bounded G: safety is 1 minus the bounded exit below.)"]
    for p in props:
        lines += [f"// {p['name']}: {p['value']}", f'"{p["name"]}": {p["formula"]};']
    return "\n".join(lines) + "\n", props


def write_game(mdp: GameSource, d: str | Path, stem: str, *, name: str | None = None, horizon: int,
               init: Sequence[int] = (), safe: Any = None, target: Any = None, avoid: Any = None,
               max_bytes: int = 2**24) -> list[str]:
    """Write the adversarial export of one subsystem MDP into directory ``d``: ``stem.game.drn``, ``.game.props``,
    ``.game.json`` and ``stem.sta``.

    The max-min game (controller: ν̂, maximising; neighbours' ŵ: adversarial) as an interval MDP in Storm's DRN
    format. States ``0 .. n_x − 1`` are the cells (controller states), ``n_x`` the sink (outside the state set,
    absorbing), ``n_x + 1 + (ix·n_w + iw)·n_u + iu`` the choice state of (x̂, ŵ, ν̂) (:func:`game_state`). Cell x̂
    has one action per ν̂ (action ``iu``), leading to the n_w choice states (x̂, ·, ν̂) with probability intervals
    [0, 1] (exactly 1 when n_w = 1): nature picks any distribution over ŵ, and since the value is linear in it
    the worst one is a single ŵ. A choice state has one action: ``T(· | x̂, ŵ, ν̂)`` as point intervals [p, p],
    printed with 17 significant digits. Under robust resolution (nature against the optimiser) Storm's bounded
    ``Pmax`` over 2T steps is therefore ``max_ν̂ min_ŵ`` of cfabs's Bellman operator applied T times (the
    properties file says which quantity each property is).

    Labels: ``init`` (``init`` cells), ``cell`` (every controller state), ``sink``, ``unsafe`` (the sink and the
    cells outside ``safe``), ``avoid`` (the sink and the ``avoid`` cells) and, with ``target``, ``target``.

    Parameters
    ----------
    mdp : GameSource
        A subsystem MDP (:class:`cfabs.store.SubsystemMDP`, any stored format but implicit lattices).
    d, stem : path, str
        Directory and file stem.
    name : str, optional
        The subsystem's name (for comments; default ``stem``).
    horizon : int
        T in M-steps for the bounded properties (at least 1).
    init : sequence of int
        Cells labelled ``init``.
    safe, target, avoid : ndarray of bool (n_x,), optional
        Cells of the safety and reach-avoid objectives (default: safety of the whole state set, no reach-avoid).
    max_bytes : int
        Rows of ``P`` read at a time (``mdp.blocks``).

    Returns
    -------
    list of str
        The file names written.

    Raises
    ------
    UsageError
        A horizon below 1 or a mask that is not one boolean per cell.
    """
    d = Path(d)
    name = stem if name is None else name
    nx, nw, nu, nxp = (int(s) for s in mdp.shape)
    T = int(horizon)
    if T < 1:
        raise UsageError(f"the horizon of the game properties must be at least 1, found {horizon}; give T in M-steps",
                         "horizon")
    safe_m, target_m, avoid_m = (_mask(m, nx, w, name) for m, w in ((safe, "safe"), (target, "target"), (avoid, "avoid")))
    flags = np.zeros((nx, 4), dtype=bool)  # init, cell, unsafe, avoid (+ target)
    init_idx = np.array(sorted({int(s) for s in init}), dtype=np.int64)
    if init_idx.size and (init_idx.min() < 0 or init_idx.max() >= nx):
        raise UsageError(f"init cells of subsystem {name!r}: expected indices in [0, {nx}), found {init_idx.tolist()}", "init")
    flags[init_idx, 0] = True
    flags[:, 1] = True
    if safe_m is not None:
        flags[:, 2] = ~safe_m
    if avoid_m is not None:
        flags[:, 3] = avoid_m
    names = ["init", "cell", "unsafe", "avoid"]
    if target_m is not None:
        flags = np.hstack([flags, target_m[:, None]])
        names.append("target")
    combo = flags.astype(np.int64) @ (1 << np.arange(flags.shape[1]))
    labtab = np.zeros((1 << flags.shape[1], 2 + sum(len(n) + 1 for n in names)), dtype=np.uint8)
    for c in range(labtab.shape[0]):
        text = "".join(f" {n}" for b, n in enumerate(names) if c >> b & 1).encode()
        labtab[c, labtab.shape[1] - len(text):] = np.frombuffer(text, dtype=np.uint8)
    n_choice = nx * nw * nu
    branch = b" : [1, 1]\n" if nw == 1 else b" : [0, 1]\n"
    path = d / f"{stem}.game.drn"
    with open(path, "wb") as f:
        f.write((f"// cfabs: the max-min game of subsystem {name!r} as an interval MDP (legend: {stem}.game.json,"
                 f" properties: {stem}.game.props)\n@type: MDP\n@value_type: double-interval\n@parameters\n\n"
                 f"@reward_models\n\n@nr_states\n{nx + 1 + n_choice}\n@nr_choices\n{nx * nu + 1 + n_choice}\n@model\n").encode())
        # controller states: line k is (ix, iu, iw), iw fastest; a state header before (iu, iw) = (0, 0), an action before iw = 0
        heads = _with_blank(_compose(nx, [b"state ", (_ints(np.arange(nx)), np.arange(nx)), (labtab, combo), b"\n"]))
        acts = _with_blank(_compose(nu, [b"\taction ", (_ints(np.arange(nu)), np.arange(nu)), b"\n"]))
        for a in range(0, n_choice, BLOCK_LINES):
            k = np.arange(a, min(n_choice, a + BLOCK_LINES))
            ix, iu, iw = k // (nu * nw), (k // nw) % nu, k % nw
            f.write(_strip(_compose(k.size, [(heads, np.where((iu == 0) & (iw == 0), ix, nx)), (acts, np.where(iw == 0, iu, nu)),
                                             b"\t\t", _ints(game_state(nx, nw, nu, ix, iw, iu)), branch])))
        f.write(f"state {nx} sink unsafe avoid\n\taction 0\n\t\t{nx} : [1, 1]\n".encode())
        cols = _ints(np.arange(nxp))
        for xs, _xe, P in mdp.blocks(max_bytes=max_bytes):
            flat = np.asarray(P, dtype=np.float64).reshape(-1, nxp)
            rows, dst = np.nonzero(flat > 0)
            vals = flat[rows, dst]
            ids = _ints(game_state(nx, nw, nu, xs, 0, 0) + np.arange(flat.shape[0]))
            hs = _with_blank(_compose(flat.shape[0], [b"state ", ids, b"\n\taction 0\n"]))
            first = np.ones(rows.size, dtype=bool)
            first[1:] = rows[1:] != rows[:-1]
            for a in range(0, rows.size, BLOCK_LINES):
                b = min(rows.size, a + BLOCK_LINES)
                pt = np.empty((b - a, _PROB_WIDTH), dtype=np.uint8)
                format_probabilities(pt, vals[a:b])
                f.write(_strip(_compose(b - a, [(hs, np.where(first[a:b], rows[a:b], flat.shape[0])), b"\t\t",
                                                (cols, dst[a:b]), b" : [", pt, b", ", pt, b"]\n"])))
    (d / f"{stem}.sta").write_bytes(states_text(mdp.state_grid.centres()))
    props_text, props = _game_properties(name, stem, T, safe_m is not None, target_m is not None)
    (d / f"{stem}.game.props").write_text(props_text)
    g = mdp.state_grid
    legend = {
        "cfabs_game": GAME_VERSION, "subsystem": name, "model": f"{stem}.game.drn", "properties": f"{stem}.game.props",
        "states_file": f"{stem}.sta",
        "encoding": "interval MDP (Storm DRN, double-interval): cell --action iu (ν̂)--> choice states (x̂, ŵ, ν̂) over all ŵ "
                    "with intervals [0, 1] (nature picks ŵ) --> x' ~ T(· | x̂, ŵ, ν̂); resolve the uncertainty robustly",
        "shape": [nx, nw, nu, nxp], "horizon": T, "steps_per_M_step": 2,
        "states": {"cells": [0, nx - 1], "sink": nx, "choice_first": nx + 1,
                   "choice_state": "n_x + 1 + (ix * n_w + iw) * n_u + iu", "cell_index": "last state dimension fastest"},
        "actions": {"cell": "action iu: the external input ν̂ = inputs[iu]", "choice": "action 0: T(· | x̂, ŵ, ν̂)"},
        "state_grid": {"lo": g.lo.tolist(), "widths": g.widths.tolist(), "counts": g.counts.tolist(),
                       "point": "x̂ = lo + (index + 0.5) * widths, per dimension"},
        "inputs": np.asarray(mdp.inputs, dtype=float).tolist(),
        "internal_inputs": np.asarray(mdp.internal_inputs, dtype=float).tolist(),
        "labels": {"init": init_idx.tolist(), "cell": "every controller state", "sink": [nx],
                   "unsafe": "the sink" + (" and the cells outside the safe set" if safe_m is not None else ""),
                   "avoid": "the sink" + (" and the avoid cells" if avoid_m is not None else ""),
                   **({"target": "the target cells"} if target_m is not None else {})},
        "uncertainty_resolution": "robust", "properties_legend": props,
    }
    (d / f"{stem}.game.json").write_text(json.dumps(legend, indent=1, ensure_ascii=False) + "\n")
    return [f"{stem}.game.drn", f"{stem}.game.props", f"{stem}.game.json", f"{stem}.sta"]


__all__ = ["BLOCK_LINES", "GAME_VERSION", "GameSource", "PrismWriter", "chunk_text", "format_probabilities",
           "game_state", "int_width", "line_width", "spool_chunk", "state_names", "states_text", "transition_lines",
           "write_game"]
