"""Benchmark of the data digests (issue 13): cost of hashing while writing, and of verifying, dense case study 1.

Usage::

    .venv/bin/python bench/bench_verify.py [--spec specs/case1-unstabilizable.yaml] [--format dense]
        [--workers 2] [--out-dir /tmp] [--repeat 1]

Prints the hash rates of sha256 and blake2b on this machine, then (each ``--repeat`` times)
the time to write the MDPs without digests (``write_abstraction(digest=False)``) and with them,
and the time of ``load_abstraction(verify=True)`` with a cold page cache (``/proc/sys/vm/drop_caches``,
root only; the line says when dropping failed, so the read was warm) and warm. The target is
verify ≤ 30% of the write time. Outputs are deleted afterwards.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def hash_rates(nbytes: int = 2**28) -> dict[str, float]:
    buf = os.urandom(2**24) * (nbytes // 2**24)
    out = {}
    for name in ("sha256", "blake2b"):
        t = time.perf_counter()
        hashlib.new(name, buf).hexdigest()
        out[name] = len(buf) / (time.perf_counter() - t) / 1e9
    return out


def drop_caches() -> bool:
    subprocess.run(["sync"], check=False)
    try:
        with open("/proc/sys/vm/drop_caches", "w") as f:
            f.write("3\n")
        return True
    except OSError:
        return False


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", default=str(ROOT / "specs" / "case1-unstabilizable.yaml"))
    ap.add_argument("--format", default="dense")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out-dir", default="/tmp")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()

    from cfabs.store import load_abstraction, write_abstraction

    rates = hash_rates()
    print("hash rates (GB/s, one core): " + ", ".join(f"{k} {v:.2f}" for k, v in rates.items()), flush=True)
    out = Path(args.out_dir) / "cfabs-bench-verify"
    rows = []
    try:
        for rep in range(args.repeat):
            for digest in (False, True):
                shutil.rmtree(out, ignore_errors=True)
                drop_caches()
                t = time.perf_counter()
                r = write_abstraction(args.spec, out, format=args.format, workers=args.workers, digest=digest)
                os.sync()
                secs = time.perf_counter() - t
                size = r.manifest["bytes"]
                print(f"[{rep}] write {'with' if digest else 'without'} digests: {secs:.2f} s "
                      f"({size / 1e9:.2f} GB, io {r.manifest['io']}, {size / secs / 1e9:.2f} GB/s)", flush=True)
                rows.append({"rep": rep, "what": "write", "digest": digest, "seconds": secs, "bytes": size})
            write_s = rows[-1]["seconds"]
            for label in ("cold", "warm"):
                dropped = drop_caches() if label == "cold" else False
                state = label if label == "warm" or dropped else "warm (drop_caches failed)"
                t = time.perf_counter()
                ab = load_abstraction(out, verify=True)
                secs = time.perf_counter() - t
                assert ab.verified
                print(f"[{rep}] verify, {state} cache: {secs:.2f} s = {100 * secs / write_s:.0f}% of the write "
                      f"with digests ({size / secs / 1e9:.2f} GB/s)", flush=True)
                rows.append({"rep": rep, "what": "verify", "cache": state, "seconds": secs, "bytes": size,
                             "percent_of_write": 100 * secs / write_s})
    finally:
        shutil.rmtree(out, ignore_errors=True)
    print(json.dumps({"hash_rates_GBps": rates, "workers": args.workers, "rows": rows}))


if __name__ == "__main__":
    main()
