"""docs/controller.md cannot rot: its commands, Python blocks and C example run, in order, on the six-room building.

The page's ``console`` blocks run through the CLI in-process (``cc`` lines need a C compiler), its ``python``
blocks run in one namespace, its ``c`` block is the ``main.c`` the console compiles; the figures the page quotes
(the guarantee, the clipping statement) are compared with what the commands print.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import REPO
from helpers_cli import invoke
from typer.testing import CliRunner

DOC = REPO / "docs" / "controller.md"
BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.M | re.S)


def blocks() -> list[tuple[str, str]]:
    return [(m.group(1), m.group(2)) for m in BLOCK.finditer(DOC.read_text(encoding="utf-8"))]


def test_the_page_has_the_blocks_this_test_runs() -> None:
    kinds = [k for k, _ in blocks()]
    assert kinds.count("python") == 4 and kinds.count("console") == 3 and kinds.count("c") == 1, kinds


def _quoted(after: str) -> str:
    """The indented lines that follow ``after`` in the page, joined (the page quotes printed output so)."""
    text = DOC.read_text(encoding="utf-8")
    tail = text[text.index(after) + len(after):].lstrip("\n")
    lines = []
    for line in tail.splitlines():
        if not line.startswith("    "):
            break
        lines.append(line.strip())
    return " ".join(lines)


def test_every_block_of_the_page_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "specs").mkdir()
    for f in ("building-6.yaml", "building-6-G.mtx"):
        shutil.copy(REPO / "specs" / f, tmp_path / "specs" / f)
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    ns: dict[str, object] = {"__name__": "controller_docs"}
    printed: list[str] = []
    compiled = False
    for kind, body in blocks():
        if kind == "python":
            exec(compile(body, str(DOC), "exec"), ns)  # noqa: S102 - the page's own example code
        elif kind == "c":
            (tmp_path / "main.c").write_text(body)
        elif kind == "console":
            for line in body.splitlines():
                cmd = line.removeprefix("$ ").strip()
                if cmd.startswith("cfabs "):
                    r = invoke(runner, *shlex.split(cmd)[1:])
                    assert r.exit_code == 0, (cmd, r.output)
                    printed.append(r.output)
                elif cmd.startswith("cc "):
                    if shutil.which("cc") is None:
                        continue
                    done = subprocess.run(cmd, shell=True, capture_output=True, text=True, timeout=120)  # noqa: S602
                    assert done.returncode == 0, done.stderr
                    assert re.fullmatch(r"u = -?\d\.\d{3} -?\d\.\d{3}, clip events 0\n", done.stdout), done.stdout
                    compiled = True
    # the figures the page quotes are the printed ones
    quoted = _quoted("`synthesize` prints, among other lines,")
    assert quoted in " ".join(printed[1].split()), quoted
    check = ns["check"]
    assert _quoted("On the building it prints") == check.statement()  # type: ignore[attr-defined]
    assert (tmp_path / "building-6-controller.json").is_file() and (tmp_path / "building-6-controller.h").is_file()
    if shutil.which("cc") is not None:
        assert compiled
    # the standard-library reader used no cfabs: its block imports json and math only
    reader = next(b for k, b in blocks() if k == "python" and "class TableController" in b)
    assert set(re.findall(r"^import (\w+)|^from (\w+)", reader, re.M)) <= {("json", ""), ("math", "")}
