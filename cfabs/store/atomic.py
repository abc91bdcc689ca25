"""Write output directories atomically (``cfabs abstract``, ``cfabs synthesize``).

The directory is filled in a hidden temporary sibling and renamed into place at
the end; an error or Ctrl-C removes the temporary directory, so no partial
output is ever visible under the final name.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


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
    if out.exists() and not force:
        raise error(f"{out} exists; pass --force to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        result = fill(tmp)
        if out.exists():
            if not force:
                raise error(f"{out} appeared while writing; pass --force to replace it")
            old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return result
