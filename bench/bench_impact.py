"""Benchmark of cfabs on IMPaCT's own examples: the 2-D robot and the 4-D building (specs/impact-*.yaml).

Usage::

    .venv/bin/python bench/bench_impact.py [--formats lattice,dense] [--cases robot,robot-441-u,robot-1681,robot-1681-u,bas]
        [--workers 2] [--repeat 3] [--synthesize] [--out-dir /tmp] [--isolate] [--impact DIR] [--impact-timeout S]

``robot-441-u`` is the 441-state robot without the disturbance and without the avoid set
(bench/specs/impact-robot-2d-441-u.yaml, IMPaCT's ex_2Drobot-R-U). ``robot-1681-u`` is the 1681-state grid without the disturbance (specs/arch/patrol-robot-2d.yaml, IMPaCT's
ex_2Drobot-RA-U and ARCH-COMP25 PR_minimal). ``robot-1681`` is the robot on IMPaCT's fine grid (bench/specs/impact-robot-2d-1681.yaml: 1681 states,
441 inputs, 11 disturbance values; lattice format only, the dense file would be 110 GB). ``--isolate`` runs
every (case, format) in its own process and adds its wall and CPU seconds and peak RSS (``os.wait4``; the
abstract workers are separate processes). ``--impact DIR`` also runs IMPaCT's compiled examples found in DIR
(executables named as in ``IMPACT_RUNS``, built from Kiguli/IMPaCT with AdaptiveCpp) in the same run, each
with wall, CPU and peak RSS, and the phase times IMPaCT prints.

For each spec and format: ``abstract`` (``write_abstraction``: every probability of the finite MDP,
written to disk with digests), the figure IMPaCT reports for its matrices. With ``--synthesize``
also ``synthesize`` on the written directory (data digests verified): the robot reach-avoid (target
[5, 8]², avoid [-1.5, 1.5]², its 11-value disturbance adversarial), the building safety in its state
set, over the spec's horizon of 10 steps with ε = 0 (the MDP value; no concrete guarantee: neither
spec has a certificate). Seconds are library calls in one process after imports (best of
``--repeat``), so start-up is compared for neither tool. IMPaCT's published figures (0.6 s / 1.58 s
for the robot's matrices) are from its paper on its authors' machine. Outputs are deleted.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench_check import machine, measured_run

ROOT = Path(__file__).resolve().parents[1]

CASES: dict[str, dict[str, Any]] = {
    "robot": {"spec": "impact-robot-2d.yaml", "reach": "[[5, 8], [5, 8]]", "avoid": ["[[-1.5, 1.5], [-1.5, 1.5]]"],
              "task": "reach-avoid, 10 steps"},
    "robot-441-u": {"spec": "../bench/specs/impact-robot-2d-441-u.yaml", "reach": "[[5, 8], [5, 8]]",
                    "avoid": [], "task": "reach (no avoid set, as IMPaCT's R-U), 10 steps, no disturbance",
                    "formats": ["lattice"]},
    "robot-1681": {"spec": "../bench/specs/impact-robot-2d-1681.yaml", "reach": "[[5, 8], [5, 8]]",
                   "avoid": ["[[-1.5, 1.5], [-1.5, 1.5]]"], "task": "reach-avoid, 10 steps", "formats": ["lattice"]},
    "robot-1681-u": {"spec": "arch/patrol-robot-2d.yaml", "reach": "[[5, 8], [5, 8]]",
                     "avoid": ["[[-1.5, 1.5], [-1.5, 1.5]]"], "task": "reach-avoid, 10 steps, no disturbance",
                     "formats": ["lattice"]},
    "bas": {"spec": "impact-bas-4d.yaml", "safe": None, "task": "safety in the state set, 10 steps"},
}

# IMPaCT's examples (Kiguli/IMPaCT examples/..., commit d10670a), compiled into DIR under these names. The robots'
# synthesis call is changed to finiteHorizonReachControllerSorted(true, 10) (10 steps, as cfabs' runs here; the
# shipped examples run infinite-horizon GLPK synthesis: 1549 s for the 1681-state robot in IMPaCT's paper) and
# their transition-matrix HDF5 writes are commented out (the 1681-state robot's would be 2 x 5.9 GB); ex_4DBAS-S
# is as shipped (10-step safety, GLPK). Build: acpp --acpp-targets=omp -O3 EXAMPLE.cpp IMDP.o MDP.o -DARMA_USE_HDF5
# -lnlopt -lhdf5 -lglpk -lgsl -lgslcblas -larmadillo (AdaptiveCpp from IMPaCT's AdaptiveCpp-develop.zip, LLVM 14).
IMPACT_RUNS = {
    "robot-441": "ex_2Drobot-R-U (441 states, 121 inputs, no disturbance; reach [5,8]², 10 steps, sorted)",
    "robot-441-d": "ex_2Drobot-R-D (441 states, 121 inputs, 11 disturbance values; reach [5,8]², 10 steps, sorted)",
    "robot-1681": "ex_2Drobot-RA-U (1681 states, 441 inputs, no disturbance; reach-avoid, 10 steps, sorted)",
    "bas-4d": "ex_4DBAS-S as shipped (1225 states, 4 inputs; 10-step safety, GLPK)",
}


def run_case(name: str, fmt: str, workers: int, repeat: int, out_dir: Path, synth: bool) -> dict[str, Any]:
    from cfabs.control.synthesize import synthesize
    from cfabs.spec import load_spec
    from cfabs.store import write_abstraction

    case = CASES[name]
    spec = load_spec((ROOT / "specs" / case["spec"]).resolve())
    best_abs, best_syn = float("inf"), float("inf")
    info: dict[str, Any] = {}
    for _ in range(repeat):
        d = Path(tempfile.mkdtemp(dir=out_dir, prefix=f"bench-impact-{name}-"))
        try:
            t0 = time.perf_counter()
            res = write_abstraction(spec, d / "m", format=fmt, workers=workers)
            best_abs = min(best_abs, time.perf_counter() - t0)
            sub = res.manifest["subsystems"][0]
            info = {"shape": "x".join(str(s) for s in sub["shape"]), "entries": res.manifest["entries"],
                    "bytes": res.manifest["bytes"]}
            if not synth:
                continue
            t0 = time.perf_counter()
            if "reach" in case:
                syn = synthesize(spec, d / "m", reach=case["reach"], avoid=case["avoid"], epsilon=0.0, guarantee=False)
            else:
                syn = synthesize(spec, d / "m", objective="safety", safe=case["safe"] or _state_set(spec),
                                 epsilon=0.0, guarantee=False)
            best_syn = min(best_syn, time.perf_counter() - t0)
            info["value_at_initial_state"] = round(float(syn.network_value), 6)
            v0 = syn.groups[0].value[0]  # the formats' values compared beyond the initial state (robot: 0 there)
            info["value_max"], info["value_mean"] = round(float(v0.max()), 12), round(float(v0.mean()), 12)
        finally:
            shutil.rmtree(d, ignore_errors=True)
    return {"case": name, "task": case["task"], "format": fmt, "workers": workers, **info,
            "abstract_s": round(best_abs, 3), "synthesize_s": round(best_syn, 3) if synth else None, "repeat": repeat}


def run_impact(name: str, bindir: Path, out_dir: Path, timeout: float | None) -> dict[str, Any]:
    """One IMPaCT example binary, run in a fresh directory (it writes its HDF5 files there)."""
    exe = (bindir / name).resolve()
    d = Path(tempfile.mkdtemp(dir=out_dir, prefix=f"bench-impact-native-{name}-"))
    try:
        r = measured_run([str(exe)], cwd=d, timeout=timeout, merged=True)
    finally:
        shutil.rmtree(d, ignore_errors=True)
    lines = r["stdout"].splitlines()
    phases = [f"{lines[i - 3].strip()[:60]} ... {ln.strip()}" for i, ln in enumerate(lines)
              if ln.startswith("Execution time") and i >= 3]
    return {"tool": "IMPaCT", "case": name, "example": IMPACT_RUNS[name], "rc": r["rc"],
            "killed_after_s": timeout if r["rc"] in (-9, 137) else None, "wall_s": r["wall_s"],
            "cpu_s": r["cpu_s"], "rss_mib": r["rss_mib"], "phases": phases[-12:]}


def _state_set(spec: Any) -> str:
    return json.dumps(spec.subsystems[0].sets.state.tolist())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formats", default="lattice,dense")
    ap.add_argument("--cases", default="robot,bas")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--synthesize", action="store_true", help="also time synthesize on each written directory")
    ap.add_argument("--out-dir", type=Path, default=Path(tempfile.gettempdir()))
    ap.add_argument("--isolate", action="store_true", help="each (case, format) in its own process: + CPU, peak RSS")
    ap.add_argument("--impact", type=Path, default=None, help="directory of IMPaCT's compiled examples (IMPACT_RUNS)")
    ap.add_argument("--impact-cases", default=",".join(IMPACT_RUNS))
    ap.add_argument("--impact-timeout", type=float, default=None, help="kill an IMPaCT run after this many seconds")
    ap.add_argument("--one", nargs=2, metavar=("CASE", "FORMAT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one:
        print(json.dumps(run_case(a.one[0], a.one[1], a.workers, a.repeat, a.out_dir, a.synthesize)), flush=True)
        return
    print(json.dumps({"machine": machine(), "load": " ".join(f"{x:.2f}" for x in os.getloadavg())}))
    for name in a.cases.split(","):
        for fmt in a.formats.split(","):
            if fmt not in CASES[name].get("formats", [fmt]):
                continue
            if not a.isolate:
                print(json.dumps(run_case(name, fmt, a.workers, a.repeat, a.out_dir, a.synthesize)), flush=True)
                continue
            args = [sys.executable, __file__, "--one", name, fmt, "--workers", str(a.workers), "--repeat",
                    str(a.repeat), "--out-dir", str(a.out_dir)] + (["--synthesize"] if a.synthesize else [])
            r = measured_run(args)
            try:
                res = json.loads(r["stdout"].strip().splitlines()[-1])
            except (json.JSONDecodeError, IndexError):
                res = {"case": name, "format": fmt, "error": (r["stdout"] + r["stderr"])[-1500:]}
            res.update({"process_wall_s": r["wall_s"], "process_cpu_s": r["cpu_s"], "process_rss_mib": r["rss_mib"],
                        "load": " ".join(f"{x:.2f}" for x in os.getloadavg())})
            print(json.dumps(res), flush=True)
    if a.impact is not None:
        for name in a.impact_cases.split(","):
            res = run_impact(name, a.impact, a.out_dir, a.impact_timeout)
            res["load"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
            print(json.dumps(res), flush=True)


if __name__ == "__main__":
    main()
