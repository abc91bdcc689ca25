"""ARCH-COMP stochastic benchmarks that cfabs can express (specs/arch/*.yaml; docs/arch-comp.md).

Usage::

    .venv/bin/python bench/bench_arch.py [--cases a,b] [--workers 2] [--json-out FILE] [--keep DIR]

For each spec, through the command line (each command its own process, as a user runs it):

1. ``cfabs certify SPEC --out cert.yaml`` (every shipped spec has no certificate): status, eq. (3.4) bound,
   seconds;
2. ``cfabs abstract`` of the certified spec (or of the spec itself when certify finds none) into a lattice
   directory;
3. ``cfabs synthesize`` for the benchmark's property (safety or reach-avoid, the horizon the source states;
   ``--horizon inf`` where the source is infinite-horizon reach-avoid) twice: with ``--epsilon 0
   --no-guarantee`` (the abstract value on the benchmark's own boxes, the figure comparable with the other
   tools' MDP values) and with the default route (boxes shrunk by the sure error envelope, else by ε): the
   abstract value at the spec's initial state on the shrunk boxes, the concrete guarantee it reports
   (lower bound, vacuous or not), the closed-loop exit mass.

Each command's wall and CPU seconds and peak RSS come from ``os.wait4`` (the process itself; the abstract
workers are separate processes, their RSS is not in the figure). Writes a JSON result file
(``--json-out``, default ``$TMPDIR/bench_arch.json``) and prints a markdown table. The grids are the
sources' (only BAS 4-D variant 1 chooses its own, see its header); the whole run takes about 2-3 minutes on
2 cores. The load average is recorded before and after.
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
CFABS = str(Path(sys.executable).with_name("cfabs"))
# Safe boxes are the benchmark's sets, not [-inf, inf]: synthesize shrinks them by the error envelope (or ε), so
# the concrete guarantee is about the benchmark's set; leaving the state set (the sink) is failure in every objective.

# name -> spec, the property runs (label, synthesize arguments), what the source asks
CASES: dict[str, dict[str, Any]] = {
    "integrator-chain-2d": {
        "spec": "integrator-chain-2d.yaml",
        "runs": [
            ("reach [-8,8]² by k ≤ 5, in X (IMPaCT IC_reach)", ["--reach", "[[-8,8],[-8,8]]"]),
            ("x(5) in [-8,8]², in [-10,10]² for k < 5 (SReachTools, Julia)",
             ["--objective", "terminal-reach-avoid", "--reach", "[[-8,8],[-8,8]]", "--safe", "[[-10,10],[-10,10]]"]),
            ("safe in [-10,10]² for 5 steps (IMPaCT IC_safe)", ["--safe", "[[-10,10],[-10,10]]"]),
        ],
    },
    "bas-4d-v1": {
        "spec": "bas-4d-v1.yaml",
        "runs": [("x1, x2 in [19.5,20.5] for 6 steps", ["--safe", "[[19.5,20.5],[19.5,20.5],[-inf,inf],[-inf,inf]]"])],
    },
    "bas-4d-v2": {
        "spec": "bas-4d-v2.yaml",
        "runs": [("safe in IMPaCT's cells [18.75,21.25]²x[29.5,36.5]² for 6 steps", ["--safe", "[[18.75,21.25],[18.75,21.25],[29.5,36.5],[29.5,36.5]]"])],
    },
    "bas-7d": {
        "spec": "bas-7d.yaml",
        "runs": [("safe in IMPaCT's cells ([-0.525,0.525]² x [-0.75,0.75]⁵) for 6 steps",
                  ["--safe", {"x1": [[-0.525, 0.525]], "x2": [[-0.525, 0.525]], "*": [[-0.75, 0.75]]}])],
    },
    "anaesthesia-3d": {
        "spec": "anaesthesia-3d.yaml",
        "runs": [("reach [4,6]x[8,10]² by k ≤ 10, in X", ["--reach", "[[4,6],[8,10],[8,10]]"])],
    },
    "package-delivery-2d": {
        "spec": "package-delivery-2d.yaml",
        "runs": [
            ("p1: reach [5,6]x[-1,1] avoiding [0,1]x[-5,1], T = inf",
             ["--reach", "[[5,6],[-1,1]]", "--avoid", "[[0,1],[-5,1]]", "--horizon", "inf"]),
            ("p3: reach [-4,-2]x[-4,-3] avoiding [0,1]x[-5,1], T = inf",
             ["--reach", "[[-4,-2],[-4,-3]]", "--avoid", "[[0,1],[-5,1]]", "--horizon", "inf"]),
        ],
    },
    "patrol-robot-2d": {
        "spec": "patrol-robot-2d.yaml",
        "runs": [("reach [5,8]² avoiding [-1.5,1.5]², T = inf",
                  ["--reach", "[[5,8],[5,8]]", "--avoid", "[[-1.5,1.5],[-1.5,1.5]]", "--horizon", "inf"])],
    },
}


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def run_timed(args: list[str], cwd: Path) -> dict[str, Any]:
    """:func:`bench_check.measured_run` with the stderr tail kept for the results file."""
    r = measured_run(args, cwd)
    r["stderr"] = r["stderr"][-2000:]
    return r


def _json(res: dict[str, Any]) -> dict[str, Any]:
    try:
        return json.loads(res["stdout"])
    except (json.JSONDecodeError, KeyError):
        return {}


def run_case(name: str, workers: int, work: Path) -> dict[str, Any]:
    case = CASES[name]
    spec = ROOT / "specs" / "arch" / case["spec"]
    d = work / name
    d.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"case": name, "spec": f"specs/arch/{case['spec']}", "load_before": _load()}

    cert = run_timed([CFABS, "certify", str(spec), "--out", "cert.yaml", "--json", "--force"], d)
    cj = _json(cert)
    out["certify"] = {"rc": cert["rc"], "status": cj.get("status"), "bound": cj.get("bound"),
                      **{k: cert[k] for k in ("wall_s", "cpu_s", "rss_mib")}}
    used = d / "cert.yaml" if cert["rc"] == 0 else spec
    out["abstracted"] = "certified spec" if cert["rc"] == 0 else "spec (no certificate)"

    ab = run_timed([CFABS, "abstract", str(used), "--out", "mdps", "--format", "lattice", "-j", str(workers),
                    "--force", "--json"], d)
    aj = _json(ab)
    man = aj.get("manifest", aj)
    out["abstract"] = {"rc": ab["rc"], "entries": man.get("entries"), "bytes": man.get("bytes"),
                       "shapes": [s.get("shape") for s in man.get("subsystems", [])] if isinstance(man, dict) else None,
                       **{k: ab[k] for k in ("wall_s", "cpu_s", "rss_mib")}}
    if ab["rc"] != 0:
        out["abstract"]["stderr"] = ab["stderr"]
    out["runs"] = []
    for k, (label, args) in enumerate(case["runs"]):
        extra = []
        for x in args:  # a mapping of subsystem names to boxes goes to --safe/--reach as a JSON file
            if isinstance(x, dict):
                f = d / f"boxes-{k}.json"
                f.write_text(json.dumps(x))
                x = str(f)
            extra.append(x)
        raw = run_timed([CFABS, "synthesize", str(used), "--mdps", "mdps", "--out", "pol0", "--force", "--json",
                         "--epsilon", "0", "--no-guarantee", *extra], d)
        sy = run_timed([CFABS, "synthesize", str(used), "--mdps", "mdps", "--out", "pol", "--force", "--json",
                        *extra], d)
        sj = _json(sy)
        g = sj.get("guarantee") or {}
        r = {"property": label, "args": args, "rc": sy["rc"],
             "abstract_value_eps0": (_json(raw).get("network") or {}).get("value"),
             "abstract_value": (sj.get("network") or {}).get("value"),
             "guarantee_lower": g.get("lower"), "guarantee_vacuous": g.get("vacuous"), "route": g.get("route"),
             "closed_loop_exit": g.get("closed_loop_exit"), "theorem_bound": g.get("theorem_bound"),
             "shrink": g.get("shrink"), "iterations": (sj.get("infinite_horizon") or {}).get("iterations"),
             "eps0_s": {k: raw[k] for k in ("wall_s", "cpu_s", "rss_mib")},
             **{k: sy[k] for k in ("wall_s", "cpu_s", "rss_mib")}}
        if not sj:
            r["stderr"] = sy["stderr"]
        out["runs"].append(r)
    out["load_after"] = _load()
    return out


def _f(x: Any, nd: int = 4) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.{nd}g}" if abs(x) < 1e-3 and x != 0 else f"{x:.{nd}f}"
    return str(x)


def table(results: list[dict[str, Any]]) -> str:
    rows = ["| benchmark | property | certify | abstract | abstract value at x0 (ε = 0) | abstract value, shrunk boxes | "
            "concrete guarantee | synthesize (guarantee run) | load |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        c, a = r["certify"], r["abstract"]
        cert = f"{c['status']} (bound {_f(c['bound'], 3)}), {c['wall_s']:.1f} s" if c["rc"] == 0 else \
            f"{c['status'] or 'rc ' + str(c['rc'])}, {c['wall_s']:.1f} s"
        ab = f"{a['wall_s']:.1f} s wall / {a['cpu_s']:.1f} s CPU, {a['rss_mib']:.0f} MiB" if a["rc"] == 0 else \
            f"failed (rc {a['rc']})"
        for s in r["runs"]:
            if s["guarantee_lower"] is None:
                gtxt = "none"
            elif s["guarantee_vacuous"]:
                gtxt = f"vacuous ({s['route']})"
            else:
                gtxt = f"≥ {_f(s['guarantee_lower'])} ({s['route']})"
            rows.append(f"| {r['case']} | {s['property']} | {cert} | {ab} | {_f(s['abstract_value_eps0'], 6)} | "
                        f"{_f(s['abstract_value'], 6)} | {gtxt} | "
                        f"{s['wall_s']:.1f} s wall / {s['cpu_s']:.1f} s CPU, {s['rss_mib']:.0f} MiB (rc {s['rc']}) | "
                        f"{r['load_before']} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--json-out", type=Path, default=Path(tempfile.gettempdir()) / "bench_arch.json")
    ap.add_argument("--keep", type=Path, default=None, help="keep the certified specs, MDPs and policies here")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-arch-")) if a.keep is None else a.keep
    t0 = time.perf_counter()
    results = []
    try:
        for name in a.cases.split(","):
            res = run_case(name, a.workers, work)
            results.append(res)
            print(json.dumps(res), file=sys.stderr, flush=True)
    finally:
        if a.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    doc = {"machine": machine(), "total_s": round(time.perf_counter() - t0, 1), "results": results}
    a.json_out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"machine: {doc['machine']}; total {doc['total_s']} s; load (1, 5, 15 min) before each case in the table\n")
    print(table(results))


if __name__ == "__main__":
    main()
