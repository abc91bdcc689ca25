"""The ``cfabs`` command: registers one module per command and maps errors to exit codes.

Exit codes (the same for every command):

* 0 — success; for ``check``: every condition holds;
* 1 — a condition fails, is missing or inconclusive, or a guarantee cannot be given;
* 2 — invalid spec or usage;
* 130 — interrupted (Ctrl-C).
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any

import typer

from ..errors import CfabsError, SpecError
from . import abstract as abstract_cmd
from . import bound as bound_cmd
from . import certify as certify_cmd
from . import check as check_cmd
from . import lift as lift_cmd
from . import schema as schema_cmd
from . import simulate as simulate_cmd
from . import synthesize as synthesize_cmd

EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

app = typer.Typer(
    name="cfabs",
    help="Compositional finite abstractions (finite MDPs) of networks of stochastic control systems, "
    "with guaranteed error bounds.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def guarded(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Run a command, mapping cfabs errors to messages on stderr and exit codes (the one place)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except SpecError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise typer.Exit(EXIT_USAGE) from None
        except CfabsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise typer.Exit(EXIT_FAIL) from None
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise typer.Exit(EXIT_INTERRUPTED) from None

    return wrapper


app.command("check")(guarded(check_cmd.run))
app.command("lift")(guarded(lift_cmd.run))
app.command("certify")(guarded(certify_cmd.run))
app.command("abstract")(guarded(abstract_cmd.run))
app.command("bound")(guarded(bound_cmd.run))
app.command("simulate")(guarded(simulate_cmd.run))
app.command("synthesize")(guarded(synthesize_cmd.run))
app.command("schema")(guarded(schema_cmd.run))


def main() -> None:
    """Console-script entry point."""
    app()
