"""``cfabs certify SPEC --out CERTIFIED [--force] [--eps E] [--json] [--all]``: find certificates."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from ..conditions.check import check
from ..errors import CertificateError, InternalError, UsageError
from ..report.members import describe_members, group_rows
from ..spec import load_spec, write_spec_atomic
from .outcome import Outcome
from .render import StderrProgress, fmt_num, print_json, stdout_console, styled

if TYPE_CHECKING:
    from rich.console import Console

    from ..certification.search import CertifyResult
    from ..conditions.check import CheckReport


def run(
    spec: Annotated[Path, typer.Argument(help="Spec file.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="Where to write the certified spec.", show_default=False)],
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --out file (also the input spec "
                                        "itself).")] = False,
    eps: Annotated[float | None, typer.Option("--eps", help="ε of the objective (default: the spec's).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the outcome as JSON.")] = False,
    all_: Annotated[bool, typer.Option("--all", help="Re-optimise every certificate, not only the missing ones.")] = False,
    method: Annotated[str, typer.Option("--method", help="joint (one SDP, tightest), decomposed (local SDPs tied by a "
                                        "norm condition; scales to large N) or auto.")] = "auto",
    scheduler: Annotated[str | None, typer.Option("--scheduler", help="dask.distributed scheduler address for the "
                                                  "decomposed local SDPs (default: $CFABS_SCHEDULER, else local "
                                                  "processes).", show_default=False)] = None,
) -> Outcome | None:
    """Find certificates for which every condition holds and that minimise the eq. (3.4) bound.

    Exit 0 when certified (solver optimal and the independent check passes),
    1 when infeasible or inconclusive; nothing is written then. 2 when --out
    exists (or is SPEC) without --force, or cannot be written.
    """
    from ..certification.search import apply_certificates, certify
    from ..conditions.diagnose import infeasible_advice

    if method not in ("joint", "decomposed", "auto"):
        raise UsageError(f"--method must be joint, decomposed or auto; found {method!r}")
    check_out(spec, out, force)
    s = load_spec(spec)
    console = stdout_console()
    diagnosis: list[str] = []
    with StderrProgress("certify") as bar:
        result = certify(s, eps, reoptimise_all=all_, progress=lambda msg: bar.update(message=msg),
                         method=method, scheduler=scheduler)  # type: ignore[arg-type]
        if result.status == "infeasible" and any("no certificate found" in m for m in result.messages):
            bar.update(message="finding the local LMI that fails")
            diagnosis = infeasible_advice(s, result.M)
    written = None
    if result.status == "certified":
        certified = apply_certificates(s, result)

        def verify(path: Path) -> None:
            rep = check(load_spec(path), exact=True)
            if not rep.passed:
                raise CertificateError(f"the written spec does not pass `cfabs check` ({path}); nothing written")

        written = write_spec_atomic(certified, out, verify)
    if json_out:
        d = result.to_dict()
        d["out"] = str(written) if written else None
        d["diagnosis"] = diagnosis
        print_json(d)
    else:
        render(result, written, console)
        for line in diagnosis:
            console.print(f"  {line}")
    return Outcome.of(result.status == "certified")


def check_out(spec: Path, out: Path, force: bool) -> None:
    """Refuse, before any SDP, an ``--out`` that names SPEC or an existing file (without ``--force``), a
    directory, or a place that cannot be written (the nearest existing ancestor is probed; missing
    parent directories are created when the spec is written).

    Raises
    ------
    UsageError
        One line naming ``--out`` (exit 2).
    """
    if out.is_dir():
        raise UsageError(f"--out {out} is a directory; name the file to write")
    if out.exists() or out.is_symlink():
        same = spec.exists() and out.exists() and os.path.samefile(spec, out)
        if not force:
            what = "is the input spec" if same else "exists"
            raise UsageError(f"--out {out} {what}; pass --force to replace it, or give --out another file")
    anc = out.absolute().parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise UsageError(f"--out {out}: {anc} is not a directory")
    try:
        fd, probe = tempfile.mkstemp(prefix=".cfabs-probe-", dir=anc)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        why = "read-only file system" if exc.errno == errno.EROFS else (exc.strerror or str(exc))
        raise UsageError(f"--out {out}: cannot write in {anc} ({why})") from None


def render(result: CertifyResult, written: Path | None, console: Console) -> None:
    console.print(f"certify: {styled('holds' if result.status == 'certified' else 'fails')} — {result.status}, "
                  f"M = {result.M}, {result.solves} SDP solves")
    for m in result.messages:
        console.print(f"  {m}")
    if result.status != "certified":
        return
    b = result.bound
    rep = result.check
    if b is None or rep is None or rep.compositional_lmi is None:
        raise InternalError("certify: a certified result without its bound or check report")
    sc = result.scalars
    if sc.get("method") == "decomposed":
        console.print(f"  decomposed: {sc.get('classes')} local SDPs, ‖G_a‖ ≤ {fmt_num(sc.get('coupling_norm'))}, "
                      f"ξ = {fmt_num(sc.get('xi'))}, ζ = {fmt_num(sc.get('zeta'))}, ν = {fmt_num(sc.get('nu'))}")
    if "kappa_hat" in sc:
        console.print(f"  κ̂ = {fmt_num(sc.get('kappa_hat'))} (the local LMIs' factor: each V_i decreases by κ_i = "
                      f"1 − κ̂ per M steps, eq. (3.2)); {_gains(sc.get('gains'))}"
                      + ("" if sc.get("mu_bar") is None else f"; μ̄ = {fmt_num(sc.get('mu_bar'))} (eq. (4.6))")
                      + ("" if sc.get("scale", 1.0) == 1.0 else f"; scale {fmt_num(sc.get('scale'))}")
                      + ("; network LMI eq. (4.8) reduced to G_a's eigenvalues (one scalar class, normal G_a)"
                         if sc.get("reduced_network_lmi") else ""))
        console.print(f"  π (S-procedure multiplier of each local LMI): {_pi_by_members(rep)}")
    local = [s.local_lmi.margin for s in rep.subsystems if s.local_lmi is not None]
    console.print(f"  smallest local margin {fmt_num(min(local))}, compositional margin {fmt_num(rep.compositional_lmi.margin)}")
    ex = sc.get("exact", {})
    if ex:
        digits = f", certificates rounded to {sc['digits']} significant digits" if "digits" in sc else ""
        counts = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in (ex.get("local") or {}).items())
        console.print(f"  exact verification: {ex.get('status')} (local LMIs: {counts or 'none'} of {len(rep.subsystems)}; "
                      f"eq. (4.8): {str(ex.get('network')).replace('_', ' ')}){digits}")
    if b.vacuous:
        console.print(f"  [yellow]eq. (3.4) bound at ε = {fmt_num(b.epsilon)}, T_d = {b.horizon}: {fmt_num(b.bound, 6)} — "
                      "vacuous: the certificates hold but give no closeness guarantee[/yellow]")
        source = f"cfabs bound {b.spec.source} " if b.spec.source is not None else None
        for n in b.notes:
            if n.startswith("vacuous"):  # the advice names the certified file, the one to run `bound` on
                console.print(f"  {n.replace(source, f'cfabs bound {written} ') if source and written else n}")
    else:
        console.print(f"  eq. (3.4) bound at ε = {fmt_num(b.epsilon)}, T_d = {b.horizon}: {fmt_num(b.bound, 6)} "
                      f"→ P(close) ≥ {100 * b.probability:.3f}% (theorem only; `cfabs bound --mdps` adds the exit mass)")
    if b.sure_radius is not None:
        tail = (f"ε = {fmt_num(b.epsilon)} exceeds it, so the guarantee is the exit mass alone (`cfabs bound --mdps`)"
                if b.envelope_applies else f"ε = {fmt_num(b.epsilon)} does not exceed it: eq. (3.4) is the guarantee")
        env = None if b.envelope is None else b.envelope.network_radius
        parts = ([f"ε*_T = {fmt_num(b.eps_star_T, 4)}"] if b.eps_star_T is not None else []) + (
            [f"per-subsystem envelopes {fmt_num(env, 4)} (network radius)"] if env is not None else [])
        console.print(f"  sure distance ‖x − x̂‖ before the first exit (docs/derivations.md §18): {', '.join(parts)}; "
                      f"the smaller, {fmt_num(b.sure_radius, 4)}, holds surely; {tail}")
    console.print(f"  written to {written}")


def _gains(label: object) -> str:
    """What the search's gain label means for K_i in u = K_i(x − x̂) + ν̂."""
    return {"zero": "K = 0 (the abstract input alone)", "sdp": "K from the SDP where B_i is invertible, LQR elsewhere",
            "lqr": "K = the LQR gain"}.get(str(label), f"gains: {label}")


def _pi_by_members(rep: CheckReport) -> str:
    """``room1, room6: 0.6312; room2, room5: 6.604; …``: every subsystem under the π its certificate holds."""
    names, values = [], []
    for sc in rep.subsystems:
        cert = sc.aux.certificate
        names.append(sc.aux.name)
        values.append("-" if cert is None else fmt_num(cert.pi))
    groups = group_rows(names, values)
    return "; ".join(f"{describe_members(members)}: {values[first]}" for members, first in groups)
