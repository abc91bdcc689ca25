"""Where the per-class work of ``cfabs certify --method decomposed`` runs.

``map_chunks(fn, chunks, arg)`` returns ``[fn(c, arg) for c in chunks]``: in this process for
little work, in local worker processes (concurrent.futures) otherwise, or on a dask.distributed
cluster when a scheduler address is given (``--scheduler`` / ``CFABS_SCHEDULER``). The functions
are pure, so every path returns the same values.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

from .errors import MissingDependencyError

T = TypeVar("T")
R = TypeVar("R")

#: environment variable naming a dask.distributed scheduler (e.g. tcp://10.0.0.1:8786)
ENV_SCHEDULER = "CFABS_SCHEDULER"
LOCAL_MIN_ITEMS = 4  # fewer items (batches of classes) than this run in this process


def scheduler_address(given: str | None) -> str | None:
    """The scheduler to use: ``given``, else ``$CFABS_SCHEDULER``, else None (local)."""
    return given or os.environ.get(ENV_SCHEDULER) or None


def split(items: Sequence[T], parts: int) -> list[list[T]]:
    """``items`` in at most ``parts`` contiguous chunks of near-equal size (order kept)."""
    parts = max(1, min(parts, len(items)))
    k, r = divmod(len(items), parts)
    out, start = [], 0
    for j in range(parts):
        end = start + k + (1 if j < r else 0)
        out.append(list(items[start:end]))
        start = end
    return [c for c in out if c]


def map_chunks(fn: Callable[[list[T], Any], R], items: Sequence[T], arg: Any, *,
               scheduler: str | None = None, workers: int | None = None) -> list[R]:
    """``fn`` over chunks of ``items`` (with the shared ``arg``); results in chunk order."""
    address = scheduler_address(scheduler)
    if address is not None:
        return _dask_map(fn, items, arg, address)
    n = workers or os.cpu_count() or 1
    if n <= 1 or len(items) < LOCAL_MIN_ITEMS:
        return [fn(list(items), arg)]
    chunks = split(items, 4 * n)
    with ProcessPoolExecutor(max_workers=n) as pool:
        return list(pool.map(fn, chunks, [arg] * len(chunks)))


def _dask_map(fn: Callable[[list[T], Any], R], items: Sequence[T], arg: Any, address: str) -> list[R]:
    try:
        from distributed import Client
    except ImportError as exc:
        raise MissingDependencyError(f"--scheduler {address} needs dask.distributed; found: {exc}. Fix: "
                                     "pip install 'cfabs[cluster]'") from exc
    with Client(address, set_as_default=False) as client:  # type: ignore[no-untyped-call]
        n = max(1, len(client.scheduler_info().get("workers", {})))
        chunks = split(items, 4 * n)
        futures = client.map(fn, chunks, [arg] * len(chunks), pure=False)
        return list(client.gather(futures))
