"""The ``cfabs`` command: registers one module per command; the one place where outcomes become exit codes.

Exit codes (the same for every command): 0 success; 1 a condition fails, is missing or
inconclusive, or a guarantee cannot be given; 2 invalid spec, data or usage; 70 internal
error (a bug: please report it); 130 interrupted (Ctrl-C), 128 + n for signal n.
"""

from __future__ import annotations

import functools
import sys
import traceback
from collections.abc import Callable
from typing import Any

import typer
from typer.exceptions import TyperException

from ..errors import CfabsError, InputError, InternalError
from . import abstract as abstract_cmd
from . import bound as bound_cmd
from . import certify as certify_cmd
from . import check as check_cmd
from . import init as init_cmd
from . import lift as lift_cmd
from . import schema as schema_cmd
from . import simulate as simulate_cmd
from . import synthesize as synthesize_cmd
from .outcome import Outcome
from .render import Command

EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 70, 130

#: what each command outcome exits with
OUTCOME_CODES = {Outcome.OK: EXIT_OK, Outcome.FAILS: EXIT_FAIL, Outcome.INVALID: EXIT_USAGE}
#: what each error class exits with (first match wins: subclasses before their bases)
ERROR_CODES: tuple[tuple[type[BaseException], int], ...] = (
    (InputError, EXIT_USAGE),
    (InternalError, EXIT_INTERNAL),
    (CfabsError, EXIT_FAIL),
)

app = typer.Typer(
    name="cfabs",
    help="Compositional finite abstractions (finite MDPs) of networks of stochastic control systems, "
    "with guaranteed error bounds.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def exit_code(exc: BaseException) -> int:
    """The exit code of an error (``ERROR_CODES``); anything else is an internal error (70)."""
    for cls, code in ERROR_CODES:
        if isinstance(exc, cls):
            return code
    return EXIT_INTERNAL


def guarded(fn: Callable[..., Outcome | None]) -> Callable[..., None]:
    """Run a command; map its outcome, cfabs errors, Ctrl-C and unexpected exceptions to exit codes."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        try:
            outcome = fn(*args, **kwargs)
        except (TyperException, typer.Exit, typer.Abort, SystemExit):  # usage errors: typer reports them (exit 2)
            raise
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except CfabsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise typer.Exit(exit_code(exc)) from None
        except Exception as exc:  # noqa: BLE001 - a bug must never read as "a condition fails" (exit 1)
            print(f"internal error: {type(exc).__name__}: {exc}; please report it", file=sys.stderr)
            if "--debug" in sys.argv:
                traceback.print_exc()
            raise typer.Exit(EXIT_INTERNAL) from None
        code = OUTCOME_CODES[outcome or Outcome.OK]
        if code:
            raise typer.Exit(code)

    return wrapper


app.command("check")(guarded(check_cmd.run))
app.command("lift")(guarded(lift_cmd.run))
app.command("certify")(guarded(certify_cmd.run))
app.command("abstract")(guarded(abstract_cmd.run))
app.command("bound")(guarded(bound_cmd.run))
app.command("simulate")(guarded(simulate_cmd.run))
app.command("synthesize")(guarded(synthesize_cmd.run))
app.command("schema")(guarded(schema_cmd.run))
app.command("init")(guarded(init_cmd.run))
for _info in app.registered_commands:  # plain value labels and the exit codes in every --help (cli/render.py)
    _info.cls = Command


def main() -> None:
    """Console-script entry point."""
    app()
