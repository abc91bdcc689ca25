"""The ``cfabs`` command: registers one module per command; the one place where outcomes become exit codes.

Exit codes (the same for every command): 0 success; 1 a condition fails, is missing or
inconclusive, or a guarantee cannot be given; 2 invalid spec, data or usage; 70 internal
error (a bug: please report it); 130 interrupted (Ctrl-C), 128 + n for signal n.
"""

from __future__ import annotations

import functools
import inspect
import signal
import sys
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Annotated, Any

import typer
from typer.exceptions import TyperException

from .. import __version__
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


#: signals handled like Ctrl-C (SIGINT): the atomic writers clean up, the exit code is 128 + n
HANDLED_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


class Interrupted(KeyboardInterrupt):
    """Raised by the handler of a termination signal, so that the cleanup of Ctrl-C runs; carries the signal."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, frame: FrameType | None) -> None:
    raise Interrupted(signum)


@contextmanager
def signals_as_interrupts() -> Iterator[None]:
    """While a command runs, SIGTERM and SIGHUP raise :class:`Interrupted` (restored afterwards)."""
    old = {}
    for sig in HANDLED_SIGNALS:
        try:
            old[sig] = signal.signal(sig, _raise_interrupted)
        except ValueError:  # not the main thread (e.g. a test runner thread): leave the defaults
            pass
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def interrupt_code(exc: KeyboardInterrupt) -> int:
    """128 + the signal number (SIGINT, i.e. 130, for a plain Ctrl-C)."""
    return 128 + int(getattr(exc, "signum", signal.SIGINT))


def _debug(ctx: typer.Context | None) -> bool:
    obj = ctx.find_root().obj if ctx is not None else None
    return bool(isinstance(obj, dict) and obj.get("debug"))


def exit_code(exc: BaseException) -> int:
    """The exit code of an error (``ERROR_CODES``); anything else is an internal error (70)."""
    for cls, code in ERROR_CODES:
        if isinstance(exc, cls):
            return code
    return EXIT_INTERNAL


_CTX = "cfabs_context"


def guarded(fn: Callable[..., Outcome | None]) -> Callable[..., None]:
    """Run a command; map its outcome, cfabs errors, Ctrl-C and unexpected exceptions to exit codes."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        ctx = kwargs.pop(_CTX, None)
        try:
            with signals_as_interrupts():
                outcome = fn(*args, **kwargs)
        except (TyperException, typer.Exit, typer.Abort, SystemExit):  # usage errors: typer reports them (exit 2)
            raise
        except KeyboardInterrupt as exc:
            name = signal.Signals(getattr(exc, "signum", signal.SIGINT)).name
            print(f"interrupted ({name}); nothing was left half-written", file=sys.stderr)
            raise typer.Exit(interrupt_code(exc)) from None
        except CfabsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise typer.Exit(exit_code(exc)) from None
        except Exception as exc:  # noqa: BLE001 - a bug must never read as "a condition fails" (exit 1)
            print(f"internal error: {type(exc).__name__}: {exc}; please report it", file=sys.stderr)
            if _debug(ctx):
                traceback.print_exc()
            raise typer.Exit(EXIT_INTERNAL) from None
        code = OUTCOME_CODES[outcome or Outcome.OK]
        if code:
            raise typer.Exit(code)

    # typer passes the context (with the global --debug) to a parameter annotated typer.Context
    sig = inspect.signature(fn, eval_str=True)
    ctx_param = inspect.Parameter(_CTX, inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=typer.Context)
    wrapper.__signature__ = sig.replace(parameters=[ctx_param, *sig.parameters.values()])  # type: ignore[attr-defined]
    return wrapper


def _version(value: bool) -> None:
    if value:
        print(f"cfabs {__version__}")
        raise typer.Exit(EXIT_OK)


@app.callback()
def _options(
    ctx: typer.Context,
    debug: Annotated[bool, typer.Option("--debug", help="Print the traceback of an internal error (exit 70).")] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """Options for every command (give them before the command: ``cfabs --debug check spec.yaml``)."""
    ctx.obj = {"debug": debug}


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
