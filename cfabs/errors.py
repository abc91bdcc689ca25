"""The one exception hierarchy of cfabs; each class maps to one exit code in ``cfabs.cli.main``.

Every error raised on purpose is a :class:`CfabsError`, and each subclass also
subclasses the builtin that best describes it (``SpecError`` is a ``ValueError``).
:class:`InputError` and its subclasses mean "invalid input" (exit 2); every other
:class:`CfabsError` means "cannot be done or does not hold" (exit 1).
"""

from __future__ import annotations

from dataclasses import dataclass


class CfabsError(Exception):
    """Base class of every error cfabs raises on purpose."""


@dataclass(frozen=True)
class SpecIssue:
    """One problem found in an input.

    Attributes
    ----------
    path : str
        The YAML path of the offending value, e.g. ``subsystems[0].A`` (or an option name).
    message : str
        What was expected, what was found, and (where possible) a fix.
    line, column : int or None
        1-based position of the offending value in the file.
    subject : str or None
        The name of the subsystem the path is inside (``subsystems[3]`` is ``room4``), when it has one.
    """

    path: str
    message: str
    line: int | None = None
    column: int | None = None
    subject: str | None = None

    def format(self, source: str | None = None) -> str:
        """``file:line:column: path: message (subsystem 'name')``."""
        where = source or "<spec>"
        if self.line is not None:
            where += f":{self.line}:{self.column or 1}"
        loc = f" {self.path}:" if self.path else ""
        if self.subject and repr(self.subject) not in self.message:
            return f"{where}:{loc} {self.message} (subsystem {self.subject!r})"
        return f"{where}:{loc} {self.message}"


class InputError(CfabsError, ValueError):
    """Invalid input (exit 2): carries every :class:`SpecIssue` found, so all are reported at once."""

    def __init__(self, issues: list[SpecIssue] | SpecIssue | str, source: str | None = None):
        if isinstance(issues, str):
            issues = [SpecIssue(path="", message=issues)]
        elif isinstance(issues, SpecIssue):
            issues = [issues]
        self.issues: list[SpecIssue] = list(issues)
        self.source = source
        super().__init__(self.__str__())

    def __str__(self) -> str:
        if len(self.issues) == 1 and self.issues[0].line is None and not self.issues[0].path:
            return (f"{self.source}: " if self.source else "") + self.issues[0].message
        head = f"{len(self.issues)} problem(s) in {self.source or 'spec'}"
        return head + ":\n" + "\n".join("  " + i.format(self.source) for i in self.issues)


class SpecError(InputError):
    """A spec file is malformed or violates a validation rule."""


class LiftingError(SpecError):
    """The M-step lifting cannot be built for this spec (e.g. nonlinear subsystems with M > 1)."""


class ExactGridError(SpecError):
    """``grid.internal: exact`` has no finite lattice for this interconnection (the message says why)."""


class UsageError(InputError):
    """An option or argument value is invalid (``--eps -1``, a bad ``--sweep``, a box that does not parse)."""


class DataError(InputError):
    """An MDP or policy directory does not fit the spec, or fails verification."""


class MissingDependencyError(InputError, ImportError):
    """An optional dependency is needed for what was asked (e.g. matplotlib for ``--plot``)."""


class CertificateError(CfabsError, ValueError):
    """A certificate is missing or does not satisfy its conditions where one is required."""


class AbstractionError(CfabsError, ValueError):
    """A finite MDP cannot be built or written as asked (size, memory, output directory, noise form)."""


class SynthesisError(CfabsError, ValueError):
    """Synthesis or its output cannot be done as asked (output exists, horizon exhausted)."""


class OutputPathError(UsageError, OSError):
    """An output cannot be written where it was asked (exit 2): a read-only file system, no permission, a dangling
    symlink, a parent that is a file, or an existing output without ``--force``. ``filename`` and ``errno`` say which."""

    def __init__(self, message: str, path: object = None, err: int | None = None):
        super().__init__(message)
        self.errno, self.filename = err, None if path is None else str(path)


class OutputExistsError(OutputPathError, FileExistsError):
    """The output exists and ``--force`` was not given (exit 2, for every command that writes one)."""


class OutputError(CfabsError, OSError):
    """Writing an output failed part-way (exit 1): a full disk, an I/O error on a write, an fsync, the final rename
    or the manifest. One line names the path, the error and what was kept; nothing half-written is left."""

    def __init__(self, message: str, path: object = None, err: int | None = None):
        super().__init__(message)
        self.errno, self.filename = err, None if path is None else str(path)

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class InternalError(CfabsError, RuntimeError):
    """A bug: an invariant of cfabs itself does not hold (exit 70)."""
