"""README.md's and docs/reference.md's commands run as printed: every ``$ cfabs ...`` line of their ```text/```sh
blocks, in a copy of the repository (README first, so the reference may use what its walkthrough built).

Each line runs with the console script of this interpreter's environment (``.venv/bin/cfabs``) at
160 columns; its exit code must be the one the line states (``# exit N``, else 0), and every number
of the sample output printed under it must appear in the real output within its printed precision
(``0.0083`` matches 0.00830472, ``99.170%`` matches 99.1703%). ```yaml blocks whose first line is
``# NAME.yaml`` are written to that file first; README's ```python blocks run (exit 0) after the command block
before them. Blocks that certify case study 1, synthesize or simulate take minutes on two cores and are marked
slow, except the six-room walkthrough (seconds).
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import REPO

CFABS = Path(sys.executable).parent / "cfabs"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", flags=re.M | re.S)
NUMBER = re.compile(r"(?<![\w.])-?\d[\d,]*(?:\.\d+)?(?:e[-+]?\d+)?")
#: sample lines whose figures depend on the machine (cores, RAM, timings) or name files
MACHINE = re.compile(r"worker\(s\)|peak memory estimate|wrote |written to|\d s\b|/s\b")
SLOW = ("certify specs/case1", "case1-certified", "synthesize", "simulate", "case1-small-noise")
FAST = "building-6"  # the README's walkthrough: every command of it takes seconds
DOCS = ("README.md", "docs/reference.md")


@dataclass
class Command:
    line: str
    args: list[str]
    exit_code: int
    sample: list[str] = field(default_factory=list)


@dataclass
class Block:
    index: int
    files: dict[str, str]
    commands: list[Command]
    doc: str = "README.md"
    python: list[str] = field(default_factory=list)  # README's python blocks that follow it

    @property
    def slow(self) -> bool:
        if all(FAST in c.line for c in self.commands):
            return False
        return any(s in c.line for c in self.commands for s in SLOW)


def readme_blocks() -> list[Block]:
    blocks: list[Block] = []
    for doc in DOCS:
        blocks += _blocks(doc, len(blocks))
    return blocks


def _blocks(doc: str, start: int) -> list[Block]:
    text = (REPO / doc).read_text()
    blocks: list[Block] = []
    files: dict[str, str] = {}
    for k, m in enumerate(FENCE.finditer(text), start=start):
        lang, body = m.group(1), m.group(2)
        first = body.splitlines()[0] if body else ""
        if lang == "yaml" and (f := re.match(r"# (\S+\.yaml)", first)):
            files[f.group(1)] = body
            continue
        if lang == "python" and doc == "README.md" and blocks:
            blocks[-1].python.append(body)
            continue
        if lang not in ("text", "sh") or "$ cfabs " not in body:
            continue
        cmds: list[Command] = []
        for line in body.splitlines():
            if line.startswith("$ cfabs "):
                cmd, _, comment = line[2:].partition("#")
                code = re.search(r"exit (\d+)", comment)
                cmds.append(Command(line, shlex.split(cmd)[1:], int(code.group(1)) if code else 0))
            elif cmds:
                cmds[-1].sample.append(line)
        blocks.append(Block(k, files, cmds, doc))
        files = {}
    return blocks


def figures(lines: list[str]) -> list[str]:
    out = []
    for line in lines:
        if not MACHINE.search(line):
            out += [n.rstrip(",") for n in NUMBER.findall(line)]
    return out


def close_enough(printed: str, values: list[float]) -> bool:
    """Some value rounds to ``printed`` at its printed precision (half a unit of its last digit, plus 1e-12 relative)."""
    s = printed.replace(",", "")
    mant, _, exp = s.lower().partition("e")
    decimals = len(mant.split(".")[1]) if "." in mant else 0
    unit = 10.0 ** (-decimals + (int(exp) if exp else 0))
    target = float(s)
    return any(abs(v - target) <= 0.5 * unit * (1 + 1e-9) + 1e-12 * abs(target) for v in values)


@pytest.fixture(scope="module")
def repo_copy(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    for name in ("specs", "docs"):
        shutil.copytree(REPO / name, d / name)
    return d


BLOCKS = readme_blocks()


def test_readme_has_the_command_blocks():
    names = {c.args[0] for b in BLOCKS for c in b.commands}
    assert {"check", "lift", "certify", "abstract", "bound", "synthesize", "simulate", "init"} <= names
    assert all(c.sample or c.args[0] in ("abstract", "certify", "check") for b in BLOCKS for c in b.commands
               if c.exit_code == 0 and c.args[0] in ("lift", "bound", "simulate"))


@pytest.mark.parametrize("block", [pytest.param(b, id=f"{b.doc.split('/')[-1][:-3]}{b.index}-{b.commands[0].args[0]}",
                                                marks=[pytest.mark.slow] if b.slow else []) for b in BLOCKS])
def test_readme_block_runs_as_printed(block, repo_copy):
    for name, text in block.files.items():
        (repo_copy / name).write_text(text)
    env = {**os.environ, "COLUMNS": "160", "NO_COLOR": "1"}
    for cmd in block.commands:
        res = subprocess.run([str(CFABS), *cmd.args], cwd=repo_copy, env=env, capture_output=True, text=True, timeout=600)
        assert res.returncode == cmd.exit_code, f"{cmd.line}: exit {res.returncode}\n{res.stdout}\n{res.stderr}"
        shown = [float(n.replace(",", "")) for n in NUMBER.findall(res.stdout)]
        missing = [f for f in figures(cmd.sample) if not close_enough(f, shown)]
        assert not missing, f"{cmd.line}: {block.doc} shows {missing}, not in the output:\n{res.stdout}"
    for code in block.python:
        res = subprocess.run([sys.executable, "-c", code], cwd=repo_copy, env=env, capture_output=True, text=True,
                             timeout=600)
        assert res.returncode == 0, f"{block.doc}'s python block after {block.commands[-1].line}:\n{res.stderr}"
