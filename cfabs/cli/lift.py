"""``cfabs lift SPEC [--json] [--M M]``: the M-step auxiliary network (Lemma 1)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..lift import lift
from ..spec import load_spec
from .outcome import Outcome
from .render import fmt_box, fmt_count, fmt_matrix, print_json, stdout_console


def run(
    spec: Annotated[Path, typer.Argument(help="Spec file.", show_default=False)],
    json_out: Annotated[bool, typer.Option("--json", help="Print the lifted network as JSON.")] = False,
    M: Annotated[int | None, typer.Option("--M", min=1, help="Lift with this M instead of the spec's.")] = None,
) -> Outcome | None:
    """Show the auxiliary subsystems: Ã_i, B_i, D̃_i, G_a, noise covariances, W̃_i and grid sizes."""
    net = lift(load_spec(spec), M=M)
    if json_out:
        print_json(net.to_dict())
        return
    console = stdout_console()
    table = Table(title=f"{spec} — M = {net.M}, {net.N} subsystems", title_justify="left")
    for col in ("subsystem", "Ã", "B", "D̃", "Σ (noise)", "W̃", "n_x", "n_u", "n_w", "MDP entries"):
        table.add_column(col, justify="right" if col.startswith("n_") or col == "MDP entries" else "left")
    prev = None
    for a in net.subsystems:
        row = (fmt_matrix(a.A), fmt_matrix(a.B), fmt_matrix(a.D), fmt_matrix(a.noise_cov), fmt_box(a.internal_set, 4),
               f"{a.state_grid.size:,}", f"{a.inputs.shape[0]:,}",
               f"{a.internal_grid.size:,}" + (" (exact)" if a.internal_grid.exact and a.p else ""), fmt_count(a.mdp_entries()))
        if row == prev:
            continue  # identical to the previous subsystem (e.g. from count:); shown once
        prev = row
        table.add_row(a.name, *row)
    console.print(table)
    console.print(f"  G_a: {fmt_matrix(net.G_aux, max_entries=16)}  (nonzeros: {int((net.G_aux != 0).sum()):,})")
    total = sum(a.mdp_entries() for a in net.subsystems)
    console.print(f"  compositional MDP entries: {fmt_count(total)};  monolithic MDP entries: 10^{net.monolithic_entries_log10():.2f}")
