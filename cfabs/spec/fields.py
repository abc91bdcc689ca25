"""Parsers of spec fields (matrices, boxes, cell widths), used as pydantic "before" validators.

Each accepts only real numbers (never booleans or strings) and raises
``ValueError`` with what was expected and what was found.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .types import FloatArray

#: Integers beyond this magnitude do not fit a float64.
_FLOAT_MAX_INT = 2**1023


def is_number(x: Any) -> bool:
    """A real number (int or float, not bool)."""
    if isinstance(x, bool):
        return False
    return isinstance(x, float) or (isinstance(x, int) and abs(x) < _FLOAT_MAX_INT)


def describe(x: Any) -> str:
    """A short description of ``x`` for messages."""
    if isinstance(x, list):
        return f"a list of length {len(x)}"
    if isinstance(x, dict):
        return f"a mapping with keys {sorted(map(str, x))}"
    return f"{type(x).__name__} {x!r}"


def parse_matrix(v: Any, *, allow_inf: bool = False) -> FloatArray:
    """A number (1x1) or a non-empty rectangular list of rows of numbers."""
    if isinstance(v, np.ndarray):
        arr = np.asarray(v, dtype=float)
        if arr.ndim != 2:
            raise ValueError(f"expected a 2-D matrix, found an array of shape {arr.shape}")
    elif is_number(v):
        arr = np.array([[float(v)]])
    elif isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        widths = {len(r) for r in v}
        if len(widths) != 1:
            raise ValueError(f"rows have different lengths {sorted(widths)}; every row needs the same number of columns")
        for i, row in enumerate(v):
            for j, x in enumerate(row):
                if not is_number(x):
                    raise ValueError(f"entry [{i}][{j}] must be a number, found {describe(x)}")
        arr = np.array(v, dtype=float)
        if arr.size == 0:
            raise ValueError("expected a non-empty matrix, found empty rows")
    else:
        raise ValueError(f"expected a matrix (a number, or a list of rows like [[1.0, 0.0]]), found {describe(v)}")
    if not allow_inf and not np.all(np.isfinite(arr)):
        i, j = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"entries must be finite, found {arr[i, j]} at [{i}][{j}]")
    return arr


def _numbers(v: Any, expected: str) -> FloatArray:
    """A number (length 1) or a non-empty list of numbers, as a 1-D array; else ``expected`` vs what was found."""
    if is_number(v):
        return np.array([float(v)])
    if isinstance(v, list) and v and all(is_number(x) for x in v):
        return np.array(v, dtype=float)
    raise ValueError(f"expected {expected}, found {describe(v)}")


def parse_vector(v: Any) -> FloatArray:
    """A number (length 1) or a non-empty list of finite numbers, as a 1-D array."""
    arr = _numbers(v, "a vector (a number, or a list of numbers like [1.0, 0.0])")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"entries must be finite, found {v}")
    return arr


def parse_box(v: Any, *, closed: bool = False) -> FloatArray:
    """A list of ``[lo, hi]`` pairs, one per dimension, with finite lo < hi (lo <= hi when ``closed``)."""
    if not (isinstance(v, list) and v):
        raise ValueError(f"expected a box: a list of [lo, hi] pairs such as [[0.0, 0.5]], found {describe(v)}")
    for d, pair in enumerate(v):
        if not (isinstance(pair, list) and len(pair) == 2 and all(is_number(x) for x in pair)):
            raise ValueError(f"dimension {d}: expected a pair [lo, hi] of numbers, found {describe(pair)}")
    arr = np.array(v, dtype=float)
    if not np.all(np.isfinite(arr)):
        d = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise ValueError(f"dimension {d}: bounds must be finite, found {v[d]}")
    bad = np.nonzero(arr[:, 0] > arr[:, 1] if closed else arr[:, 0] >= arr[:, 1])[0]
    if bad.size:
        d = int(bad[0])
        raise ValueError(f"dimension {d}: empty or inverted interval [{v[d][0]}, {v[d][1]}]; expected lo {'<=' if closed else '<'} hi")
    return arr


def parse_widths(v: Any) -> FloatArray:
    """A positive finite cell width: a number, or one per dimension."""
    arr = _numbers(v, "a cell width (a number or a list of numbers)")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"cell widths must be positive and finite, found {v}")
    return arr


