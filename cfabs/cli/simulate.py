"""``cfabs simulate SPEC [--mdps DIR] [--policies DIR] [--runs N] [--seed S] [--eps E] [--horizon T] [--input V] [--plot PNG] [--json]``."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from ..report.members import describe_members
from ..spec import load_spec
from .outcome import Outcome
from .parse import check_number, parse_size, warn_unverified
from .render import fit_table, fmt_num, print_json, stdout_console

if TYPE_CHECKING:
    from ..simulation.report import SimulationReport
    from ..store.policies import Policy


def run(
    spec: Annotated[Path, typer.Argument(help="Spec file.", show_default=False)],
    mdps: Annotated[Path | None, typer.Option("--mdps", help="MDP directory from `cfabs abstract` (exit mass, combined bound).")] = None,
    policies: Annotated[Path | None, typer.Option("--policies", help="Policy directory from `cfabs synthesize`.")] = None,
    runs: Annotated[int, typer.Option("--runs", min=1, help="Number of runs.")] = 10_000,
    seed: Annotated[int, typer.Option("--seed", help="Seed of numpy.random.default_rng.")] = 0,
    eps: Annotated[float | None, typer.Option("--eps", help="ε (default: the spec's epsilon).")] = None,
    horizon: Annotated[int | None, typer.Option("--horizon", min=1, help="T_d in M-steps (default: the spec's).")] = None,
    input_: Annotated[str | None, typer.Option("--input", help="Fixed abstract input ν̂: one value, or one per "
                                                               "external input of the network (comma list).")] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="Write sample trajectories and the distance distribution here.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    no_verify: Annotated[bool, typer.Option("--no-verify", help="Skip checking --mdps and --policies files against their "
                                                               "recorded digests (the output then says UNVERIFIED).")] = False,
    scheduler: Annotated[str | None, typer.Option("--scheduler", help="dask.distributed scheduler address for the "
                                                  "batches of runs (default: $CFABS_SCHEDULER, else this process); "
                                                  "the same runs as a local run.", show_default=False)] = None,
    max_memory: Annotated[str | None, typer.Option("--max-memory", metavar="SIZE",
                                                   help="Memory the dynamic programmes may allocate, e.g. 2G "
                                                        "(default: half the available memory); a programme that "
                                                        "cannot fit is refused before any work.")] = None,
) -> Outcome | None:
    """Run the concrete network beside its abstraction, coupled as in the proofs, and test the eq. (3.4) bound.

    Reports the empirical probability that sup_j ‖x(jM) − x̂(jM)‖ ≥ ε (the sink
    counts as a violation) with a 99% Clopper–Pearson interval, beside the
    theorem's and the combined bound. Exit 0 when consistent with a
    non-vacuous bound; 1 when VIOLATED, when the certificates fail or when
    the bound is vacuous; 2 on invalid usage.
    """
    from ..report.plot import plot_simulation
    from ..simulation.simulate import simulate
    from ..store.policies import load_policies
    from ..store.read import load_abstraction

    if policies is not None and input_ is not None:
        raise typer.BadParameter("give either --policies or --input, not both", param_hint="--input")
    if policies is not None and not policies.is_dir():
        raise typer.BadParameter(f"{policies} is not a directory", param_hint="--policies")
    if mdps is not None and not mdps.is_dir():
        raise typer.BadParameter(f"{mdps} is not a directory", param_hint="--mdps")
    check_number(eps, "--eps")
    mdps_in: Path | Mapping[str, Any] | None = mdps
    policies_in: Path | Mapping[str, Policy] | None = policies
    if no_verify:  # mappings: simulate() takes them as given, without the digest checks
        if mdps is not None:
            warn_unverified(mdps)
            mdps_in = load_abstraction(mdps, verify=False)
        if policies is not None:
            warn_unverified(policies)
            policies_in = load_policies(policies, verify=False)[0]
    fixed = None
    if input_ is not None:
        try:
            fixed = [float(v) for v in input_.split(",") if v.strip()]
        except ValueError:
            raise typer.BadParameter(f"expected numbers separated by commas, found {input_!r}", param_hint="--input") from None
        if not fixed:
            raise typer.BadParameter("expected at least one number", param_hint="--input")
    s = load_spec(spec)
    rep = simulate(s, runs=runs, seed=seed, eps=eps, horizon=horizon, mdps=mdps_in, policies=policies_in, input=fixed,
                   scheduler=scheduler, max_memory=None if max_memory is None else parse_size(max_memory))
    if plot is not None:
        plot_simulation(rep, plot, safe=_plot_safe_boxes(policies))
    unverified = [str(p) for p in (mdps, policies) if p is not None and no_verify]
    if json_out:
        d = rep.to_dict()
        d["plot"] = str(plot) if plot is not None else None
        d["verified"] = not unverified  # every number printed comes from verified data (or none from a directory)
        print_json(d)
    else:
        render(rep, plot)
        if unverified:
            stdout_console().print(f"  [bold yellow]UNVERIFIED[/bold yellow]: the data in {' and '.join(unverified)} "
                                   "were not checked against their recorded digests (--no-verify)")
    return Outcome.of(rep.verdict == "consistent")


def _plot_safe_boxes(policies: Path | None) -> dict[str, Any] | None:
    """The safe boxes of safety policies (their manifest's ``safe``) for the plot, else None (the plot shows X)."""
    if policies is None:
        return None
    from ..store.policies import load_policies

    manifest = load_policies(policies, verify=False)[1]  # only the boxes, for the plot: the runs used verified data
    if (manifest.get("objective") or {}).get("kind", "safety") != "safety":
        return None
    boxes = manifest.get("safe")
    return dict(boxes) if isinstance(boxes, dict) else None


_LABEL = {"violation": "sup_j ‖x(jM) − x̂(jM)‖ ≥ ε or an abstract subsystem left its state set (sink), j ≤ T_d",
          "distance": "sup_j ‖x(jM) − x̂(jM)‖ ≥ ε before the sink", "sink": "an abstract subsystem left its state set",
          "unsafe": "the concrete network left the policies' safe boxes at some jM, j ≤ T"}


def render(r: SimulationReport, plot: Path | None = None) -> None:
    console = stdout_console()
    console.print(f"[bold]{r.spec.source or r.spec.name}[/bold] — {r.spec.name}: {r.runs:,} runs, seed {r.seed}, "
                  f"ε = {fmt_num(r.epsilon)}, T_d = {r.horizon} (k = jM, M = {r.M}), inputs: {r.input_mode}, "
                  f"{r.seconds:.2f} s")
    dist = _disturbance_line(r)
    if dist:
        console.print(dist)
    columns = [("event", "left", 0), ("runs", "right", 1), ("frequency", "right", 0), ("99% interval", "right", 0),
               ("bound", "right", 0), ("bound of", "left", 2), ("check", "left", 0)]
    rows = []
    for c in r.checks:
        lo, hi = c.interval
        style = {"VIOLATED": "bold red", "consistent": "green"}.get(c.status, "dim")
        rows.append([c.event, f"{c.count:,}", fmt_num(c.frequency, 5), f"[{fmt_num(lo, 4)}, {fmt_num(hi, 4)}]",
                     "-" if c.bound is None else fmt_num(c.bound, 5), c.bound_name or "-", f"[{style}]{c.status}[/{style}]"])
    fit_table(console, "", columns, rows)
    for c in r.checks:
        console.print(f"  {c.event}: {_LABEL.get(c.event, c.event)}" + (f"; bound: {c.bound_name}" if c.bound_name else ""))
    worst = sorted(((v, k) for k, v in r.sink_by_subsystem.items() if v), reverse=True)[:5]
    if worst:
        console.print("  sink entered through: " + ", ".join(f"{k} ({v:,})" for v, k in worst))
    if r.envelope_ratio is not None:
        console.print(f"  error envelopes (derivations §18.3): largest ‖e_i‖/r_i(j), j ≥ 1, before the sink {fmt_num(r.envelope_ratio, 3)} "
                      f"(≤ 1 in every run; network radius {fmt_num(r.envelope_network_radius or 0.0, 4)})"
                      + (f"; the violation bound is the {r.route} route" if r.route == "envelope" else ""))
    if r.safety is not None and r.safety.get("unsafe_runs") is not None:
        g = r.safety.get("guarantee")
        console.print(f"  synthesized safety on the concrete network: {1 - r.safety['unsafe_runs'] / r.runs:.5f} of the runs "
                      f"stayed in the safe boxes" + ("" if g is None else f" (guarantee ≥ {fmt_num(float(g), 6)})"))
    if r.guarantee_problem:
        tested = r.safety is not None and r.safety.get("guarantee") is not None
        console.print("  [yellow]no closeness bound (eq. (3.4) and the exit mass are not tested)"
                      + (", the synthesized guarantee above is" if tested else "") + ":[/yellow] "
                      + r.guarantee_problem.removeprefix("no guarantee: "))
    elif r.vacuous:
        console.print("  [yellow]note:[/yellow] the bound is vacuous (≥ 1): nothing to test against")
    for n in r.notes:
        console.print(f"  [yellow]note:[/yellow] {n}")
    if plot is not None:
        console.print(f"  plot written to {plot}")
    style = {"VIOLATED": "bold red", "consistent": "bold green"}.get(r.verdict, "bold yellow")
    console.print(f"  verdict: [{style}]{r.verdict}[/{style}]")


def _disturbance_line(r: SimulationReport) -> str | None:
    """Which disturbance sequence the runs play, when the spec has one."""
    names = [s.name for s in r.spec.subsystems if s.disturbance is not None]
    if not names:
        return None
    return (f"  disturbance d(k) of {describe_members(names)}: drawn independently at every step, uniformly from its "
            "disturbance set (seeded with the runs); x̂ sees Π_d(d(k)) (docs/derivations.md §14)")
