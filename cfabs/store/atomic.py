"""Write output directories atomically (``cfabs abstract``, ``cfabs synthesize``).

The directory is filled in a hidden temporary sibling ``.NAME.tmp-PID-XXXXXXXX`` and
renamed into place at the end; an error, Ctrl-C or a handled signal removes it, so no
partial output is ever visible under the final name. A sibling left by a killed run
(its PID no longer exists) is reported and removed by the next run that writes NAME.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import sys
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from ..errors import UsageError

T = TypeVar("T")
_SIBLING = re.compile(r"^\.(?P<name>.+)\.(?:tmp|old)-(?:(?P<pid>\d+)-)?[0-9a-f]{8}$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_siblings(out: Path) -> list[Path]:
    """Remove ``.NAME.tmp-PID-*`` / ``.NAME.old-PID-*`` siblings of ``out`` whose process is gone; one stderr line each.

    Siblings of a live process (a concurrent run) are left alone; siblings without a PID (older
    cfabs) are reported but kept, since their owner cannot be told.
    """
    removed: list[Path] = []
    parent = out.parent
    if not parent.is_dir():
        return removed
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _SIBLING.match(p.name)
        if m is None or m["name"] != out.name:
            continue
        if m["pid"] is None:
            print(f"warning: {p} looks like the leftover of an interrupted cfabs run; remove it by hand if no run "
                  "is writing it", file=sys.stderr)
            continue
        if int(m["pid"]) == os.getpid() or _alive(int(m["pid"])):
            continue
        size = sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else 0
        print(f"removing {p}: left by an interrupted cfabs run (process {m['pid']} is gone; {size} bytes)",
              file=sys.stderr)
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def check_writable(out: str | Path, option: str = "--out") -> None:
    """Refuse, before any heavy work, an ``out`` that cannot be created: an existing non-directory, or a
    parent that is not a writable directory (read-only file system, permissions).

    Raises
    ------
    UsageError
        With one line naming ``option`` (exit 2).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{option} {out} is an existing file, not a directory; choose another path")
    anc = out.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise UsageError(f"{option} {out}: {anc} is not a directory")
    probe = anc / f".cfabs-probe-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        probe.mkdir()
        probe.rmdir()
    except OSError as exc:
        why = "read-only file system" if exc.errno == errno.EROFS else (exc.strerror or str(exc))
        raise UsageError(f"{option} {out}: cannot write in {anc} ({why})") from None


def write_dir_atomic(out: str | Path, fill: Callable[[Path], T], *, force: bool = False,
                     error: type[Exception] = FileExistsError) -> T:
    """Create directory ``out`` by ``fill(tmp)`` in a temporary sibling, then rename it into place.

    Parameters
    ----------
    out : path
        The final directory.
    fill : callable(Path) -> T
        Writes everything into the temporary directory; its result is returned.
    force : bool
        Replace an existing ``out`` (the old one is removed only after the rename succeeded).
    error : exception class
        Raised (with a message naming ``--force``) when ``out`` exists and ``force`` is false.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out} is an existing file, not a directory; choose another output path")
    if out.exists() and not force:
        raise error(f"{out} exists; pass --force to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_siblings(out)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp = out.parent / f".{out.name}.tmp-{tag}"
    tmp.mkdir()
    try:
        result = fill(tmp)
        if out.exists():
            if not force:
                raise error(f"{out} appeared while writing; pass --force to replace it")
            old = out.parent / f".{out.name}.old-{tag}"
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return result
