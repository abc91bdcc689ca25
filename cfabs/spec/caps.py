"""Size caps (:class:`SpecLimits`) checked on the validated model, before anything is expanded or allocated.

Each issue says what the spec would need and which limit it exceeds. Grid
sizes come from box width / cell width, so no grid is built to count its cells.
"""

from __future__ import annotations

import numpy as np

from ..errors import SpecIssue
from .limits import SpecLimits
from .model import InputPoints, SpecModel, Subsystem
from .rules import Issue, cell_counts
from .types import FloatArray
from .yaml_source import Path

_LIFT = "lift the limit with SpecLimits"


def _points(widths: FloatArray, box: FloatArray | None, dims: int) -> float | None:
    """Cells of a grid of ``widths`` over ``box`` (None when shapes do not match: other rules report that)."""
    if box is None or box.shape[0] != dims or widths.size not in (1, dims):
        return None
    return float(np.prod(np.round(cell_counts(np.broadcast_to(widths, (dims,)), box))))


def _input_points(s: Subsystem) -> float | None:
    g = s.grid.input
    if g is None:
        return 1.0
    if isinstance(g, InputPoints):
        return float(g.points.shape[0])
    return _points(g, s.sets.input, s.m)


def grid_issues(k: int, s: Subsystem, internal_set: FloatArray | None, M: int | str, limits: SpecLimits,
                issue: Issue) -> list[SpecIssue]:
    """Grid points of ``subsystems[k]`` (states, representative inputs, internal inputs) against the caps.

    ``internal_set`` is the W_i the internal grid covers (declared or the image of G); it is
    only used for M = 1, where the internal inputs are those of the subsystem itself.
    """
    base: Path = ("subsystems", k, "grid")
    sizes: dict[str, tuple[float | None, int, str]] = {
        "state": (_points(s.grid.state, s.sets.state, s.n), limits.max_grid_cells, "max_grid_cells"),
        "input": (_input_points(s), limits.max_input_points, "max_input_points"),
    }
    if isinstance(s.grid.internal, np.ndarray) and M == 1:
        sizes["internal"] = (_points(s.grid.internal, internal_set, s.p), limits.max_grid_cells, "max_grid_cells")
    out: list[SpecIssue] = []
    for key, (size, cap, name) in sizes.items():
        if size is not None and not size <= cap:
            out.append(issue(base + (key,), f"grid.{key} would have {size:.4g} points, over the limit {name} = {cap:.4g}; "
                                            f"use a coarser cell width or {_LIFT}"))
    return out


def model_cap_issues(model: SpecModel, limits: SpecLimits, issue: Issue) -> list[SpecIssue]:
    """M, max_M, horizon and the number of subsystems against the caps (nothing is expanded yet)."""
    out: list[SpecIssue] = []
    if isinstance(model.M, int) and model.M > limits.max_M:
        out.append(issue(("M",), f"M = {model.M} is over the limit max_M = {limits.max_M} "
                                 f"(choose M <= {limits.max_M} or {_LIFT})"))
    if model.max_M > limits.max_M:
        out.append(issue(("max_M",), f"max_M = {model.max_M} is over the limit max_M = {limits.max_M}; {_LIFT}"))
    if model.horizon > limits.max_horizon:
        out.append(issue(("horizon",), f"horizon = {model.horizon} is over the limit max_horizon = {limits.max_horizon}; {_LIFT}"))
    total = sum(s.count for s in model.subsystems)
    if total > limits.max_subsystems:
        k = max(range(len(model.subsystems)), key=lambda j: model.subsystems[j].count)
        out.append(issue(("subsystems", k, "count"), f"the network would have {total} subsystems after count expansion, over "
                                                     f"the limit max_subsystems = {limits.max_subsystems}; {_LIFT}"))
    return out
