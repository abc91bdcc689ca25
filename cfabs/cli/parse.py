"""String forms of command-line options, parsed into the typed values the library takes."""

from __future__ import annotations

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
            arr = np.linspace(float(a), float(b), int(n))
        else:
            arr = np.array([float(v) for v in values.split(",") if v.strip()])
    except ValueError:
        raise UsageError(f"--sweep {name}: cannot read {values!r}; use start:stop:num or a comma list") from None
    if arr.size == 0 or np.any(~np.isfinite(arr)) or np.any(arr <= 0):
        raise UsageError(f"--sweep {name}: values must be positive and finite, found {values!r}")
    return name, arr
