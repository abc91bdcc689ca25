"""The one CliRunner helper of the CLI tests (the ``runner`` fixture lives in conftest.py)."""

from __future__ import annotations

from typer.testing import CliRunner, Result

from cfabs.cli.main import app


def invoke(runner: CliRunner, *args: object) -> Result:
    """Run ``cfabs ARGS...`` in-process; exceptions propagate (a command never lets one escape)."""
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)
