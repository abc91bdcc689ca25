"""Pydantic validation errors as located spec issues (YAML path, line:column, hints for unknown keys)."""

from __future__ import annotations

import difflib
from typing import Any

from pydantic import ValidationError

from ..errors import SpecIssue
from .model import (
    Certificate,
    Coupling,
    Disturbance,
    DisturbancePoints,
    Grid,
    InputPoints,
    Network,
    Nonlinear,
    Sets,
    SpecModel,
    Subsystem,
)
from .yaml_source import SourceMap, format_path


def _yaml_loc(loc: tuple[Any, ...], data: Any) -> tuple[Any, ...]:
    """``loc`` without pydantic's union-branch tags (``int``, ``list[float]``, ``InputPoints``), which are no YAML keys."""
    out: list[Any] = []
    node = data
    for part in loc:
        if (isinstance(node, dict) and part in node) or (isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node)):
            out.append(part)
            node = node[part]
    return tuple(out)


def _explained_elsewhere(err: Any, loc: tuple[Any, ...], errors: list[Any], data: Any) -> bool:
    """A branch of a union whose problem another error explains: the numpy branch (e.g. ``grid.input``) next to
    any other, or a scalar branch given a list next to an error inside that list (e.g. ``network.mu[1]``)."""
    kind = err["type"]
    numpy_branch = kind == "is_instance_of"
    if not (numpy_branch or (kind.endswith("_type") and isinstance(err.get("input"), (list, dict)))):
        return False
    for e in errors:
        other = _yaml_loc(tuple(e["loc"]), data)
        if e is not err and other[:len(loc)] == loc and (numpy_branch or len(other) > len(loc)):
            return True
    return False


def pydantic_issues(exc: ValidationError, data: Any, smap: SourceMap) -> list[SpecIssue]:
    """One located :class:`SpecIssue` per pydantic error, with YAML paths and hints for unknown keys."""
    issues = []
    errors = exc.errors()
    for err in errors:
        loc = tuple(err["loc"])
        kind = err["type"]
        loc = _yaml_loc(loc[:-1], data) + loc[-1:] if kind == "missing" else _yaml_loc(loc, data)
        if _explained_elsewhere(err, loc, errors, data):
            continue
        msg = err["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if kind == "extra_forbidden":
            parent = _model_for(loc[:-1], data)
            key = str(loc[-1])
            hint = difflib.get_close_matches(key, parent, n=1, cutoff=0.5) if parent else []
            msg = f"unknown key {key!r}" + (f"; did you mean {hint[0]!r}?" if hint else "")
            if parent:
                msg += f" (allowed: {', '.join(parent)})"
            line, col = smap.locate(loc, key=True)
        elif kind == "missing":
            msg = "required key is missing"
            line, col = smap.locate(loc[:-1])
        else:
            if "input" in err and kind not in ("value_error",) and not isinstance(err["input"], (dict, list)):
                msg += f", found {err['input']!r}"
            line, col = smap.locate(loc)
        issues.append(SpecIssue(format_path(loc), msg, line, col, smap.subject(loc)))
    if not issues:  # never an error without a reason
        issues = [SpecIssue(format_path(_yaml_loc(tuple(e["loc"]), data)), e["msg"], *smap.locate(_yaml_loc(tuple(e["loc"]), data)))
                  for e in errors]
    return issues


_FIELDS: dict[str, list[str]] = {
    "": list(SpecModel.model_fields),
    "subsystems": list(Subsystem.model_fields),
    "nonlinear": list(Nonlinear.model_fields),
    "sets": list(Sets.model_fields),
    "grid": list(Grid.model_fields),
    "certificate": list(Certificate.model_fields),
    "coupling": list(Coupling.model_fields),
    "network": list(Network.model_fields),
    "input": list(InputPoints.model_fields),
    "disturbance": list(Disturbance.model_fields),
}


def _model_for(loc: tuple[Any, ...], data: Any) -> list[str]:
    names = [p for p in loc if isinstance(p, str)]
    if names[-2:] == ["disturbance", "grid"]:  # a mapping there is {points: ...}
        return list(DisturbancePoints.model_fields)
    return _FIELDS.get(names[-1] if names else "", [])
