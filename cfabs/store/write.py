"""Writing an abstraction directory (``algo:MC_app``) atomically: files per group, ordered writers, the manifest."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..abstraction.mdp import KernelPlan
from ..distributed import scheduler_address
from ..errors import AbstractionError, InternalError
from ..network.lift import AuxSubsystem, LiftedNetwork, lift
from ..spec import Spec, load_spec
from .atomic import check_writable, write_dir_atomic
from .digest import file_digest
from .formats import DEFAULT_CHUNK_BYTES, DEFAULT_FORMAT, DEFAULT_MAX_ENTRIES, MANIFEST
from .manifest import MANIFEST_VERSION, manifest_digest
from .npyio import DIRECT_ALIGN, create_npy, npy_header, plan_arrays, probe_direct, pwrite_all
from .prism import PrismWriter
from .sizing import AbstractionPlan, ProgressFn, SubsystemGroup, check_format, check_plan, plan_abstraction, storage_format
from .workers import NO_SPACE, Job, Task, no_space_error, run_tasks


def init_cells(lifted: LiftedNetwork, members: list[AuxSubsystem]) -> list[int]:
    """Cells holding each member's initial state (all cells when one lies outside its state set)."""
    x0 = lifted.spec.initial_state
    cells = set()
    for a in members:
        xi = x0[lifted.state_offsets[a.index]:lifted.state_offsets[a.index + 1]]
        k = int(a.state_grid.index_of(xi)[0])
        if k < 0:
            return list(range(a.state_grid.size))
        cells.add(k)
    return sorted(cells)


def _prepare_files(d: Path, g: SubsystemGroup, idx: int, fmt: str, direct_io: bool | None = None) -> tuple[dict[str, Any], list[str]]:
    """Create the group's output files; return worker-side file info and the file names.

    A ``dense`` file gets a page-sized header; ``files["io"]`` is ``"direct"`` when ``O_DIRECT``
    works on it (probed by rewriting the header) and ``direct_io`` is not False, else ``"buffered"``
    with the reason in ``files["io_fallback"]``. ``direct_io=True`` refuses to fall back.
    """
    stem = f"{idx:03d}-{g.aux.name}"
    nx, nw, nu, nxp = g.plan.shape
    files: dict[str, Any] = {}
    names: list[str] = []
    if fmt == "lattice":
        if not isinstance(g.plan, KernelPlan):
            raise InternalError(f"storage format lattice chosen for a {type(g.plan).__name__}")
        # numpy's stub types **kwds of savez so that a key could be allow_pickle (a bool)
        np.savez(d / f"{stem}.plan.npz", **plan_arrays(g.plan))  # type: ignore[arg-type]
        names.append(f"{stem}.plan.npz")
        for k, a in enumerate(g.plan.axes):
            if a.x_outer and g.est.implicit:  # implicit: computed from the plan when needed
                continue
            n_rows = nx if a.x_outer else 1
            for kind, width in (("C", a.L), ("S", a.span + 1)):
                name = f"{stem}.{kind}{k}.npy"
                files[f"h{kind}{k}"] = create_npy(d / name, (n_rows, a.nb_u * a.nb_w, width))
                files[f"{kind}{k}"] = str(d / name)
                names.append(name)
    elif fmt == "dense":
        name = f"{stem}.npy"
        files["hP"] = create_npy(d / name, (nx, nw, nu, nxp), header_bytes=DIRECT_ALIGN)
        files["P"] = str(d / name)
        why = "buffered I/O requested" if direct_io is False else probe_direct(d / name, files["hP"])
        if why is not None and direct_io:
            raise AbstractionError(f"direct I/O was required but {why} ({d})")
        files["io"], files["io_fallback"] = ("buffered", why) if why else ("direct", None)
        names.append(name)
    elif fmt == "sparse":
        names += [f"{stem}.indptr.npy", f"{stem}.indices.npy", f"{stem}.data.npy"]
    else:
        files["spool"] = str(d / stem)  # worker processes' chunk texts: <stem>.<task>.part (prism.spool_chunk)
        names += [f"{stem}.tra", f"{stem}.sta", f"{stem}.lab", f"{stem}.storm.tra", f"{stem}.storm.lab"]
    return files, names


class _OrderedWriter:
    """Parent-side writer of sparse chunk payloads, appended in order (prism: :class:`.prism.PrismWriter`)."""

    def __init__(self, d: Path, stem: str, fmt: str, shape: tuple[int, int, int, int], init: list[int],
                 counts: tuple[int, ...]):
        self.d, self.stem, self.fmt, self.shape, self.init, self.shape_counts = d, stem, fmt, shape, init, counts
        nx, nw, nu, nxp = shape
        self.truncation = 0.0
        self.nnz = 0
        self.rows_done = 0
        self.indptr = open(d / f"{stem}.indptr.npy", "wb")
        self.indptr.write(npy_header((nx * nw * nu + 1,), "<i8"))
        self.indptr.write(np.zeros(1, dtype="<i8").tobytes())
        self.indices = open(d / f"{stem}.indices.npy", "wb")
        self.data = open(d / f"{stem}.data.npy", "wb")
        self.indices.write(b"\0" * 128)
        self.data.write(b"\0" * 128)

    def add(self, payload: object) -> None:
        """Append one chunk's CSR pieces ``(counts, cols, vals, dropped)``."""
        if not isinstance(payload, tuple):
            raise InternalError(f"sparse chunk payload is a {type(payload).__name__}, expected CSR pieces")
        counts, cols, vals, dropped = payload
        self.indptr.write((self.nnz + np.cumsum(counts)).astype("<i8").tobytes())
        self.indices.write(cols.astype("<u4").tobytes())
        self.data.write(vals.astype("<f8").tobytes())
        self.nnz += int(counts.sum())
        self.truncation = max(self.truncation, dropped)

    def close(self) -> None:
        for fh, dt in ((self.indices, "<u4"), (self.data, "<f8")):
            npy_head = npy_header((self.nnz,), dt)
            if len(npy_head) != 128:
                raise AbstractionError("internal: unexpected .npy header length")
            fh.seek(0)
            fh.write(npy_head)
            fh.close()
        self.indptr.close()


@dataclass
class BuildResult:
    """What :func:`write_abstraction` did."""

    out: Path
    plan: AbstractionPlan
    manifest: dict[str, Any]
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def write_abstraction(spec: Spec | str | Path, out: str | Path, *, format: str = DEFAULT_FORMAT,
                      workers: int | None = None, max_memory: int | None = None, force: bool = False,
                      cutoff: float | None = None, max_entries: int = DEFAULT_MAX_ENTRIES,
                      chunk_bytes: int = DEFAULT_CHUNK_BYTES, M: int | None = None,
                      progress: ProgressFn | None = None,
                      on_plan: Callable[[AbstractionPlan], None] | None = None,
                      direct_io: bool | None = None, digest: bool = True, scheduler: str | None = None) -> BuildResult:
    """Build every auxiliary subsystem's finite MDP (``algo:MC_app``) into the directory ``out``.

    The directory is built in a temporary sibling and renamed at the end: an
    error or Ctrl-C leaves no (partial) ``out``. Identical subsystems share one
    set of files.

    Parameters
    ----------
    spec : Spec or path
    out : path
        Output directory; refused when it exists unless ``force``.
    format : {"lattice", "dense", "sparse", "prism"}
        Under ``lattice`` a product-noise subsystem whose MDP has more than ``max_entries``
        probabilities is written *implicitly*: its plan and shared lattices only (``implicit`` in the
        manifest), for the implicit lattice DP; ``max_entries`` then limits the numbers written.
    max_entries : int
        Refuse a subsystem whose stored data would hold more numbers.
    workers : int, optional
        Local processes (default: all cores).
    max_memory : int, optional
        Bytes; a run whose peak estimate exceeds it is refused (default: half the RAM).
    cutoff : float, optional
        ``sparse`` and ``prism`` only: entries below it are dropped into the sink (default 0: only zeros).
    progress : callable(done_entries, total_entries), optional
    on_plan : callable(AbstractionPlan), optional
        Called with the plan (sizes, estimates) before any work starts.
    direct_io : bool, optional
        ``dense`` files: None (default) writes with ``O_DIRECT`` where the file system allows it
        and falls back to buffered writes otherwise; False always buffered; True refuses to fall
        back. The manifest records what was done (``io``, ``io_fallback``, per subsystem and overall).
    digest : bool
        Record the digest of every file (default). False (benchmarks only: ``bench/bench_verify.py``)
        writes a version-1 manifest that :func:`load_abstraction` accepts only with ``verify=False``.
    scheduler : str, optional
        A dask.distributed scheduler address (default ``$CFABS_SCHEDULER``): the chunks are computed
        on that cluster and written here in order (bit-identical files; dense files buffered).

    Raises
    ------
    OutputExistsError
        ``out`` exists and ``force`` is false (exit 2).
    AbstractionError
        Memory or size limits exceeded, bad options, a full disk.
    """
    t0 = time.perf_counter()
    spec = spec if isinstance(spec, Spec) else load_spec(spec)
    check_format(format)
    if cutoff is not None and format not in ("sparse", "prism"):
        raise AbstractionError(f"--cutoff applies only to --format sparse or prism, found --format {format}")
    cutoff = 0.0 if cutoff is None else float(cutoff)
    if not (0.0 <= cutoff < 1.0):
        raise AbstractionError(f"--cutoff must be in [0, 1), found {cutoff}")
    out = Path(out)
    lifted = lift(spec, M=M)
    plan = plan_abstraction(lifted, format, workers=workers, max_memory=max_memory, chunk_bytes=chunk_bytes, cutoff=cutoff,
                            max_entries=max_entries)
    if on_plan is not None:
        on_plan(plan)
    check_writable(out, force=force)  # an existing out without force: OutputExistsError (exit 2), as every command
    check_plan(plan, max_entries=max_entries, out=out)

    def fill(tmp: Path) -> dict[str, Any]:
        manifest = _build_into(tmp, plan, format, cutoff, progress, direct_io, digest, scheduler_address(scheduler))
        manifest["seconds"] = time.perf_counter() - t0
        if digest:
            manifest["manifest_digest"] = manifest_digest(manifest)
        else:
            manifest["cfabs_abstraction"] = 1
            manifest.pop("digests", None)
        with open(tmp / MANIFEST, "w") as f:
            json.dump(manifest, f, indent=1, allow_nan=False)  # the reader refuses NaN and Infinity
        return manifest

    check_writable(out)
    try:
        manifest = write_dir_atomic(out, fill, force=force)
    except OSError as exc:
        if exc.errno in NO_SPACE:
            raise no_space_error(exc) from None
        raise
    return BuildResult(out=out, plan=plan, manifest=manifest, seconds=time.perf_counter() - t0)


def _build_into(d: Path, plan: AbstractionPlan, fmt: str, cutoff: float, progress: ProgressFn | None,
                direct_io: bool | None = None, digest: bool = True, scheduler: str | None = None) -> dict[str, Any]:
    """Compute every chunk of every group into directory ``d``; return the manifest."""
    lifted = plan.lifted
    files: list[dict[str, Any]] = []
    names: list[list[str]] = []
    writers: list[_OrderedWriter | PrismWriter | None] = []
    fmts: list[str] = []
    top = fmt
    for gi, g in enumerate(plan.groups):
        fmt = storage_format(g.plan, top)
        fmts.append(fmt)
        f, n = _prepare_files(d, g, gi, fmt, direct_io)
        files.append(f)
        names.append(n)
        stem = f"{gi:03d}-{g.aux.name}"
        if fmt == "prism":
            writers.append(PrismWriter(d, stem, g.plan.shape, init_cells(lifted, g.members),
                                       tuple(int(c) for c in g.aux.state_grid.counts), grid=g.aux.state_grid))
        elif fmt == "sparse":
            writers.append(_OrderedWriter(d, stem, fmt, g.plan.shape, init_cells(lifted, g.members),
                                          tuple(int(c) for c in g.aux.state_grid.counts)))
        else:
            writers.append(None)
    tasks = _tasks(plan, fmts)
    total = sum(g.est.entries for g in plan.groups if not g.est.implicit)  # implicit groups: no probability computed
    done = 0
    fmt = top
    job = Job(format=fmt, plans=tuple(g.plan for g in plan.groups), files=tuple(files), cutoff=cutoff,
               formats=tuple(fmts), digest=digest)

    segments: dict[str, list[tuple[int, int, str]]] = {}  # dense file -> digest segments hashed by the workers
    end_fds: dict[int, int] = {}  # buffered descriptors for the unaligned ends of directly written chunks

    def on_result(task: Task, entries: int, payload: object) -> None:
        nonlocal done
        w = writers[task.group]
        if w is not None:
            w.add(payload)
        elif payload is not None:  # dense: (fallback reason or None, [(offset, bytes)], digest segment)
            if not isinstance(payload, tuple):
                raise InternalError(f"dense chunk payload is a {type(payload).__name__}, expected a tuple")
            why, ends, seg = payload
            if seg is not None:
                segments.setdefault(files[task.group]["P"], []).append(seg)
            if why and not files[task.group]["io_fallback"]:
                files[task.group]["io"], files[task.group]["io_fallback"] = "buffered", why
            if ends and task.group not in end_fds:
                end_fds[task.group] = os.open(files[task.group]["P"], os.O_WRONLY)
            for off, data in ends:
                pwrite_all(end_fds[task.group], np.frombuffer(data, dtype=np.uint8), off)
        done += 0 if plan.groups[task.group].est.implicit else entries
        if progress is not None:
            progress(done, total)

    if progress is not None:
        progress(0, total)
    try:
        run_tasks(job, tasks, plan.workers, on_result, scheduler=scheduler)
    finally:
        for fd in end_fds.values():
            os.close(fd)
    for w in writers:
        if w is not None:
            w.close()
        if isinstance(w, PrismWriter):  # chunk digests hashed by the workers
            for path, segs in w.segments.items():
                segments.setdefault(path, []).extend(segs)
    cut = fmt in ("sparse", "prism")
    truncations = [w.truncation if w is not None and cut else 0.0 for w in writers]
    manifest = _manifest(d, plan, names, files, fmts, truncations, cutoff if cut else 0.0)
    if digest:
        manifest["digests"] = {n: file_digest(d / n, segments=segments.get(str(d / n), ())) for gn in names for n in gn}
    return manifest


def _manifest(d: Path, plan: AbstractionPlan, names: list[list[str]], files: list[dict[str, Any]], fmts: list[str],
              truncations: list[float], cutoff: float) -> dict[str, Any]:
    """The ``manifest.json`` of a built directory: per subsystem its files, grids, errors and I/O mode."""
    lifted = plan.lifted
    subs = []
    for gi, g in enumerate(plan.groups):
        size = sum((d / n).stat().st_size for n in names[gi])
        trunc = truncations[gi]
        lattice_eb, quad_eb, plan_eb = g.plan.lattice_error_bound, g.plan.quadrature_error_bound, g.plan.error_bound
        for a in g.members:
            subs.append({
                "name": a.name, "index": a.index, "group": g.key, "files": names[gi], "file": names[gi][0],
                "format": fmts[gi], "implicit": bool(g.est.implicit), "shared": len(g.members) > 1, "built_from": g.aux.name,
                "shape": list(g.plan.shape), "entries": g.est.entries, "bytes": size,
                "grid": {"states": a.state_grid.size, "internal_inputs": a.internal_grid.size, "inputs": int(a.inputs.shape[0]),
                         "state_counts": a.state_grid.counts.tolist()},
                "state_grid": {"lo": a.state_grid.lo.tolist(), "widths": a.state_grid.widths.tolist(),
                               "counts": a.state_grid.counts.tolist()},
                "internal_grid": {"starts": a.internal_grid.starts.tolist(), "steps": a.internal_grid.steps.tolist(),
                                  "counts": a.internal_grid.counts.tolist(), "exact": bool(a.internal_grid.exact)},
                "inputs": a.inputs.tolist(), "input_dim": int(a.inputs.shape[1]),
                "noise_cov": a.noise_cov.tolist(),
                "truncation": trunc, "cutoff": cutoff,
                "lattice_error_bound": lattice_eb,
                "quadrature_error_bound": quad_eb,
                "sharing_error_bound": g.sharing.get(a.name, 0.0),
                "error_bound": float(plan_eb + g.sharing.get(a.name, 0.0)),  # SubsystemGroup.error_bound
                "method": g.plan.method,
                "init_states": init_cells(lifted, [a]) if plan.format == "prism" else None,
                "io": files[gi].get("io", "buffered"), "io_fallback": files[gi].get("io_fallback"),
                "disturbances": int(a.n_disturbance),
            })
    spec = lifted.spec
    return {"cfabs_abstraction": MANIFEST_VERSION, "spec": {"name": spec.name, "path": str(spec.source) if spec.source else None,
                                             "sha256": spec.text_hash},
            "M": lifted.M, "format": plan.format, "entries": plan.entries,
            "entries_all_subsystems": sum(len(g.members) * g.est.entries for g in plan.groups),
            "bytes": sum((d / n).stat().st_size for gn in names for n in gn),
            "monolithic": plan.monolithic(), "workers": plan.workers,
            "io": "direct" if subs and all(x["io"] == "direct" for x in subs) else "buffered",
            "io_fallback": next((x["io_fallback"] for x in subs if x["io_fallback"]), None),
            "subsystems": subs}


def _tasks(plan: AbstractionPlan, fmts: list[str]) -> list[Task]:
    """Chunks of every group: several whole x̂ rows, or one row split over ŵ (rows stay in file order)."""
    tasks: list[Task] = []
    for gi, g in enumerate(plan.groups):
        nx, nw = g.plan.shape[:2]
        step, wstep = g.est.chunk_rows, g.est.chunk_w or nw
        if fmts[gi] == "lattice" and (g.est.implicit or not any(a.x_outer for a in g.plan.axes)):
            step = nx
        for xs in range(0, nx, step):
            if wstep >= nw:
                tasks.append(Task(tid=len(tasks), group=gi, xs=xs, xe=min(nx, xs + step)))
                continue
            for ws in range(0, nw, wstep):
                tasks.append(Task(tid=len(tasks), group=gi, xs=xs, xe=xs + 1, ws=ws, we=min(nw, ws + wstep)))
    return tasks
