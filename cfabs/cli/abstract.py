"""``cfabs abstract SPEC --out DIR [--format F] [--workers N] [--max-memory SIZE] [--chunk-memory SIZE] [--dry-run] [--force] [--scheduler ADDRESS]``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TypedDict

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TaskProgressColumn, TextColumn, TimeRemainingColumn

from ..errors import AbstractionError
from ..network.lift import lift
from ..report.members import describe_members
from ..spec import Spec, load_spec
from ..store.atomic import check_writable
from ..store.formats import DEFAULT_CHUNK_BYTES, DEFAULT_FORMAT, DEFAULT_MAX_ENTRIES, FORMATS, fmt_bytes
from .outcome import Outcome
from .parse import check_count, check_number, parse_size
from .render import fit_table, print_json, stdout_console

if TYPE_CHECKING:
    from rich.console import Console

    from ..store.sizing import AbstractionPlan


class _ProgressState(TypedDict, total=False):
    """The progress bar's task and its start time, set on the first progress report."""

    task: TaskID
    t0: float


def run(
    spec: Annotated[Path, typer.Argument(help="Spec file.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output directory (written atomically).")] = Path("mdps"),
    format: Annotated[str, typer.Option("--format", "-f", help=f"One of {', '.join(FORMATS)}.")] = DEFAULT_FORMAT,
    workers: Annotated[int | None, typer.Option("--workers", "-j", help="Local worker processes (default: all cores).")] = None,
    max_memory: Annotated[str | None, typer.Option("--max-memory", help="Refuse runs whose peak estimate exceeds this, e.g. 8G "
                                                                           "(default: half the RAM).")] = None,
    cutoff: Annotated[float | None, typer.Option("--cutoff", help="sparse and prism only: drop entries below this into the sink.")] = None,
    chunk_memory: Annotated[str | None, typer.Option("--chunk-memory", help="Working memory of one worker per chunk, e.g. 64M "
                                                                             "(default 32M); rows larger than it are split over ŵ.")] = None,
    max_entries: Annotated[float, typer.Option("--max-entries", help="Refuse a subsystem MDP with more probabilities.")] = DEFAULT_MAX_ENTRIES,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print sizes and the memory estimate; build nothing.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output directory.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the plan (and manifest) as JSON.")] = False,
    scheduler: Annotated[str | None, typer.Option("--scheduler", help="dask.distributed scheduler address: compute the "
                                                  "chunks there, write them here (default: $CFABS_SCHEDULER, else local "
                                                  "processes).", show_default=False)] = None,
) -> Outcome | None:
    """Build the finite MDPs of every auxiliary subsystem (Algorithm 1) into one directory.

    --format prism also writes OUT/game/: per subsystem the max-min game (the controller's ν̂ against the
    neighbours' ŵ) as a Storm interval MDP with its properties (docs/store.md).

    Exit 0 on success, 1 when the run is refused (memory, size) or fails (a full
    disk), 2 for an invalid spec or an --out that exists (without --force) or cannot
    be written, 130 when interrupted.
    """
    from ..store.write import write_abstraction

    if format not in FORMATS:
        raise typer.BadParameter(f"expected one of {', '.join(FORMATS)}, found {format!r}", param_hint="--format")
    check_count(workers, "--workers")
    check_number(cutoff, "--cutoff", positive=False, below=1.0)
    check_number(max_entries, "--max-entries")
    mem = parse_size(max_memory) if max_memory is not None else None
    chunk = parse_size(chunk_memory) if chunk_memory is not None else DEFAULT_CHUNK_BYTES
    if chunk < 1:
        raise typer.BadParameter(f"expected a positive size, found {chunk_memory!r}", param_hint="--chunk-memory")
    if not dry_run:
        check_writable(out, force=force)
    console = stdout_console()
    loaded = load_spec(spec)
    if dry_run:
        return _dry_run(loaded, spec, out, format, workers, mem, cutoff, chunk, int(max_entries), json_out, console)
    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), TaskProgressColumn(),
                        MofNCompleteColumn(), TextColumn("{task.fields[rate]}"), TimeRemainingColumn(),
                        console=console, transient=False, disable=json_out)
    state: _ProgressState = {}

    def on_plan(plan: AbstractionPlan) -> None:
        if not json_out:
            render_plan(plan, console)

    def on_progress(done: int, total: int) -> None:
        if total == 0:  # only implicit lattice groups: nothing to compute
            return
        if "task" not in state:
            progress.start()
            state["task"] = progress.add_task("probabilities", total=total, rate="")
            state["t0"] = _now()
        dt = max(_now() - state["t0"], 1e-9)
        progress.update(state["task"], completed=done, rate=f"{done / dt:.3g}/s")

    try:
        result = write_abstraction(loaded, out, format=format, workers=workers, max_memory=mem, force=force, cutoff=cutoff,
                                   max_entries=int(max_entries), chunk_bytes=chunk, progress=on_progress, on_plan=on_plan,
                                   scheduler=scheduler)
    finally:
        progress.stop()
    m = result.manifest
    game_dir = _export_game(out, loaded) if format == "prism" else None
    if json_out:
        print_json({**result.plan.to_dict(), "out": str(out), "manifest": m,
                    **({"game": str(game_dir)} if game_dir is not None else {})})
        return None
    implicit = {s["group"] for s in m["subsystems"] if s.get("implicit")}
    built = sum(g.est.entries for g in result.plan.groups if g.key not in implicit)
    console.print(f"  wrote {out}/ ({fmt_bytes(m['bytes'])}, {built:.4g} probabilities in {result.seconds:.1f} s"
                  + (f", {built / max(result.seconds, 1e-9):.3g}/s" if built else "")
                  + (f"; {len(implicit)} MDP(s) stored implicitly, as lattice plans" if implicit else "") + ")")
    eb = max((s["error_bound"] for s in m["subsystems"]), default=0.0)
    if eb > 0:
        console.print(f"  every probability is within {eb:.3g} of eq. (8.5) (manifest: error_bound)")
    trunc = max((s["truncation"] for s in m["subsystems"]), default=0.0)
    if trunc > 0:
        console.print(f"  [yellow]note:[/yellow] the cutoff moved at most {trunc:.3g} probability per row into the sink")
    if game_dir is not None:
        console.print(f"  wrote {game_dir}/: the max-min game per subsystem (Storm interval MDP, .game.drn) with its "
                      f"properties (.game.props, T = {loaded.horizon}); the .tra/.storm.tra above number actions (ŵ, ν̂) "
                      "jointly, so a plain Pmax there lets the controller choose ŵ")
    return None


def _export_game(out: Path, loaded: Spec) -> Path:
    """The adversarial export of a just-written prism directory into ``out/game`` (:func:`cfabs.store.prism.export_game`)."""
    from ..store.game import export_game

    export_game(out, out / "game", horizon=loaded.horizon)
    return out / "game"


def _dry_run(loaded: Spec, spec: Path, out: Path, format: str, workers: int | None, mem: int | None,
             cutoff: float | None, chunk: int, max_entries: int, json_out: bool, console: Console) -> Outcome | None:
    """Sizes, memory and disk estimates of a run, and whether it would be accepted; nothing is written."""
    from ..store.sizing import check_plan, plan_abstraction

    plan = plan_abstraction(lift(loaded), format, workers=workers, max_memory=mem, cutoff=cutoff or 0.0,
                            chunk_bytes=chunk, max_entries=max_entries)
    if json_out:
        try:
            check_plan(plan, max_entries=max_entries, out=out)
            verdict = "ok"
        except AbstractionError as exc:
            verdict = str(exc)
        print_json({**plan.to_dict(), "verdict": verdict})
        return Outcome.of(verdict == "ok")
    render_plan(plan, console)
    check_plan(plan, max_entries=max_entries, out=out)
    console.print(f"  dry run: nothing written; `cfabs abstract {spec} --out {out}"
                  + (f" --format {format}" if format != DEFAULT_FORMAT else "") + "` would build it")
    return None


def _now() -> float:
    import time

    return time.perf_counter()


def render_plan(plan: AbstractionPlan, console: Console) -> None:
    """Per-subsystem sizes (entries, bytes), the monolithic size (Table 1 columns) and the peak estimate."""
    lifted = plan.lifted
    columns = [("subsystem", "left", 0), ("n_x·n_w·n_u", "right", 2), ("entries", "right", 0), ("dense", "right", 0),
               ("Table 1", "right", 1), (plan.format, "right", 0)]
    rows = []
    for g in plan.groups:
        e = g.est
        names = [a.name for a in g.members]
        label = names[0] if len(names) == 1 else f"{describe_members(names)} ({len(names)})"
        nx, nw, nu, _ = e.shape
        rows.append([label, f"{nx}·{nw}·{nu}", f"{e.entries:.3g}", fmt_bytes(e.dense_bytes), fmt_bytes(e.paper_bytes),
                     fmt_bytes(e.disk_bytes) + (" implicit" if e.implicit else "")])
    fit_table(console, f"{lifted.spec.name}: finite MDPs, M = {lifted.M}, format {plan.format}, {plan.workers} worker(s)",
              columns, rows)
    console.print("  entries and dense include the sink column; Table 1 = 8·n_x²·n_w·n_u bytes (the paper's convention); "
                  "identical subsystems share one row and are built once ((k) counts them)")
    implicit = [g for g in plan.groups if g.est.implicit]
    if implicit:
        names = [describe_members([a.name for a in g.members]) for g in implicit]
        console.print(f"  implicit: {', '.join(names[:5])}{' …' if len(names) > 5 else ''} — more than "
                      f"--max-entries {plan.max_entries:.3g} probabilities, so only the lattice plan (and the lattices "
                      "shared by all states) is written; bound, synthesize and simulate run the implicit lattice DP on it")
    mono = plan.monolithic()
    stored = sum(g.est.entries for g in plan.groups if not g.est.implicit)
    console.print(f"  total: {stored:.4g} probabilities computed"
                  + (f" ({plan.entries - stored:.4g} more stored implicitly)" if implicit else "")
                  + f", {fmt_bytes(plan.disk_bytes)} on disk; "
                  f"monolithic MDP: 10^{mono['entries_log10']:.2f} entries = {_pow_bytes(mono['bytes_log10'])}")
    console.print(f"  peak memory estimate: {fmt_bytes(plan.peak_bytes)} (limit {fmt_bytes(plan.max_memory)}; "
                  "base processes + chunk budgets + buffered results)")
    eb = max((g.error_bound(a) for g in plan.groups for a in g.members), default=0.0)
    corr = [g.aux.name for g in plan.groups if g.plan.method != "product"]
    console.print(f"  per-entry error bound: {eb:.3g} (lattice positions, rounding, quadrature, sharing; recorded per subsystem)"
                  + (f"; correlated noise by quadrature: {', '.join(corr[:5])}" if corr else ""))


def _pow_bytes(log10: float) -> str:
    if log10 < 15:
        return fmt_bytes(10**log10)
    return f"{10 ** (log10 - 9 - math.floor(log10 - 9)):.3g}e{math.floor(log10 - 9)} GB"
