"""Hostile command lines (issue 13): bad option values exit 2 naming the option; signals; --version; --debug."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers_bound import exit_spec
from helpers_cli import invoke

import cfabs
from cfabs.cli import bound as bound_cmd
from cfabs.cli.main import app, interrupt_code

SPEC = Path(__file__).resolve().parents[1] / "specs" / "motivating-example.yaml"


@pytest.mark.parametrize("args,option", [
    (("bound", SPEC, "--eps", "-1"), "--eps"),
    (("bound", SPEC, "--eps", "nan"), "--eps"),
    (("bound", SPEC, "--horizon", "0"), "--horizon"),
    (("bound", SPEC, "--sweep", "delta=0.001:0.1:100000"), "--sweep"),
    (("bound", SPEC, "--sweep", "delta=0.001:0.1:1000000000000000"), "--sweep"),
    (("bound", SPEC, "--sweep", "delta=0.001:0.1:200", "--sweep", "eps=0.1:1:200"), "--sweep"),
    (("abstract", SPEC, "--workers", "0", "--out", "OUT"), "--workers"),
    (("abstract", SPEC, "--max-memory", "foo", "--out", "OUT"), "--max-memory"),
    (("abstract", SPEC, "--max-memory", "-5G", "--out", "OUT"), "--max-memory"),
    (("abstract", SPEC, "--cutoff", "-1", "--format", "sparse", "--out", "OUT"), "--cutoff"),
    (("abstract", SPEC, "--cutoff", "1.5", "--format", "sparse", "--out", "OUT"), "--cutoff"),
    (("simulate", SPEC, "--runs", "0"), "--runs"),
    (("simulate", SPEC, "--eps", "-1"), "--eps"),
    (("simulate", SPEC, "--horizon", "0"), "--horizon"),
    (("synthesize", SPEC, "--mdps", "MDPS", "--safe", "[0,1]", "--horizon", "0"), "--horizon"),
    (("synthesize", SPEC, "--mdps", "MDPS", "--safe", "[0,1]", "--max-memory", "x"), "--max-memory"),
])
def test_bad_option_values_exit_2_naming_the_option(runner, tmp_path, args, option):
    (tmp_path / "MDPS").mkdir()
    args = tuple(str(tmp_path / a) if a in ("OUT", "MDPS") else a for a in args)
    res = invoke(runner, *args)
    assert res.exit_code == 2, res.stdout
    assert option in res.stderr
    assert not (tmp_path / "OUT").exists()


def test_version(runner):
    res = invoke(runner, "--version")
    assert res.exit_code == 0 and res.stdout.strip() == f"cfabs {cfabs.__version__}"


def test_internal_error_is_70_with_traceback_only_under_debug(runner, monkeypatch):
    def boom(*a, **k):
        raise ZeroDivisionError("synthetic bug")
    monkeypatch.setattr(bound_cmd, "check", boom)
    res = invoke(runner, "bound", SPEC)
    assert res.exit_code == 70
    assert "internal error: ZeroDivisionError: synthetic bug; please report it" in res.stderr
    assert "Traceback" not in res.stderr
    res = invoke(runner, "--debug", "bound", SPEC)
    assert res.exit_code == 70 and "Traceback" in res.stderr


def test_interrupt_code():
    assert interrupt_code(KeyboardInterrupt()) == 130
    from cfabs.cli.main import Interrupted
    assert interrupt_code(Interrupted(signal.SIGTERM)) == 143
    assert interrupt_code(Interrupted(signal.SIGHUP)) == 129
    assert app is not None


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_signal_during_abstract_leaves_nothing_and_exits_128_plus_n(tmp_path, sig):
    spec = tmp_path / "s.yaml"
    spec.write_text(exit_spec(delta=0.0002, sigma=0.01))  # 10⁴ states: many seconds of sparse output
    out = tmp_path / "m"
    cmd = [sys.executable, "-c", "from cfabs.cli import main; main()", "abstract", str(spec), "--out", str(out),
           "--format", "sparse", "--cutoff", "1e-12", "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".m.tmp-*")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.3)
    if proc.poll() is not None or out.exists():
        proc.wait(timeout=60)
        pytest.skip(f"the job ended (exit {proc.returncode}) before the signal could be sent")
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err
    assert "interrupted" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.yaml"]
    # no worker process is left behind
    leftover = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split()
    assert [p for p in leftover if int(p) != os.getpid()] == []
