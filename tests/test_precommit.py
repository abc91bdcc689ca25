"""The ``cfabs-check`` pre-commit hook (.pre-commit-hooks.yaml): a good spec passes, a bad one fails.

The fast test runs the hook's entry exactly as pre-commit does (files selected by ``files``/``exclude``,
passed as arguments, the environment's ``bin`` on PATH). The slow one runs ``pre-commit try-repo``,
which pip-installs cfabs into a fresh environment (about 60-90 s per run here).
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
GOOD = REPO / "specs" / "traffic-ring-50.yaml"  # every condition holds
BIN = Path(sys.executable).parent
BAD = "version: 1\nname: bad\nM: 1\nhorizon: 3\nepsilon: 0.5\ninitial_state: 0\nsubsystems: []\ncoupling: {G: [[0]]}\n"


def hook() -> dict:
    hooks = yaml.safe_load((REPO / ".pre-commit-hooks.yaml").read_text())
    (h,) = [h for h in hooks if h["id"] == "cfabs-check"]
    return h


@pytest.fixture
def user_repo(tmp_path: Path) -> Path:
    """A user's repository: one good spec, one bad spec, and YAML/other files that are no specs."""
    root = tmp_path / "user"
    (root / "specs").mkdir(parents=True)
    (root / ".github" / "workflows").mkdir(parents=True)
    shutil.copy(GOOD, root / "specs" / "good.yaml")
    (root / "specs" / "bad.yml").write_text(BAD)
    (root / ".pre-commit-config.yaml").write_text("repos: []\n")
    (root / ".github" / "workflows" / "ci.yml").write_text("on: push\njobs: {}\n")
    (root / "notes.txt").write_text("not yaml\n")
    return root


def selected(root: Path, h: dict) -> list[str]:
    """The files pre-commit would pass: ``files`` matches and ``exclude`` does not (on the relative path)."""
    rel = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    return [f for f in rel if re.search(h["files"], f) and not re.search(h.get("exclude", "^$"), f)]


def run_entry(root: Path, h: dict, files: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
    return subprocess.run([*shlex.split(h["entry"]), *h.get("args", []), *files], cwd=root, env=env,
                          capture_output=True, text=True, timeout=120)


def test_hook_definition():
    h = hook()
    assert (h["entry"], h["language"], h["files"]) == ("cfabs check", "python", r"\.ya?ml$")


def test_hook_selects_specs_but_not_other_yaml(user_repo):
    assert selected(user_repo, hook()) == ["specs/bad.yml", "specs/good.yaml"]


def test_entry_as_pre_commit_runs_it(user_repo):
    h = hook()
    good = run_entry(user_repo, h, ["specs/good.yaml"])
    assert good.returncode == 0, good.stderr
    both = run_entry(user_repo, h, selected(user_repo, h))  # pre-commit passes every selected file at once
    assert both.returncode == 2
    assert "specs/bad.yml:7" in both.stderr  # subsystems: [] is on line 7


def _git(root: Path, *args: str) -> None:
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@example.invalid", *args], cwd=root, check=True,
                   capture_output=True)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("git") is None or not (BIN / "pre-commit").exists(), reason="needs git and pre-commit")
def test_pre_commit_try_repo(user_repo, tmp_path):
    _git(user_repo, "init", "-q")
    _git(user_repo, "add", ".")
    _git(user_repo, "commit", "-qm", "specs")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PRE_COMMIT", "GIT_"))}
    env["PRE_COMMIT_HOME"] = str(tmp_path / "pre-commit-home")

    def try_repo(*files: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(BIN / "pre-commit"), "try-repo", str(REPO), "cfabs-check", "--files", *files],
                              cwd=user_repo, env=env, capture_output=True, text=True, timeout=600)

    good = try_repo("specs/good.yaml")
    assert good.returncode == 0, good.stdout + good.stderr
    assert re.search(r"cfabs check\.+Passed", good.stdout)
    bad = try_repo("specs/bad.yml")
    assert bad.returncode == 1, bad.stdout + bad.stderr
    assert re.search(r"cfabs check\.+Failed", bad.stdout) and "exit code: 2" in bad.stdout
