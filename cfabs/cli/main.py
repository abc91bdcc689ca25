"""The ``cfabs`` command: one module per command, imported only when invoked; the one place where outcomes become exit codes.

Exit codes (the same for every command): 0 success; 1 a condition fails, is missing or
inconclusive, or a guarantee cannot be given; 2 invalid spec, data or usage; 70 internal
error (a bug: please report it); 130 interrupted (Ctrl-C), 128 + n for signal n.
``cfabs --help`` lists every command by its summary (``COMMANDS``) without importing it.
"""

from __future__ import annotations

import sys

#: what Ctrl-C prints while the CLI itself or a command's module is still being imported (nothing written yet)
STARTING_INTERRUPTED = "interrupted (SIGINT) while cfabs was starting; nothing was written"

try:  # Ctrl-C while typer and rich load (about 0.1 s) ends as it does later: one line and 130, no traceback
    import functools
    import gc
    import importlib
    import inspect
    import os
    import signal
    import traceback
    from collections.abc import Callable, Iterator, MutableMapping
    from contextlib import contextmanager
    from types import FrameType, ModuleType
    from typing import Annotated, Any, NamedTuple, NoReturn

    import typer
    from typer.core import TyperCommand, TyperGroup
    from typer.exceptions import TyperException
    from typer.models import CommandInfo

    from .. import __version__
    from ..errors import CfabsError, InputError, InternalError
    from .command import Command, label_params
    from .outcome import Outcome
except KeyboardInterrupt:
    print(STARTING_INTERRUPTED, file=sys.stderr)
    raise SystemExit(130) from None

EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 70, 130
#: the reader of stdout went away (``cfabs lift spec.yaml | head -1``): 128 + SIGPIPE, as a shell reports a tool
#: that the signal ended; nothing is printed
EXIT_PIPE = 128 + int(getattr(signal, "SIGPIPE", 13))

#: what each command outcome exits with
OUTCOME_CODES = {Outcome.OK: EXIT_OK, Outcome.FAILS: EXIT_FAIL, Outcome.INVALID: EXIT_USAGE}
#: what each error class exits with (first match wins: subclasses before their bases)
ERROR_CODES: tuple[tuple[type[BaseException], int], ...] = (
    (InputError, EXIT_USAGE),
    (InternalError, EXIT_INTERNAL),
    (CfabsError, EXIT_FAIL),
)

#: the top-level --help's epilog: one exit code per line (typer's rich help keeps the line breaks)
EXIT_CODE_TABLE = "\n".join((
    "Exit codes (every command):",
    "      0  success",
    "      1  a condition fails, is missing or inconclusive (no guarantee)",
    "      2  invalid spec, data or usage",
    "     70  internal error (a bug: please report it)",
    "  128+n  ended by signal n: 130 interrupted (Ctrl-C), 143 terminated (SIGTERM), 141 stdout closed",
))


class LazyCommand(NamedTuple):
    """A command of ``cfabs``: its module ``cfabs.cli.<module>`` (with ``run``) and the summary --help lists."""

    module: str
    summary: str


#: every command, in --help order; each summary is the first line of its ``run`` docstring (a test compares)
COMMANDS: dict[str, LazyCommand] = {
    "check": LazyCommand("check", "Validate specs and verify every condition of the method."),
    "lift": LazyCommand("lift", "Show the auxiliary subsystems: Ã_i, B_i, D̃_i, G_a, noise covariances, W̃_i "
                        "and grid sizes."),
    "certify": LazyCommand("certify", "Find certificates for which every condition holds and that minimise "
                           "the eq. (3.4) bound."),
    "abstract": LazyCommand("abstract", "Build the finite MDPs of every auxiliary subsystem (Algorithm 1) "
                            "into one directory."),
    "bound": LazyCommand("bound", "The guaranteed probability that the network stays within ε of its "
                         "abstraction (Theorem 3.2, eq. (3.4))."),
    "simulate": LazyCommand("simulate", "Run the concrete network beside its abstraction, coupled as in the "
                            "proofs, and test the eq. (3.4) bound."),
    "synthesize": LazyCommand("synthesize", "Controllers per subsystem by max-min dynamic programming "
                              "on its MDP (docs/method.md, convention 9)."),
    "export": LazyCommand("export", "Export the controller for a deployment without cfabs: a JSON lookup table "
                          "or a C header (docs/controller.md)."),
    "schema": LazyCommand("schema", "Print the JSON Schema of spec version 1, generated from the spec's "
                          "pydantic models."),
    "init": LazyCommand("init", "Write a commented starting spec: one subsystem, one coupling, every optional "
                        "key commented out."),
}


class _Commands(MutableMapping[str, Any]):
    """The group's commands by name: a command's module is imported on first access (``COMMANDS``)."""

    def __init__(self, build: Callable[[str], Any]) -> None:
        self._build = build
        self._built: dict[str, Any] = {}

    def built(self, name: str) -> bool:
        return name in self._built

    def __getitem__(self, name: str) -> Any:
        if name not in self._built:
            if name not in COMMANDS:
                raise KeyError(name)
            self._built[name] = self._build(name)
        return self._built[name]

    def __setitem__(self, name: str, cmd: Any) -> None:
        self._built[name] = cmd

    def __delitem__(self, name: str) -> None:
        raise TypeError(f"the command {name!r} of cfabs cannot be removed")

    def __iter__(self) -> Iterator[str]:
        return iter([*COMMANDS, *(n for n in self._built if n not in COMMANDS)])

    def __len__(self) -> int:
        return sum(1 for _ in self)


#: commands whose matrices are small (or sparse) enough for one BLAS thread: in a short process, starting
#: OpenBLAS' thread pool costs more (25-60 ms of a 0.3 s `cfabs check` on 2 cores) than it can save
ONE_BLAS_THREAD = frozenset({"check"})
#: variables that set the BLAS thread count; when the user sets one, cfabs leaves the choice to them
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> bool:
    """Ask OpenBLAS for one thread (``OPENBLAS_NUM_THREADS=1``) unless numpy is loaded or a thread variable is set.

    Returns whether it did. The variable only matters before numpy is imported (OpenBLAS reads it once).
    """
    if "numpy" in sys.modules or any(v in os.environ for v in BLAS_THREAD_VARS):
        return False
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    return True


class LazyGroup(TyperGroup):
    """``cfabs``: builds a command (importing its module) only when it runs or shows its own --help.

    The group's --help lists the summaries of ``COMMANDS`` and the exit codes, importing no command.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.commands = _Commands(self._build)
        self._listing = False
        label_params(self.params)

    def _build(self, name: str) -> Any:
        if name in ONE_BLAS_THREAD:
            one_blas_thread()
        try:  # importing a command (numpy, scipy, cvxpy) takes up to a second: Ctrl-C then is 130 and one line too
            module = importlib.import_module(f"{__package__}.{COMMANDS[name].module}")
        except KeyboardInterrupt:
            print(STARTING_INTERRUPTED, file=sys.stderr)
            raise typer.Exit(EXIT_INTERRUPTED) from None
        info = CommandInfo(name=name, callback=guarded(module.run), cls=Command)
        return typer.main.get_command_from_info(info, pretty_exceptions_short=False,
                                                rich_markup_mode=self.rich_markup_mode)

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        if self._listing and cmd_name in COMMANDS and not self.commands.built(cmd_name):  # type: ignore[attr-defined]
            summary = COMMANDS[cmd_name].summary
            return TyperCommand(name=cmd_name, help=summary, short_help=summary, rich_markup_mode=self.rich_markup_mode)
        return self.commands.get(cmd_name)

    def list_commands(self, ctx: Any) -> list[str]:
        return list(self.commands)  # the names only: building a command imports its module

    def get_params(self, ctx: Any) -> list[Any]:
        params = super().get_params(ctx)
        label_params(params)  # the --help flag is added here
        return params

    def make_context(self, *args: Any, **kwargs: Any) -> Any:
        with closed_output_exits():  # cfabs --help | head -1
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx: Any) -> Any:
        with closed_output_exits():  # cfabs CMD --help | head -1 (a command's own run is guarded)
            return super().invoke(ctx)

    def format_help(self, ctx: Any, formatter: Any) -> None:
        self._listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False


app = typer.Typer(
    name="cfabs",
    cls=LazyGroup,
    help="Compositional finite abstractions (finite MDPs) of networks of stochastic control systems, "
    "with guaranteed error bounds.",
    epilog=EXIT_CODE_TABLE,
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


def interrupted_note() -> str:
    """What an interruption left: "nothing was left half-written", unless a previous output could not be put back
    (``cfabs.store.atomic.DISPLACED``: then where it is)."""
    atomic = sys.modules.get("cfabs.store.atomic")  # not loaded: no output was being replaced
    note = atomic.displaced_note() if atomic is not None else None
    return note or "nothing was left half-written"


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


def raise_internal(ctx: typer.Context | None) -> NoReturn:
    """Report the exception being handled as an internal error (one line; the traceback with --debug); exit 70."""
    exc = sys.exc_info()[1]
    print(f"internal error: {type(exc).__name__}: {exc}; please report it", file=sys.stderr)
    if _debug(ctx):
        traceback.print_exc()
    raise typer.Exit(EXIT_INTERNAL) from None


def output_closed() -> bool:
    """Whether stdout or stderr is a pipe (or socket) whose reading end was closed (``| head -1``).

    A writer's end of such a pipe polls as POLLERR (a socket: POLLHUP). Where ``poll`` is missing, a
    BrokenPipeError is taken to come from the output.
    """
    try:
        import select

        poll = select.poll
    except (ImportError, AttributeError):
        return True
    for stream in (sys.__stdout__, sys.__stderr__, sys.stdout, sys.stderr):
        try:
            fd = stream.fileno() if stream is not None else -1
        except (AttributeError, OSError, ValueError):
            continue
        if fd < 0:
            continue
        p = poll()
        try:
            p.register(fd, select.POLLOUT)
            if any(ev & (select.POLLERR | select.POLLHUP) for _, ev in p.poll(0)):
                return True
        except (OSError, ValueError):
            continue
    return False


def _stdout_id() -> tuple[int, int] | None:
    """(device, inode) of what fd 1 is now (None without one)."""
    try:
        st = os.fstat(1)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def rich_silenced(before: tuple[int, int] | None, exc: SystemExit) -> bool:
    """Whether ``exc`` is rich's answer to a closed stdout: it puts /dev/null on fd 1 and exits 1 (a help text, or
    a console other than ``render.stdout_console``)."""
    if exc.code != 1 or before is None:
        return False
    try:
        null = os.stat(os.devnull)
    except OSError:
        return False
    now = _stdout_id()
    return now != before and now == (null.st_dev, null.st_ino)


@contextmanager
def closed_output_exits() -> Iterator[None]:
    """A closed stdout while printing (help text) exits quietly with EXIT_PIPE, not with click's or rich's 1."""
    before = _stdout_id()
    try:
        yield
    except BrokenPipeError:
        if not output_closed():
            raise
        quiet_after_closed_output()
        raise typer.Exit(EXIT_PIPE) from None
    except SystemExit as exc:
        if rich_silenced(before, exc):
            raise typer.Exit(EXIT_PIPE) from None
        raise


def quiet_after_closed_output() -> None:
    """After the reader of stdout went away: send what is still buffered for stdout (and stderr, if it is the
    closed pipe) to /dev/null, so that the flush at exit neither fails nor prints "Exception ignored"."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):
            try:
                fd = stream.fileno()
                devnull = os.open(os.devnull, os.O_WRONLY)
                try:
                    os.dup2(devnull, fd)
                finally:
                    os.close(devnull)
            except (OSError, ValueError, AttributeError):
                pass


def guarded(fn: Callable[..., Outcome | None]) -> Callable[..., None]:
    """Run a command; map its outcome, cfabs errors, Ctrl-C and unexpected exceptions to exit codes."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        ctx = kwargs.pop(_CTX, None)
        if not gc.isenabled():  # the console script starts with gc off (main): start-up objects stay, never scanned
            gc.freeze()
            gc.enable()
        try:
            with signals_as_interrupts(), closed_output_exits():
                outcome = fn(*args, **kwargs)
        except (TyperException, typer.Exit, typer.Abort, SystemExit):  # usage errors: typer reports them (exit 2)
            raise
        except KeyboardInterrupt as exc:
            name = signal.Signals(getattr(exc, "signum", signal.SIGINT)).name
            print(f"interrupted ({name}); {interrupted_note()}", file=sys.stderr)
            raise typer.Exit(interrupt_code(exc)) from None
        except CfabsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise typer.Exit(exit_code(exc)) from None
        except Exception:  # noqa: BLE001 - a bug must never read as "a condition fails" (exit 1)
            raise_internal(ctx)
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


#: pydantic scans every installed package's entry points for plugins when it builds its first validator
#: (tens of ms per process); the ``cfabs`` command uses none, unless the user's environment names some
PYDANTIC_PLUGINS_ENV = "PYDANTIC_DISABLE_PLUGINS"
#: the values of PYDANTIC_PLUGINS_ENV with which pydantic loads no plugin at all
PLUGINS_OFF = ("__all__", "1", "true")
PLUGIN_LOADER = "pydantic.plugin._loader"


def plugin_loader_stand_in() -> ModuleType | None:
    """With pydantic's plugins off, stand in for its plugin loader module (returned; None when not installed).

    pydantic calls ``pydantic.plugin._loader.get_plugins()`` for every validator it builds; with plugins
    off that returns nothing, but importing the module imports importlib.metadata (about 17 ms of a
    0.3 s start). The stand-in's ``get_plugins()`` returns () while the variable says off; anything
    else (the variable changed, another attribute) imports the real module, which then replaces it.
    """
    if os.environ.get(PYDANTIC_PLUGINS_ENV) not in PLUGINS_OFF or PLUGIN_LOADER in sys.modules:
        return None
    stand_in = ModuleType(PLUGIN_LOADER, "cfabs' stand-in for pydantic's plugin loader while plugins are off")

    def real() -> ModuleType:
        if sys.modules.get(PLUGIN_LOADER) is stand_in:
            del sys.modules[PLUGIN_LOADER]
        return importlib.import_module(PLUGIN_LOADER)

    def get_plugins() -> Any:
        if os.environ.get(PYDANTIC_PLUGINS_ENV) in PLUGINS_OFF:
            return ()
        return real().get_plugins()

    def other(name: str) -> Any:  # PEP 562: a module's __getattr__; dunders (the import system asks __path__) are absent
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(real(), name)

    stand_in.__dict__.update(get_plugins=get_plugins, __getattr__=other)
    sys.modules[PLUGIN_LOADER] = stand_in
    return stand_in


def main() -> None:
    """Console-script entry point (pydantic plugins off unless ``PYDANTIC_DISABLE_PLUGINS`` is set).

    Importing a command allocates much and frees little, so the cyclic garbage collector is off until the
    command runs (``guarded`` then freezes what start-up made and turns it on): about 10% of a start.
    With the plugins off, :func:`plugin_loader_stand_in` spares the import of importlib.metadata.
    """
    os.environ.setdefault(PYDANTIC_PLUGINS_ENV, "__all__")
    plugin_loader_stand_in()
    gc.disable()
    app()
