"""Benchmark: `cfabs check` (load + lift + every condition) on the shipped specs, and start-up.

Run: .venv/bin/python bench/bench_check.py   (or `make bench`)
Prints one line per spec: best and median wall time over repeats, and the machine.
Target (issue 2): the 500-node spec in under 5 s on the 2-core machine.
Start-up (issue 16), whole processes, best of 5, as ratios to `python -c "import numpy, pydantic, yaml"`:
`cfabs check specs/case1-unstabilizable.yaml` ≤ 2×, `cfabs --help` ≤ 1.5×, and `cfabs check` of 100 specs
in one process ≤ 3× the time of one (the commands take turns; best of 5 rounds). cfabs' bytecode is compiled first (as ``pip install`` does), so that
no run compiles sources (``PYTHONDONTWRITEBYTECODE`` would otherwise make every process compile cfabs).
"""

from __future__ import annotations

import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cfabs  # noqa: E402

SPECS = ["motivating-example", "case1-unstabilizable", "traffic-ring-50", "nonlinear-complete-500"]


def machine() -> str:
    try:
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or "unknown CPU"
    cores = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip() or "?"
    return f"{model}, {cores} cores, Python {platform.python_version()}"


def measured_run(args: list[str], cwd: Path | None = None, timeout: float | None = None, *,
                 merged: bool = False) -> dict[str, Any]:
    """Run a command to its end (killed after ``timeout`` s): exit code, wall and CPU seconds and peak RSS (MiB) of
    the process itself (``os.wait4``), its stdout and stderr (``merged``: stderr into stdout, in the order written).
    Shared by the benches that time whole processes."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as fo, tempfile.TemporaryFile("w+") as fe:
        p = subprocess.Popen(args, cwd=cwd, stdout=fo, stderr=subprocess.STDOUT if merged else fe, text=True)
        timer = threading.Timer(timeout, p.kill) if timeout else None
        if timer:
            timer.start()
        _, status, ru = os.wait4(p.pid, 0)
        if timer:
            timer.cancel()
        p.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        fo.seek(0)
        fe.seek(0)
        out, err = fo.read(), fe.read()
    return {"rc": p.returncode, "wall_s": round(wall, 3), "cpu_s": round(ru.ru_utime + ru.ru_stime, 3),
            "rss_mib": round(ru.ru_maxrss / 1024, 1), "stdout": out, "stderr": err}


def main(repeats: int = 5) -> None:
    print(f"machine: {machine()}")
    print(f"{'spec':28s} {'subsystems':>10s} {'best s':>8s} {'median s':>9s}  verdict")
    for name in SPECS:
        path = ROOT / "specs" / f"{name}.yaml"
        times = []
        verdict = ""
        for _ in range(repeats):
            t0 = time.perf_counter()
            report = cfabs.check(cfabs.load_spec(path))
            times.append(time.perf_counter() - t0)
            verdict = report.verdict
        print(f"{name:28s} {report.lifted.N:10d} {min(times):8.3f} {statistics.median(times):9.3f}  {verdict}")


def _times(argv: list[str]) -> tuple[float, float]:
    """Wall and CPU (user + system) seconds of one whole process."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(argv, capture_output=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def startup(repeats: int = 5) -> None:
    """Whole-process times of the commands a CI job runs, against importing cfabs' own dependencies.

    The commands take turns (one round runs each once), so that a burst of load on a shared machine
    slows all of them alike; each figure is the best of ``repeats`` rounds, wall clock (the targets)
    and CPU time (less sensitive to other jobs).
    """
    cli = str(Path(sys.executable).with_name("cfabs"))
    spec = "specs/case1-unstabilizable.yaml"
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "cfabs")], check=True)
    runs = {"base": [sys.executable, "-c", "import numpy, pydantic, yaml"], "one": [cli, "check", spec],
            "help": [cli, "--help"], "hundred": [cli, "check", *([spec] * 100)]}
    best = {k: (float("inf"), float("inf")) for k in runs}
    for _ in range(repeats):
        for k, argv in runs.items():
            wall, cpu = _times(argv)
            best[k] = (min(best[k][0], wall), min(best[k][1], cpu))
    (base, base_c), (one, one_c), (helps, help_c), (hundred, hundred_c) = (best[k] for k in runs)
    print(f"start-up (best of {repeats} rounds; wall, and CPU in brackets): import numpy, pydantic, yaml "
          f"{base:.3f} s ({base_c:.3f} s)")
    print(f"  cfabs check {spec}: {one:.3f} s = {one / base:.2f}x ({one_c / base_c:.2f}x) (target <= 2x)")
    print(f"  cfabs --help: {helps:.3f} s = {helps / base:.2f}x ({help_c / base_c:.2f}x) (target <= 1.5x)")
    print(f"  cfabs check of 100 specs in one process: {hundred:.3f} s = {hundred / one:.2f}x one "
          f"({hundred_c / one_c:.2f}x) (target <= 3x)")


if __name__ == "__main__":
    main()
    startup()
