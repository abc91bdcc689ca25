"""String forms of command-line options, parsed into the typed values the library takes."""

from __future__ import annotations

import math
import sys

import numpy as np

from ..errors import UsageError


def parse_size(text: str | int | float, option: str = "--max-memory") -> int:
    """``"12G"``, ``"512MB"``, ``"1.5GiB"``, ``1000000`` -> bytes (binary prefixes), at least 1."""
    if isinstance(text, (int, float)):
        value = float(text)
    else:
        t = text.strip().upper().removesuffix("B").removesuffix("I")
        mult = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
        try:
            value = float(t[:-1]) * mult[t[-1]] if t and t[-1] in mult else float(t)
        except ValueError:
            raise UsageError(f"{option}: cannot read the size {text!r}; expected e.g. 8G, 512M or a number of bytes") from None
    if not value >= 1 or value == float("inf"):
        raise UsageError(f"{option}: expected a positive finite size, found {text!r}")
    return int(value)


def parse_sweep(text: str) -> tuple[str, np.ndarray]:
    """``delta=0.002:0.04:7`` (linspace start:stop:num) or ``eps=0.25,0.5,1`` (a list)."""
    name, sep, values = text.partition("=")
    name = name.strip().lower()
    if not sep or name not in ("delta", "eps"):
        raise UsageError(f"--sweep expects delta=... or eps=..., found {text!r} (e.g. delta=0.002:0.04:7 or eps=0.25,0.5,1)")
    try:
        if ":" in values:
            a, b, n = values.split(":")
            lo, hi, num = float(a), float(b), int(n)
            count = num
            arr = np.linspace(lo, hi, num) if 0 < num <= MAX_SWEEP_POINTS else np.empty(0)
        else:
            arr = np.array([float(v) for v in values.split(",") if v.strip()])
            count = arr.size
    except ValueError:
        raise UsageError(f"--sweep {name}: cannot read {values!r}; use start:stop:num or a comma list") from None
    if count > MAX_SWEEP_POINTS:
        raise UsageError(f"--sweep {name}: {count:,} points, at most {MAX_SWEEP_POINTS:,} are allowed; "
                         "use fewer points (start:stop:num)")
    if arr.size == 0 or np.any(~np.isfinite(arr)) or np.any(arr <= 0):
        raise UsageError(f"--sweep {name}: values must be positive and finite, found {values!r}")
    return name, arr


#: most points one ``--sweep`` (or the product of two) may have
MAX_SWEEP_POINTS = 10_000


def check_number(value: float | int | None, option: str, *, positive: bool = True,
                 below: float | None = None) -> None:
    """``value`` (when given) is finite and > 0 (``positive``) or ≥ 0, and < ``below``; else UsageError naming ``option``."""
    if value is None:
        return
    v = float(value)
    ok = math.isfinite(v) and (v > 0 if positive else v >= 0) and (below is None or v < below)
    if not ok:
        want = ("> 0" if positive else "≥ 0") + ("" if below is None else f" and < {below:g}")
        raise UsageError(f"{option}: expected a finite number {want}, found {value!r}")


def check_count(value: int | None, option: str, minimum: int = 1) -> None:
    """``value`` (when given) is an integer ≥ ``minimum``; else UsageError naming ``option``."""
    if value is not None and int(value) < minimum:
        raise UsageError(f"{option}: expected an integer ≥ {minimum}, found {value}")


def warn_unverified(path: object) -> None:
    """The one line every command prints when ``--no-verify`` skips the digest checks of ``path``."""
    print(f"warning: --no-verify: the data in {path} are UNVERIFIED (not checked against their recorded digests); "
          "every number below derived from them is unverified", file=sys.stderr)
