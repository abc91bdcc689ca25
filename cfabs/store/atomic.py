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

from ..errors import CfabsError, OutputError, OutputExistsError, OutputPathError, UsageError

T = TypeVar("T")
_SIBLING = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|old)-(?:(?P<pid>\d+)-)?[0-9a-f]{8}(?:\.tmp)?$")
#: the temporary files of cfabs before issue 22 (``tempfile.mkstemp``: ``.NAME.XXXXXXXX.tmp``, no PID)
_LEGACY_FILE = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")


#: errnos saying that the path cannot be written at all (exit 2: choose another path), not that a write failed
PATH_ERRNOS = frozenset(getattr(errno, n) for n in ("EROFS", "EACCES", "EPERM", "ENOTDIR", "EISDIR", "ENOENT", "ELOOP",
                                                    "ENAMETOOLONG", "EEXIST", "ENOTEMPTY", "EXDEV") if hasattr(errno, n))
#: errnos of a full disk or quota
NO_SPACE_ERRNOS = frozenset(getattr(errno, n) for n in ("ENOSPC", "EDQUOT", "EFBIG") if hasattr(errno, n))


def why(exc: OSError) -> str:
    """``strerror (ENAME)`` of an OSError, e.g. ``No space left on device (ENOSPC)``."""
    name = errno.errorcode.get(exc.errno or 0)
    text = exc.strerror or str(exc)
    return f"{text} ({name})" if name else text


def output_error(exc: OSError, out: str | Path, *, option: str = "--out", kept: str = "nothing was written") -> CfabsError:
    """The one-line error of an OSError met while writing output ``out``: :class:`OutputPathError` (exit 2) when the
    path cannot be written at all, else :class:`OutputError` (exit 1); ``kept`` says what is on disk now."""
    if isinstance(exc, CfabsError):
        return exc
    option = f"{option} " if option else ""
    if exc.errno in PATH_ERRNOS:
        where = f" ({exc.filename})" if exc.filename and str(exc.filename) != str(out) else ""
        return OutputPathError(f"{option}{out}: cannot write there: {why(exc)}{where}; {kept}; choose another path",
                               out, exc.errno)
    fix = "free space or choose another path" if exc.errno in NO_SPACE_ERRNOS else "check the disk or choose another path"
    return OutputError(f"{option}{out}: writing failed: {why(exc)}; {kept}; {fix}", out, exc.errno)


def fsync_dir(d: Path) -> None:
    """fsync directory ``d`` (so that a rename into it survives a crash); file systems without it are skipped."""
    try:
        fd = os.open(d, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.EBADF, getattr(errno, "ENOTSUP", errno.EINVAL)):
            raise
    finally:
        os.close(fd)


def _dangling(out: Path, option: str) -> None:
    if out.is_symlink() and not out.exists():
        raise OutputPathError(f"{option} {out} is a symlink to {os.readlink(out)}, which does not exist; remove the "
                              "link or choose another path", out, errno.ENOENT)


def write_file_atomic(out: str | Path, data: str | bytes, *, mode: int = 0o644, option: str = "--out",
                      verify: Callable[[Path], object] | None = None) -> Path:
    """Write ``data`` to a temporary sibling ``.NAME.tmp-PID-*.tmp`` of ``out``, fsync it, ``verify(tmp)`` (optional),
    rename it over ``out``. A sibling left by a killed run (SIGKILL) is reported and removed first.

    The rename replaces ``out`` (a symlink there is replaced, not followed) in one step, so ``out`` is the old file
    or the complete new one, never a part; on any failure (or Ctrl-C) the temporary is removed.

    Raises
    ------
    OutputPathError
        ``out`` is a directory or a dangling symlink, or its directory cannot be written (exit 2).
    OutputError
        Writing failed part-way: full disk, an I/O error, the rename (exit 1); ``out`` is unchanged.
    """
    out = Path(out)
    existed = out.exists() or out.is_symlink()
    kept = f"the previous {out} is unchanged" if existed else "nothing was written"
    if out.is_dir():
        raise OutputPathError(f"{option + ' ' if option else ''}{out} is a directory; name the file to write", out, errno.EISDIR)
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_siblings(out)
        tmp = sibling_name(out, suffix=".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600)
    except OSError as exc:
        raise output_error(exc, out, option=option, kept=kept) from None
    try:
        try:
            os.fchmod(fd, mode)
            view = memoryview(raw)
            while view.nbytes:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        if verify is not None:
            verify(tmp)
        os.replace(tmp, out)
        fsync_dir(out.parent)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise output_error(exc, out, option=option, kept=kept) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def sibling_name(out: Path, kind: str = "tmp", suffix: str = "") -> Path:
    """A fresh hidden sibling ``.NAME.<kind>-PID-XXXXXXXX<suffix>`` of ``out`` (``kind`` tmp or old; files get the
    suffix ``.tmp``), which :func:`remove_stale_siblings` recognises once this process is gone."""
    return out.parent / f".{out.name}.{kind}-{os.getpid()}-{uuid.uuid4().hex[:8]}{suffix}"


def _size(p: Path) -> int:
    try:
        if p.is_symlink() or not p.is_dir():
            return p.lstat().st_size
        return sum(f.lstat().st_size for f in p.rglob("*") if f.is_file() and not f.is_symlink())
    except OSError:
        return 0


def _remove(p: Path) -> None:
    """Remove a file, a symlink (not its target) or a directory tree; errors are ignored."""
    try:
        if p.is_symlink() or not p.is_dir():
            p.unlink(missing_ok=True)
        else:
            shutil.rmtree(p, ignore_errors=True)
    except OSError:
        pass


def remove_stale_siblings(out: Path) -> list[Path]:
    """Remove ``.NAME.tmp-PID-*`` / ``.NAME.old-PID-*`` siblings of ``out`` (directories, files or links) whose
    process is gone; one stderr line each.

    A stale ``.NAME.old-PID-*`` while ``out`` is missing is the previous output of a run killed between
    moving it aside and renaming the new one in: it is renamed back to ``out``, never removed.
    Siblings of a live process (a concurrent run) are left alone; siblings without a PID (older cfabs:
    ``.NAME.tmp-XXXXXXXX`` directories, ``.NAME.XXXXXXXX.tmp`` files of ``tempfile.mkstemp``) are reported
    but kept, since their owner cannot be told.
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
        legacy = _LEGACY_FILE.match(p.name) if m is None else None
        if (m is None or m["name"] != out.name) and (legacy is None or legacy["name"] != out.name):
            continue
        if m is None or m["pid"] is None:
            print(f"warning: {p} looks like the leftover of an interrupted cfabs run; remove it by hand if no run "
                  "is writing it", file=sys.stderr)
            continue
        if int(m["pid"]) == os.getpid() or _alive(int(m["pid"])):
            continue
        if m["kind"] == "old" and not (out.exists() or out.is_symlink()):
            # a run killed between moving the old output aside and renaming the new one in: the only copy
            try:
                os.rename(p, out)
            except OSError as exc:
                print(f"warning: {p} holds the previous {out} (a killed cfabs run moved it aside), but it could not "
                      f"be put back ({why(exc)}); rename it by hand", file=sys.stderr)
            else:
                print(f"restored {out} from {p}: a killed cfabs run had moved it aside and not replaced it",
                      file=sys.stderr)
            continue
        print(f"removing {p}: left by an interrupted cfabs run (process {m['pid']} is gone; {_size(p)} bytes)",
              file=sys.stderr)
        _remove(p)
        removed.append(p)
    return removed


def check_writable(out: str | Path, option: str = "--out", *, force: bool | None = None) -> None:
    """Refuse, before any heavy work, an ``out`` that cannot be created: an existing non-directory, a dangling
    symlink, a parent that is not a writable directory (read-only file system, permissions) and, with
    ``force=False``, an existing ``out``.

    Raises
    ------
    UsageError
        With one line naming ``option`` (exit 2); :class:`~cfabs.errors.OutputExistsError` for an existing ``out``.
    """
    out = Path(out)
    _dangling(out, option)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{option} {out} is an existing file, not a directory; choose another path")
    if force is False and out.exists():
        raise _exists(None, f"{option} {out} exists; pass --force to replace it, or choose another path", out)
    _probe_parent(out, option)


def check_writable_file(out: str | Path, option: str = "--out", *, force: bool) -> None:
    """:func:`check_writable` for a file output (a table, a header, a JSON set): refuse a directory, a dangling
    symlink, a parent that cannot be written and, without ``force``, an existing ``out`` — before any work.

    Raises
    ------
    UsageError
        With one line naming ``option`` (exit 2); :class:`~cfabs.errors.OutputExistsError` for an existing ``out``.
    """
    out = Path(out)
    _dangling(out, option)
    if out.is_dir():
        raise UsageError(f"{option} {out} is a directory; name the file to write")
    if not force and (out.exists() or out.is_symlink()):
        raise _exists(None, f"{option} {out} exists; pass --force to replace it, or choose another path", out)
    _probe_parent(out, option)


def _probe_parent(out: Path, option: str) -> None:
    """Refuse an ``out`` whose nearest existing ancestor is not a directory or cannot be written in (probed)."""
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


def _exists(error: type[Exception] | None, message: str, out: Path) -> Exception:
    return OutputExistsError(message, out, errno.EEXIST) if error is None else error(message)


#: flags of Linux renameat2(2)
RENAME_NOREPLACE, RENAME_EXCHANGE = 1, 2
_AT_FDCWD = -100


def _renameat2(src: Path, dst: Path, flags: int) -> bool:
    """``renameat2(src, dst, flags)`` (Linux, glibc ≥ 2.28): True when done, False where the platform, the kernel
    or the file system has no such call; any other failure raises OSError."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    if fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), flags) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, getattr(errno, "ENOTSUP", errno.EINVAL), getattr(errno, "EOPNOTSUPP", 0)):
        return False
    raise OSError(err, os.strerror(err), str(src), None, str(dst))


def _exchange(a: Path, b: Path) -> bool:
    """Swap directories ``a`` and ``b`` in one step (RENAME_EXCHANGE); False where unsupported."""
    return _renameat2(a, b, RENAME_EXCHANGE)


#: outputs that an interrupted or failed replacement could not put back: (output, where its previous content is)
DISPLACED: list[tuple[Path, Path]] = []


def displaced_note() -> str | None:
    """What to say instead of "nothing was left half-written" when a previous output is not where it was."""
    if not DISPLACED:
        return None
    return "; ".join(f"the previous {out} is at {old}: rename it back" for out, old in DISPLACED)


def fsync_tree(d: Path) -> None:
    """fsync every file and directory under ``d`` (and ``d``): what was written is on disk before it is renamed in."""
    for root, _dirs, files in os.walk(d):
        for name in files:
            p = os.path.join(root, name)
            if os.path.islink(p):
                continue
            fd = os.open(p, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(root))


def _target(out: Path) -> Path:
    """Where to write: ``out``, or for a symlink to a directory the directory it names (the link stays)."""
    return Path(os.path.realpath(out)) if out.is_symlink() and out.is_dir() else out


def write_dir_atomic(out: str | Path, fill: Callable[[Path], T], *, force: bool = False,
                     error: type[Exception] | None = None, option: str = "--out") -> T:
    """Create directory ``out`` by ``fill(tmp)`` in a temporary sibling ``.NAME.tmp-PID-*``, fsync it, then put it in
    place in one step.

    With ``force``, an existing ``out`` is exchanged with the new one atomically (Linux ``renameat2``
    ``RENAME_EXCHANGE``) and only then removed: at every moment ``out`` is the old or the complete new
    directory, and a kill leaves at most a hidden sibling that the next run removes. Where the exchange is
    unavailable, the old one is moved aside (``.NAME.old-PID-*``) just before the new one is renamed in and
    moved back if that fails; a kill in between leaves the old one aside, and the next run that writes NAME
    puts it back (:func:`remove_stale_siblings`). ``out`` a symlink to a directory: the directory it names is
    replaced, the link stays.

    Parameters
    ----------
    out : path
        The final directory.
    fill : callable(Path) -> T
        Writes everything into the temporary directory; its result is returned.
    force : bool
        Replace an existing ``out`` (the old one is removed only once the new one is in place).
    error : exception class, optional
        Raised when ``out`` exists and ``force`` is false (default :class:`~cfabs.errors.OutputExistsError`).
    option : str
        The option that named ``out``, for messages.

    Raises
    ------
    OutputExistsError (or ``error``)
        ``out`` exists and ``force`` is false (exit 2).
    OutputPathError
        ``out`` is a file or a dangling symlink, or its directory cannot be written (exit 2).
    OutputError
        Writing failed part-way (full disk, an I/O error, fsync, the final rename; exit 1); the message says what
        was kept.
    """
    out = Path(out)
    _dangling(out, option)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out} is an existing file, not a directory; choose another output path")
    if out.exists() and not force:
        raise _exists(error, f"{option} {out} exists; pass --force to replace it, or choose another path", out)
    kept = f"the previous {out} is unchanged" if out.exists() else "nothing was written"
    dest = _target(out)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_siblings(dest)
        tmp = sibling_name(dest)
        tmp.mkdir()
    except OSError as exc:
        raise output_error(exc, out, option=option, kept=kept) from None
    placed = False
    try:
        result = fill(tmp)
        fsync_tree(tmp)
        if dest.exists():
            if not force:
                raise _exists(error, f"{out} appeared while writing; pass --force to replace it", out)
            _replace_dir(tmp, dest)
        elif not _renameat2(tmp, dest, RENAME_NOREPLACE):
            os.rename(tmp, dest)
        placed = True
        fsync_dir(dest.parent)
    except OSError as exc:
        _remove(tmp)
        if not force and (isinstance(exc, FileExistsError) or exc.errno == errno.ENOTEMPTY):
            raise _exists(error, f"{out} appeared while writing; pass --force to replace it", out) from None
        if placed:
            kept = f"the new {out} is in place, but the rename may not survive a crash"
        raise output_error(exc, out, option=option, kept=displaced_note() or kept) from None
    except BaseException:
        _remove(tmp)
        raise
    return result


def _replace_dir(tmp: Path, dest: Path) -> None:
    """Put the complete ``tmp`` at ``dest`` in place of the old ``dest``, which is removed only afterwards."""
    if _exchange(tmp, dest):  # dest is the new directory now, tmp the old one
        _remove(tmp)
        return
    old = sibling_name(dest, "old")
    os.rename(dest, old)
    try:
        os.rename(tmp, dest)
    except BaseException:
        try:
            os.rename(old, dest)  # put the old one back
        except OSError:
            DISPLACED.append((dest, old))
        raise
    _remove(old)
