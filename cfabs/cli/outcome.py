"""What a command reports back to ``cfabs.cli.main``, which alone turns it into an exit code."""

from __future__ import annotations

from enum import Enum


class Outcome(Enum):
    """The result of a command: everything holds, something fails (or is inconclusive), or an input is invalid."""

    OK = "ok"
    FAILS = "fails"
    INVALID = "invalid"

    @classmethod
    def of(cls, holds: bool) -> Outcome:
        """OK when ``holds``, else FAILS."""
        return cls.OK if holds else cls.FAILS
