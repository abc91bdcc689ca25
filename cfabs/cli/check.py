"""``cfabs check SPEC... [--json | --format text|github|json] [--junit FILE] [--tol T]``: verify every condition of each spec."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from ..conditions.check import CheckReport, SubsystemCheck, check, unchosen_m
from ..conditions.lmi import DEFAULT_TOL
from ..conditions.lmi import Outcome as LmiOutcome
from ..conditions.pitfalls import grouped
from ..errors import SpecError
from ..network.grid import Quantization
from ..report import ci_report
from ..report.members import describe_members
from ..spec import load_spec
from .outcome import Outcome
from .render import emit, fit_table, fmt_box, fmt_matrix, fmt_num, print_json, stdout_console, styled


def run(
    specs: Annotated[list[Path], typer.Argument(help="Spec files to check.", show_default=False)],
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object per spec (a list for several).")] = False,
    tol: Annotated[float, typer.Option("--tol", min=0.0, help="Relative tolerance of the margins.")] = DEFAULT_TOL,
    quantization: Annotated[str, typer.Option("--quantization", help="radius (tight, default) or diameter (the paper's).")] = "radius",
    fmt: Annotated[str, typer.Option("--format", help="text (tables, default), github (GitHub Actions ::error/::warning "
                                     "annotations) or json (as --json).")] = "text",
    junit: Annotated[Path | None, typer.Option("--junit", help="Also write a JUnit XML report to FILE (atomically).",
                                               show_default=False)] = None,
    exact: Annotated[bool, typer.Option("--exact", help="Also decide every LMI in exact rational arithmetic.")] = False,
) -> Outcome | None:
    """Validate specs and verify every condition of the method.

    Exit 0 when every condition of every spec holds, 1 when some condition
    fails, is missing or is inconclusive, 2 when a spec is invalid.
    """
    if quantization not in ("radius", "diameter"):
        raise typer.BadParameter(f"expected radius or diameter, found {quantization!r}", param_hint="--quantization")
    if fmt not in ("text", "github", "json"):
        raise typer.BadParameter(f"expected text, github or json, found {fmt!r}", param_hint="--format")
    if json_out and fmt not in ("text", "json"):
        raise typer.BadParameter(f"--json prints JSON; it cannot be combined with --format {fmt}", param_hint="--json")
    fmt = "json" if json_out else fmt
    q: Quantization = quantization  # type: ignore[assignment]
    results: list[dict[str, Any]] = []
    ci: list[ci_report.SpecResult] = []
    outcome = Outcome.OK
    console = stdout_console()
    for path in specs:
        try:
            spec = load_spec(path)
            msg = unchosen_m(spec)
            if msg is not None:  # a valid spec whose M is still to be chosen: a missing condition, not an error
                print(f"{path}: {msg}", file=sys.stderr)
                results.append({"spec": str(path), "name": spec.name, "verdict": "fail", "M": "auto", "problems": [msg]})
                ci.append(ci_report.from_unchosen_m(spec, path, msg))
                outcome = _worst(outcome, Outcome.FAILS)
                _emit_github(fmt, ci[-1])
                continue
            report = check(spec, tol=tol, quantization=q, exact=exact)
        except SpecError as exc:
            print(f"error: {exc}", file=sys.stderr)
            results.append({"spec": str(path), "verdict": "invalid",
                            "errors": [{"path": i.path, "line": i.line, "column": i.column, "message": i.message}
                                       for i in exc.issues]})
            ci.append(ci_report.from_spec_error(exc, path))
            outcome = Outcome.INVALID
            _emit_github(fmt, ci[-1])
            continue
        if not report.passed:
            outcome = _worst(outcome, Outcome.FAILS)
        ci.append(ci_report.from_report(report, path))
        if fmt == "json":
            results.append(report.to_dict())
        elif fmt == "github":
            _emit_github(fmt, ci[-1])
        else:
            render(report, console)
    if fmt == "json":
        print_json(results[0] if len(results) == 1 else results)
    if junit is not None:
        ci_report.write_junit(junit, ci)
    return outcome


def _worst(a: Outcome, b: Outcome) -> Outcome:
    order = (Outcome.OK, Outcome.FAILS, Outcome.INVALID)
    return max(a, b, key=order.index)


def _emit_github(fmt: str, result: ci_report.SpecResult) -> None:
    """One plain verdict line per spec, then its workflow commands (GitHub shows those as annotations)."""
    if fmt != "github":
        return
    print(f"{result.file}: {result.verdict}")
    for line in ci_report.github_commands(result):
        print(line)


def render(report: CheckReport, console: Console) -> None:
    """A rich table per spec: local LMIs, constants, network conditions."""
    spec = report.spec
    title = f"{spec.source or spec.name} — {spec.name}, M = {report.lifted.M}, {report.lifted.N} subsystems"
    columns = [("subsystem", "left", 0), ("Ã", "left", 2), ("D̃", "left", 1), ("Σ", "left", 3), ("W̃", "left", 4),
               ("LMI", "left", 0), ("margin", "right", 0), ("α_i", "right", 0), ("κ_i", "right", 0),
               ("ψ_i/q²", "right", 0)]
    if report.exact is not None:
        columns.insert(7, ("exact", "left", 0))
    index = {s.aux.name: i for i, s in enumerate(report.subsystems)}
    rows = []
    near_zero = False  # some margin printed as ≈ 0
    for names, s in _grouped(report):
        a = s.aux
        label = names[0] if len(names) == 1 else f"{describe_members(names)} ({len(names)})"
        status = s.local_lmi.status if s.local_lmi is not None else "missing"
        margin = _margin(s.local_lmi) if s.local_lmi is not None else (s.problem or "no certificate")
        near_zero |= margin == "≈ 0"
        cells = [label, fmt_matrix(a.A), fmt_matrix(a.D), fmt_matrix(a.noise_cov), fmt_box(a.internal_set, 4),
                 styled(status), margin, fmt_num(s.alpha), fmt_num(s.kappa), fmt_num(s.psi_coefficient)]
        if report.exact is not None:
            ex = report.exact_outcome(index[a.name])
            cells.insert(7, "n/a" if ex is None or ex.status == "not_attempted" else
                         ex.status if ex.status == "holds" else f"fails (pivot {ex.pivot})")
        rows.append(cells)
    fit_table(console, title, columns, rows, legend={"LMI": "local LMI (eq. (5.8) / eq. (5.7))", "Σ": "noise covariance",
                                                     "α_i": "V_i ≥ α_i‖x_i − x̂_i‖²",
                                                     "κ_i": "decrease rate of V_i per M steps, 1 − κ̂_i "
                                                            "(κ̂_i: the certificate's LMI factor; eq. (3.2))",
                                                     "ψ_i/q²": "ψ_i per squared quantization error"},
              narrow_hint="`cfabs lift` shows them")
    if near_zero:
        emit(console, "  margin ≈ 0: |margin| < 1e-12, below the tolerance: floating point cannot tell it from 0 (--json "
                      "has the float; `--exact` decides it in rational arithmetic)")
    comp = report.compositional_lmi
    comp_status = comp.status if comp is not None else "missing"
    emit(console, f"  compositional LMI (eq. (4.8)): {styled(comp_status)}"
                  + (f", margin {fmt_num(comp.margin, 4)} (threshold {fmt_num(comp.threshold, 2)})" if comp is not None else
                     " (some certificate is missing)"))
    if report.exact is not None:
        ex = report.exact.network
        emit(console, f"  exact (eq. (4.8)): {ex.label if ex is not None else 'not attempted'}"
                      + (f" — {ex.detail}" if ex is not None and ex.detail else ""))
        emit(console, f"  exact arithmetic covers: {report.exact.data}")
    mb = report.mu_bar
    detail = ""
    if mb.needed:
        if mb.value is not None and mb.required is not None:
            detail = f", mu_bar = {fmt_num(mb.value)}, largest admissible {fmt_num(mb.required)}"
        elif mb.required is not None:
            detail = f", set network.mu_bar <= {fmt_num(mb.required)}"
        else:
            detail = " (needs the certificates first)"
    else:
        detail = " (every internal grid is exact: beta = 0)"
    emit(console, f"  mu_bar (eq. (4.6)): {styled(mb.status)}{detail}")
    emit(console, f"  well-posed interconnection: {styled('holds' if report.well_posed else 'fails')}")
    for p in report.problems:
        emit(console, f"  [yellow]note:[/yellow] {p}")
    for names, h in grouped(report.hints):
        emit(console, f"  [cyan]hint:[/cyan] {describe_members(names)}: {h.field}: {h.message}")
    emit(console, f"  verdict: {styled(report.verdict)}"
                  + ("" if report.passed or all(s.aux.certificate is not None for s in report.subsystems)
                     else " — run `cfabs certify` to find the missing certificates"))


def _margin(o: LmiOutcome) -> str:
    """The margin, or ``≈ 0`` where floating point cannot tell it from 0 (|margin| < 1e-12 and within the
    tolerance): no float noise such as 5.55e-17 in the table."""
    return "≈ 0" if abs(o.margin) <= abs(o.threshold) and abs(o.margin) < 1e-12 else fmt_num(o.margin, 3)


def _grouped(report: CheckReport) -> list[tuple[list[str], SubsystemCheck]]:
    """Collapse consecutive subsystems whose printed rows are identical (e.g. from ``count:``)."""
    out: list[tuple[list[str], SubsystemCheck]] = []
    last_key = None
    for s in report.subsystems:
        a = s.aux
        key = (a.A.tobytes(), a.D.tobytes(), a.noise_cov.tobytes(), a.internal_set.tobytes(),
               None if s.local_lmi is None else (s.local_lmi.status, s.local_lmi.margin), s.alpha, s.kappa, s.psi_coefficient)
        if out and key == last_key:
            out[-1][0].append(a.name)
        else:
            out.append(([a.name], s))
        last_key = key
    return out
