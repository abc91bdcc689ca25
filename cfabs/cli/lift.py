"""``cfabs lift SPEC [--json] [--M M]``: the M-step auxiliary network (Lemma 1)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..network.lift import lift
from ..report.members import describe_members, group_rows
from ..spec import load_spec
from ..spec.network import nonzeros
from .outcome import Outcome
from .render import fit_table, fmt_box, fmt_count, fmt_matrix, print_json, stdout_console


def run(
    spec: Annotated[Path, typer.Argument(help="Spec file.", show_default=False)],
    json_out: Annotated[bool, typer.Option("--json", help="Print the lifted network as JSON.")] = False,
    M: Annotated[int | None, typer.Option("--M", min=1, help="Lift with this M instead of the spec's.")] = None,
) -> Outcome | None:
    """Show the auxiliary subsystems: Ã_i, B_i, D̃_i, G_a, noise covariances, W̃_i and grid sizes."""
    net = lift(load_spec(spec), M=M)
    if json_out:
        print_json(net.to_dict())
        return None
    console = stdout_console()
    columns = [("subsystem", "left", 0), ("Ã", "left", 0), ("B", "left", 2), ("D̃", "left", 1), ("Σ", "left", 3),
               ("W̃", "left", 0), ("n_x", "right", 0), ("n_u", "right", 0), ("n_w", "right", 0), ("entries", "right", 0)]
    printed = [(fmt_matrix(a.A), fmt_matrix(a.B), fmt_matrix(a.D), fmt_matrix(a.noise_cov), fmt_box(a.internal_set, 4),
                f"{a.state_grid.size:,}", f"{a.inputs.shape[0]:,}",
                f"{a.internal_grid.size:,}" + (" (exact)" if a.internal_grid.exact and a.p else ""), fmt_count(a.mdp_entries()))
               for a in net.subsystems]
    # subsystems whose printed rows are equal share one row, and the row names every one of them
    groups = group_rows([a.name for a in net.subsystems], printed)
    rows = [[describe_members(names) + (f" ({len(names)})" if len(names) > 1 else ""), *printed[first]]
            for names, first in groups]
    shared = ("" if len(rows) == net.N else
              f" in {len(rows)} rows (subsystems with equal rows share one, (k) counts them; --json lists each)")
    fit_table(console, f"{spec} — M = {net.M}, {net.N} subsystems{shared}", columns, rows,
              legend={"Σ": "noise covariance", "n_x, n_u, n_w": "grid points of state, input, internal input",
                      "entries": "MDP probabilities n_x·n_u·n_w·(n_x + 1)"}, narrow_hint="--json shows them")
    G = net.G_net  # dense or CSR; the dense G_a only when it is small enough to print
    shown = fmt_matrix(net.G_aux, max_entries=16) if G.shape[0] * G.shape[1] <= 16 else f"<{G.shape[0]}x{G.shape[1]}>"
    console.print(f"  G_a: {shown}  (nonzeros: {nonzeros(G):,})")
    total = sum(a.mdp_entries() for a in net.subsystems)
    console.print(f"  compositional MDP entries: {fmt_count(total)};  monolithic MDP entries: 10^{net.monolithic_entries_log10():.2f}")
    return None
