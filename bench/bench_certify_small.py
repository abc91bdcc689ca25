"""Benchmark (issue 25): `cfabs certify` on three small problems, wall and CPU seconds and the bound.

Run: .venv/bin/python bench/bench_certify_small.py [--repeat R] [--only NAME ...]   (or `make bench`)

Cases (targets on an idle 2-core machine):
  integrator-2d  bench/specs/certify-integrator-2d.yaml, ARCH-COMP's 2-D integrator chain, default method  <= 2 s
  building-6     specs/building-6.yaml with its certificates removed, default method                      <= 10 s
  seven          bench/specs/certify-seven.yaml (7 subsystems, 10 states), --method joint; auto beside it <= 20 s
CPU time is time.process_time() of this process (the SDPs run in it); the load average is printed with
each row, since wall times on a shared machine mean little without it. The minimum over ``--repeat`` runs
is printed (bound and solves are the same in every run: the search is deterministic). ``raw bound`` is the
Eq_25 value before it is clipped to [0, 1] (what the search minimises; the six rooms' bound is clipped).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cfabs  # noqa: E402
from cfabs.certification.search import Method, certify  # noqa: E402

#: name, spec path, method, target seconds (None: reported only)
CASES: list[tuple[str, Path, Method, float | None]] = [
    ("integrator-2d", ROOT / "bench" / "specs" / "certify-integrator-2d.yaml", "auto", 2.0),
    ("building-6", ROOT / "specs" / "building-6.yaml", "auto", 10.0),
    ("seven", ROOT / "bench" / "specs" / "certify-seven.yaml", "joint", 20.0),
    ("seven", ROOT / "bench" / "specs" / "certify-seven.yaml", "auto", None),
]


def stripped(path: Path, tmp: Path) -> Path:
    """``path`` without certificates and network block (as bench_certify.py's ``stripped``)."""
    data = yaml.safe_load(path.read_text())
    for s in data["subsystems"]:
        s.pop("certificate", None)
    data.pop("network", None)
    coupling = data.get("coupling", {})
    if isinstance(coupling.get("G"), dict) and "file" in coupling["G"]:  # a relative .mtx file: make it absolute
        coupling["G"]["file"] = str(path.resolve().parent / coupling["G"]["file"])
    out = tmp / path.name
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1, help="runs per case (the minimum wall time is printed)")
    ap.add_argument("--only", nargs="*", default=None, help="case names to run")
    args = ap.parse_args()
    print(f"cfabs {cfabs.__version__}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    print(f"{'case':14s} {'method':7s} {'wall s':>7s} {'cpu s':>7s} {'load':>5s} {'solves':>7s} {'bound':>10s} "
          f"{'raw bound':>10s} {'target':>7s}  status")
    with tempfile.TemporaryDirectory() as d:
        for name, path, method, target in CASES:
            if args.only and name not in args.only:
                continue
            spec = cfabs.load_spec(stripped(path, Path(d)))
            walls, cpus = [], []
            for _ in range(max(1, args.repeat)):
                load = os.getloadavg()[0]
                t0, c0 = time.perf_counter(), time.process_time()
                res = certify(spec, method=method)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            b = res.bound
            bound = f"{b.bound:10.6f} {b.raw_bound:10.6f}" if b is not None else f"{'-':>10s} {'-':>10s}"
            tgt = "-" if target is None else f"<={target:g}"
            print(f"{name:14s} {method:7s} {min(walls):7.2f} {min(cpus):7.2f} {load:5.2f} {res.solves:7d} {bound} "
                  f"{tgt:>7s}  {res.status}", flush=True)


if __name__ == "__main__":
    main()
