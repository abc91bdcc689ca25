"""``cfabs bound SPEC [--eps E] [--horizon T] [--mdps DIR] [--quantization Q] [--json] [--sweep ...] [--plot PNG]``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from ..conditions.check import check
from ..errors import SpecError, UsageError
from ..spec import load_spec
from .outcome import Outcome
from .parse import MAX_SWEEP_POINTS, check_number, parse_size, parse_sweep, warn_unverified
from .render import StderrProgress, fit_table, fmt_count, fmt_num, print_json, stdout_console

if TYPE_CHECKING:
    import numpy as np

    from ..guarantee.bound import BoundReport


def run(
    spec: Annotated[Path, typer.Argument(help="Spec file.", show_default=False)],
    eps: Annotated[float | None, typer.Option("--eps", help="ε (default: the spec's epsilon).")] = None,
    horizon: Annotated[int | None, typer.Option("--horizon", min=1, help="T_d in M-steps (default: the spec's).")] = None,
    mdps: Annotated[Path | None, typer.Option("--mdps", help="MDP directory from `cfabs abstract`, for the exit mass.")] = None,
    quantization: Annotated[str, typer.Option("--quantization", help="radius (tight, default) or diameter (the paper's).")] = "radius",
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    sweeps: Annotated[list[str] | None, typer.Option("--sweep", help="delta=START:STOP:NUM or eps=A,B,C (repeatable).")] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="With --sweep: write the bound over (δ, ε) to this PNG.")] = None,
    policies: Annotated[Path | None, typer.Option("--policies", help="Policies of `cfabs synthesize`: also the "
                                                  "closed-loop exit mass and combined bound (needs --mdps).")] = None,
    input_: Annotated[float | None, typer.Option("--input", help="A fixed ν̂ (every component) instead of "
                                                 "--policies, for the closed-loop exit mass.")] = None,
    adversary: Annotated[str, typer.Option("--adversary", help="Closed loop: internal inputs of neighbours inside "
                                           "their assumed sets (safe, default) or all of W̃ (full).")] = "safe",
    no_verify: Annotated[bool, typer.Option("--no-verify", help="Skip checking the --mdps files against their recorded "
                                                               "digests (the output then says UNVERIFIED).")] = False,
    max_memory: Annotated[str | None, typer.Option("--max-memory", metavar="SIZE",
                                                   help="Memory the dynamic programmes may allocate, e.g. 2G "
                                                        "(default: half the available memory); a programme that "
                                                        "cannot fit is refused before any work.")] = None,
) -> Outcome | None:
    """The guaranteed probability that the network stays within ε of its abstraction (Theorem 3.2, eq. (3.4)).

    Runs the checks of `cfabs check` first and exits 1 without a guarantee
    when a condition fails or a certificate is missing.
    """
    from ..guarantee.bound import bound
    from ..guarantee.sweep import sweep
    from ..report.plot import plot_sweep
    from ..store import load_abstraction

    if quantization not in ("radius", "diameter"):
        raise typer.BadParameter(f"expected radius or diameter, found {quantization!r}", param_hint="--quantization")
    if adversary not in ("safe", "full"):
        raise typer.BadParameter(f"expected safe or full, found {adversary!r}", param_hint="--adversary")
    if (policies is not None or input_ is not None) and mdps is None:
        raise typer.BadParameter("the closed-loop exit mass needs the MDPs: add --mdps DIR", param_hint="--policies")
    if plot is not None and not sweeps:
        raise typer.BadParameter("--plot needs --sweep", param_hint="--plot")
    check_number(eps, "--eps")
    mdps_dir = mdps
    verified = True  # every number printed comes from verified data (or from no MDP data at all)
    if mdps is not None and no_verify:
        warn_unverified(mdps)
        opened = load_abstraction(mdps, verify=False)  # a mapping: bound() skips the digests
        mdps, verified = opened, opened.verified
    s = load_spec(spec)
    rep = check(s, quantization=quantization)  # type: ignore[arg-type]
    if sweeps:
        axes: dict[str, np.ndarray] = {}
        for text in sweeps:
            name, values = parse_sweep(text)
            if name in axes:
                raise SpecError(f"--sweep {name} given twice")
            axes[name] = values
        if math.prod(len(v) for v in axes.values()) > MAX_SWEEP_POINTS:
            raise UsageError(f"--sweep: {' x '.join(str(len(v)) for v in axes.values())} points in all, "
                             f"at most {MAX_SWEEP_POINTS:,}")
        rows = sweep(s, axes.get("delta"), axes.get("eps"), horizon=horizon, quantization=quantization,  # type: ignore[arg-type]
                     report=rep)
        if plot is not None:
            plot_sweep(rows, plot, title=f"{s.name}: eq. (3.4) bound, T_d = {horizon or s.horizon}")
        if json_out:
            print_json({"spec": str(spec), "quantization": quantization, "rows": [r.to_dict() for r in rows],
                        "plot": str(plot) if plot else None, "verified": True})  # a sweep reads no MDP data
            return None
        console = stdout_console()
        columns = [("δ", "right", 0), ("ε", "right", 0), ("bound", "right", 0), ("closeness", "right", 0),
                   ("MDP entries", "right", 0), ("MDP bytes", "right", 2), ("monolithic", "right", 1)]
        fit_table(console, f"{spec} — bound sweep (theorem only; exit mass needs the MDPs)", columns,
                  [[fmt_num(r.delta), fmt_num(r.epsilon), fmt_num(r.bound), f"{100 * r.probability:.2f}%",
                    fmt_count(r.largest_mdp_entries), _bytes(r.largest_mdp_bytes),
                    f"10^{r.monolithic_entries_log10 + 0.90309:.1f} B"] for r in rows],
                  legend={"MDP entries": "of the largest subsystem MDP (dense bytes: MDP bytes)",
                          "monolithic": "bytes of the monolithic MDP"})
        if plot is not None:
            console.print(f"  plot written to {plot}")
        return None
    with StderrProgress("bound") as bar:
        b = bound(s, eps, horizon, quantization=quantization, mdps=mdps, report=rep,  # type: ignore[arg-type]
                  progress=lambda stage, done, total: bar.update(done, total, message=stage),
                  policies=policies, input=input_, adversary=adversary,
                  max_memory=None if max_memory is None else parse_size(max_memory))
    if json_out:
        print_json({**b.to_dict(), "verified": verified})
    else:
        render(b)
        if not verified:
            stdout_console().print(f"  [bold yellow]UNVERIFIED[/bold yellow]: the MDP data in {mdps_dir} were not "
                                   "checked against their recorded digests (--no-verify)")
    return Outcome.of(not b.vacuous)


def _bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.0f} B"


def _closeness(bound: float) -> str:
    if bound >= 1:
        return "vacuous: no guarantee (see the note below)"
    if 0 < bound < 5e-6:  # 3 decimals of a percentage would print 100.000%
        return f"P(close) ≥ 1 − {fmt_num(bound, 3)}"
    return f"P(close) ≥ {100 * (1 - bound):.3f}%"


def render(b: BoundReport) -> None:
    console = stdout_console()
    c = b.constants
    console.print(f"[bold]{b.spec.source or b.spec.name}[/bold] — {b.spec.name}: ε = {fmt_num(b.epsilon)} "
                  f"(‖x − x̂‖ over all {b.spec.N} subsystems' states together), "
                  f"T_d = {b.horizon} (k = jM, M = {b.M}), quantization = {b.quantization}")
    table = Table(show_header=False, box=None, padding=(0, 2))
    table.add_column(overflow="fold")
    table.add_column(overflow="fold")  # long values wrap at spaces; a number is folded, never cut with "…"
    table.add_row("α(ε) = α·ε²", f"{fmt_num(c.alpha)}·ε² = {fmt_num(b.alpha_eps)}")
    table.add_row("κ (network rate, (1 − μ̄)·min_i κ_i)", fmt_num(c.kappa))
    table.add_row("ψ = Σμ_iψ_i + ψ_β", f"{fmt_num(c.psi_local)} + {fmt_num(c.psi_beta)} = {fmt_num(c.psi)}")
    table.add_row("V(a, â)", fmt_num(b.V0))
    table.add_row("branch of eq. (3.4)", f"{b.branch} (α(ε) {'≥' if b.branch == 1 else '<'} ψ/κ = {fmt_num(c.psi / c.kappa)})")
    table.add_row("theorem bound", f"{fmt_num(b.bound, 6)}  →  " + _closeness(b.bound))
    if b.exit is not None:
        table.add_row("exit mass (worst case)", f"{fmt_num(b.exit.total, 6)}  ({b.exit.source})")
        per = b.exit.per_subsystem
        shown = list(per.items()) if len(per) <= 8 else sorted(per.items(), key=lambda kv: -kv[1])[:8]
        table.add_row("  per subsystem" + ("" if len(per) <= 8 else " (largest 8)"),
                      ", ".join(f"{k}: {fmt_num(v, 3)}" for k, v in shown))
        if b.exit.truncation_total:
            table.add_row("MDP row error (T_d · Σ_i per step)", fmt_num(b.horizon * b.exit.truncation_total, 6))
        combined = b.combined_bound  # not None: there is an exit mass
        if combined is not None:
            table.add_row("combined bound", f"{fmt_num(combined, 6)}  →  " + _closeness(combined))
    cl = b.closed_loop
    if cl is not None and b.closed_loop_combined is not None:
        table.add_row("exit mass (closed loop)", f"{fmt_num(cl.total, 6)}  ({cl.inputs}; adversary {cl.adversary}"
                      + ("" if cl.adversary == "full" else f", assuming {cl.assume}") + ")")
        table.add_row("combined bound (closed loop)",
                      f"{fmt_num(b.closed_loop_combined, 6)}  →  " + _closeness(b.closed_loop_combined))
    _envelope_rows(table, b)
    console.print(table)
    for n in b.notes:
        console.print(f"  [yellow]note:[/yellow] {n}")


def _envelope_rows(table: Table, b: BoundReport) -> None:
    """The sure distance of derivations §18 and the guarantee it gives, beside the eq. (3.4) route."""
    env = b.envelope
    parts = []
    if b.eps_star is not None and b.eps_star_T is not None:
        parts.append(f"ε* = {fmt_num(b.eps_star, 4)} (all j), ε*_T = {fmt_num(b.eps_star_T, 4)} (j ≤ T_d)")
    if env is not None:
        kind = "invariant" if env.invariant is not None else f"iterated to T_d, ρ(Γ) ≈ {fmt_num(env.rho, 3)} ≥ 1"
        parts.append(f"per-subsystem envelopes {fmt_num(env.network_radius, 4)} ({kind})")
    if not parts:
        return
    table.add_row("sure distance (pathwise, §18)", "; ".join(parts))
    if not b.envelope_applies:
        table.add_row("  envelope route", f"not applicable: ε = {fmt_num(b.epsilon)} ≤ {fmt_num(b.sure_radius or 0.0, 4)}")
        return
    for label, v in (("  envelope route: exit mass + row error", b.envelope_bound),
                     ("  envelope route (closed loop)", b.envelope_closed_loop)):
        if v is not None:
            table.add_row(label, f"{fmt_num(v, 6)}  →  " + _closeness(v))
    table.add_row("guarantee", f"{fmt_num(b.headline, 6)}  →  {_closeness(b.headline)}  (route: {b.route})")
