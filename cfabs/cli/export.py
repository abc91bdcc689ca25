"""``cfabs export SPEC --policies DIR --out FILE [--format json|c] [--no-clip] [--force]``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from .outcome import Outcome
from .render import fmt_num, stdout_console


def run(
    spec: Annotated[Path, typer.Argument(help="Spec file.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="The file to write (atomically): a JSON table or a C header.",
                                      show_default=False)],
    policies: Annotated[Path, typer.Option("--policies", help="Policy directory from `cfabs synthesize`.")] = Path("policies"),
    format_: Annotated[str, typer.Option("--format", help="json (a lookup table any language can read) or c (a C99 "
                                         "header: static const tables, cfabs_cell_index, cfabs_input, cfabs_step).")] = "json",
    no_clip: Annotated[bool, typer.Option("--no-clip", help="Do not clip the input to the spec's input box U "
                                          "(recorded in the table; default: clip).")] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --out.")] = False,
) -> Outcome | None:
    """Export the controller for a deployment without cfabs: a JSON lookup table or a C header (docs/controller.md).

    Writes each subsystem's grid and quantiser, the abstract inputs per M-step and
    cell, the interface gains K, the input box the input is clipped to, the data
    the abstract state is advanced with, and the guarantee recorded with the
    policies. Exit 0 on success, 2 on invalid usage (an existing --out without
    --force, policies of another spec, an unknown --format), 130 when interrupted.
    """
    from ..control.export import FORMATS, controller_table, write_table
    from ..store.atomic import check_writable_file

    fmt = format_.strip().lower()
    if fmt not in FORMATS:
        raise typer.BadParameter(f"expected one of {', '.join(FORMATS)}, found {format_!r}", param_hint="--format")
    if not policies.is_dir():
        raise typer.BadParameter(f"{policies} is not a directory; write policies with `cfabs synthesize {spec} "
                                 f"--out {policies}`", param_hint="--policies")
    check_writable_file(out, force=force)  # an existing --out without --force: exit 2 before any work
    doc = controller_table(spec, policies, clip=not no_clip)
    write_table(doc, out, "c" if fmt == "c" else "json", force=force)
    render(doc, out, fmt)
    return Outcome.OK


def render(info: dict[str, Any], path: Path, fmt: str) -> None:
    console = stdout_console()
    g = info.get("guarantee")
    console.print(f"wrote {path} ({fmt}): {len(info['subsystems'])} subsystems, horizon {info['horizon']} M-steps "
                  f"(M = {info['M']}), {'stationary' if info['stationary'] else 'time-varying'} tables")
    if g and g.get("lower") is not None:
        console.print(f"  guarantee recorded with the policies: P({g.get('objective')}) ≥ {fmt_num(g['lower'], 6)} "
                      f"({g.get('route')} route)")
    else:
        console.print("  no guarantee recorded with the policies")
    console.print(f"  {info['clipping']['statement'] if info['clip'] else 'no clipping (--no-clip): u may leave U'}")
