"""Digests of data files: recorded when a file is written, verified before any number derived from it is used.

A file's digest is a list of segments ``[offset, length, hexdigest]`` covering the
file exactly (one segment for small files; one per written chunk for ``dense``
files, hashed by the worker that wrote it), so that verification can read and hash
segments on several threads (``hashlib`` and ``preadv`` release the GIL).
"""

from __future__ import annotations

import hashlib
import mmap
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from ..errors import DataError

#: sha256 is used because, with the CPU's SHA extensions (OpenSSL), it hashed faster than blake2b on the
#: development machine (bench/bench_verify.py prints both rates); readers accept either
DIGEST_ALGORITHM = "sha256"
ALGORITHMS = ("sha256", "blake2b")
#: bytes read per ``preadv`` while verifying
BLOCK = 8 * 2**20


def hash_bytes(data: bytes | memoryview, algorithm: str = DIGEST_ALGORITHM) -> str:
    """Hex digest of ``data``."""
    return hashlib.new(algorithm, data).hexdigest()


#: ranges at least this long are read with ``O_DIRECT`` where the file system allows it (no page-cache copy)
DIRECT_MIN = 4 * BLOCK
_ALIGN = 4096


def _hash_range_direct(path: Path, offset: int, length: int, algorithm: str) -> str | None:
    """Hash ``[offset, offset + length)`` reading page-aligned blocks with ``O_DIRECT``; None where unavailable."""
    flag = getattr(os, "O_DIRECT", None)
    if flag is None:
        return None
    try:
        fd = os.open(path, os.O_RDONLY | flag)
    except OSError:
        return None
    h = hashlib.new(algorithm)
    mm = mmap.mmap(-1, BLOCK)
    mv = memoryview(mm)
    try:
        end = offset + length
        pos = offset // _ALIGN * _ALIGN
        while pos < end:
            try:
                k = os.preadv(fd, [mv], pos)
            except OSError:
                return None
            if k <= 0:
                raise DataError(f"truncated (ends at byte {pos}, the digest covers {end})", str(path))
            lo, hi = max(offset, pos) - pos, min(end, pos + k) - pos
            h.update(mv[lo:hi])
            pos += k
            if k % _ALIGN and pos < end:  # a short read inside the range: the file ends early
                raise DataError(f"truncated (ends at byte {pos}, the digest covers {end})", str(path))
    finally:
        mv.release()
        mm.close()
        os.close(fd)
    return h.hexdigest()


def _hash_range(path: Path, offset: int, length: int, algorithm: str, direct: bool = True) -> str:
    if direct and length >= DIRECT_MIN:
        got = _hash_range_direct(path, offset, length, algorithm)
        if got is not None:
            return got
    h = hashlib.new(algorithm)
    buf = bytearray(min(BLOCK, max(1, length)))
    mv = memoryview(buf)
    fd = os.open(path, os.O_RDONLY)
    try:
        pos, end = offset, offset + length
        while pos < end:
            k = os.preadv(fd, [mv[:min(BLOCK, end - pos)]], pos)
            if k <= 0:
                raise DataError(f"truncated (ends at byte {pos}, the digest covers {end})", str(path))
            h.update(mv[:k])
            pos += k
    finally:
        os.close(fd)
    return h.hexdigest()


def file_digest(path: Path, algorithm: str = DIGEST_ALGORITHM,
                segments: Sequence[tuple[int, int, str]] = ()) -> dict[str, Any]:
    """The digest record of ``path``: ``segments`` computed while writing, the rest of the file hashed now."""
    size = path.stat().st_size
    segs = sorted((int(o), int(n), str(h)) for o, n, h in segments)
    out: list[list[Any]] = []
    pos = 0
    for o, n, h in segs + [(size, 0, "")]:
        if o > pos:
            out.append([pos, o - pos, _hash_range(path, pos, o - pos, algorithm)])
        if n:
            out.append([o, n, h])
        pos = max(pos, o + n)
    if not out:
        out.append([0, 0, hash_bytes(b"", algorithm)])
    return {"algorithm": algorithm, "size": size, "segments": out}


def verify_file(path: Path, record: dict[str, Any], threads: int | None = None, direct: bool = False) -> None:
    """Check ``path`` against its digest record (size, then every segment's hash).

    ``direct`` reads large ranges with ``O_DIRECT`` (for files written with it, which are not in the
    page cache: faster than buffered reads there; a cached file is faster read buffered).

    Raises
    ------
    DataError
        Missing or truncated file, a size or digest mismatch, or a malformed record (the message names the file).
    """
    algorithm = record.get("algorithm")
    if algorithm not in ALGORITHMS:
        raise DataError(f"unknown digest algorithm {algorithm!r} (expected one of {ALGORITHMS})", str(path))
    if not path.is_file():
        raise DataError("missing (the manifest records it); rebuild with `cfabs abstract`", str(path))
    size = path.stat().st_size
    if size != record.get("size"):
        raise DataError(f"{size} bytes, the manifest records {record.get('size')} (truncated or "
                        "modified); rebuild it", str(path))
    segs = record.get("segments") or []
    pos = 0
    for o, n, _ in segs:
        if o != pos:
            raise DataError(f"digest segments do not cover the file (gap or overlap at byte {pos})", str(path))
        pos = o + n
    if pos != size:
        raise DataError(f"digest segments cover {pos} of {size} bytes", str(path))
    nthreads = threads or 8  # more than the cores: O_DIRECT reads stay queued while other threads hash
    with ThreadPoolExecutor(max_workers=max(1, min(nthreads, len(segs)))) as pool:
        got = list(pool.map(lambda s: _hash_range(path, s[0], s[1], algorithm, direct), segs))
    for (o, n, want), have in zip(segs, got):
        if have != want:
            raise DataError(f"{algorithm} mismatch in bytes [{o}, {o + n}) (the file was modified or "
                            "corrupted); rebuild it", str(path))
