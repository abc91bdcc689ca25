"""``cfabs check SPEC... [--json] [--tol T]``: verify every condition of each spec."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..check import CheckReport, check
from ..errors import SpecError
from ..grid import Quantization
from ..lmi import DEFAULT_TOL
from ..spec import load_spec
from .render import fmt_box, fmt_matrix, fmt_num, print_json, stdout_console, styled


def run(
    specs: Annotated[list[Path], typer.Argument(help="Spec files to check.", show_default=False)],
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object per spec (a list for several).")] = False,
    tol: Annotated[float, typer.Option("--tol", min=0.0, help="Relative tolerance of the margins.")] = DEFAULT_TOL,
    quantization: Annotated[str, typer.Option("--quantization", help="radius (tight, default) or diameter (the paper's).")] = "radius",
    exact: Annotated[bool, typer.Option("--exact", help="Also decide every LMI in exact rational arithmetic.")] = False,
) -> None:
    """Validate specs and verify every condition of the method.

    Exit 0 when every condition of every spec holds, 1 when some condition
    fails, is missing or is inconclusive, 2 when a spec is invalid.
    """
    if quantization not in ("radius", "diameter"):
        raise typer.BadParameter(f"expected radius or diameter, found {quantization!r}", param_hint="--quantization")
    q: Quantization = quantization  # type: ignore[assignment]
    results: list[dict] = []
    code = 0
    console = stdout_console()
    for path in specs:
        try:
            spec = load_spec(path)
            if spec.M == "auto":  # a valid spec whose M is still to be chosen: a missing condition, not an error
                msg = "M is \"auto\": no M has been chosen yet; run `cfabs certify` to choose M and the certificates"
                print(f"{path}: {msg}", file=sys.stderr)
                results.append({"spec": str(path), "name": spec.name, "verdict": "fail", "M": "auto", "problems": [msg]})
                code = max(code, 1)
                continue
            report = check(spec, tol=tol, quantization=q, exact=exact)
        except SpecError as exc:
            print(f"error: {exc}", file=sys.stderr)
            results.append({"spec": str(path), "verdict": "invalid",
                            "errors": [{"path": i.path, "line": i.line, "column": i.column, "message": i.message}
                                       for i in exc.issues]})
            code = 2
            continue
        if not report.passed:
            code = max(code, 1)
        if json_out:
            results.append(report.to_dict())
        else:
            render(report, console)
    if json_out:
        print_json(results[0] if len(results) == 1 else results)
    raise typer.Exit(code)


def render(report: CheckReport, console) -> None:
    """A rich table per spec: local LMIs, constants, network conditions."""
    spec = report.spec
    title = f"{spec.source or spec.name} — {spec.name}, M = {report.lifted.M}, {report.lifted.N} subsystems"
    table = Table(title=title, title_justify="left")
    cols = ["subsystem", "Ã", "D̃", "Σ (noise)", "W̃", "local LMI", "margin", "α_i", "κ_i", "ψ_i / q²"]
    if report.exact is not None:
        cols.insert(7, "exact")
    for col in cols:
        table.add_column(col, justify="right" if col in ("margin", "α_i", "κ_i", "ψ_i / q²") else "left")
    rows = _grouped(report)
    index = {s.aux.name: i for i, s in enumerate(report.subsystems)}
    for names, s in rows:
        a = s.aux
        label = names[0] if len(names) == 1 else f"{names[0]} … {names[-1]} ({len(names)})"
        status = s.local_lmi.status if s.local_lmi is not None else "missing"
        margin = fmt_num(s.local_lmi.margin, 3) if s.local_lmi is not None else (s.problem or "no certificate")
        cells = [label, fmt_matrix(a.A), fmt_matrix(a.D), fmt_matrix(a.noise_cov), fmt_box(a.internal_set, 4),
                 styled(status), margin, fmt_num(s.alpha), fmt_num(s.kappa), fmt_num(s.psi_coefficient)]
        if report.exact is not None:
            ex = report.exact_outcome(index[a.name])
            cells.insert(7, "n/a" if ex is None or ex.status == "not_attempted" else
                         ex.status if ex.status == "holds" else f"fails (pivot {ex.pivot})")
        table.add_row(*cells)
    console.print(table)
    comp = report.compositional_lmi
    comp_status = comp.status if comp is not None else "missing"
    console.print(f"  compositional LMI (Con_1a): {styled(comp_status)}"
                  + (f", margin {fmt_num(comp.margin, 4)} (threshold {fmt_num(comp.threshold, 2)})" if comp is not None else
                     " (some certificate is missing)"))
    if report.exact is not None:
        ex = report.exact.network
        console.print(f"  exact (Con_1a): {ex.label if ex is not None else 'not attempted'}"
                      + (f" — {ex.detail}" if ex is not None and ex.detail else ""))
        console.print(f"  exact arithmetic covers: {report.exact.data}")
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
    console.print(f"  mu_bar (Con111): {styled(mb.status)}{detail}")
    console.print(f"  well-posed interconnection: {styled('holds' if report.well_posed else 'fails')}")
    for p in report.problems:
        console.print(f"  [yellow]note:[/yellow] {p}")
    console.print(f"  verdict: {styled(report.verdict)}"
                  + ("" if report.passed or all(s.aux.certificate is not None for s in report.subsystems)
                     else " — run `cfabs certify` to find the missing certificates"))


def _grouped(report: CheckReport):
    """Collapse consecutive subsystems whose printed rows are identical (e.g. from ``count:``)."""
    out: list[tuple[list[str], object]] = []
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
