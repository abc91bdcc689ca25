"""Objectives of synthesis and of the closed-loop exit mass, on one reducer per (MDP, adversary).

A *reducer* (:data:`cfabs.dp.streamed.Reduce`) returns op over the adversary's ŵ of the Q-values of every
(x̂, ν̂): :func:`reducer` takes the implicit lattice DP (:mod:`cfabs.dp.lattice`, no rows) when the MDP is
a lattice-format product-noise :class:`~cfabs.abstraction.mdp.KernelPlan`, else the streamed rows
(:func:`cfabs.dp.streamed.stream_reducer`); the programmes of :mod:`cfabs.dp.streamed` run on either. Box helpers turn
``--reach``/``--avoid``/``--safe`` boxes into abstract cells with the ε-shrinking / enlarging of the
concrete guarantee (``docs/derivations.md`` §16–17).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import AbstractionError, UsageError
from ..network.grid import BoxGrid
from ..network.lift import AuxSubsystem
from ..store.policies import _json_box
from .lattice import from_mdp, reduced_q, reserve_bytes
from .lattice import safety_dp as lattice_safety_dp
from .lattice_table import make_index
from .safety import safe_cells, shrink_box
from .streamed import (
    DEFAULT_BLOCK_BYTES,
    DEFAULT_CACHE_BYTES,
    MDP,
    Reduce,
    min_exit_dp,
    reach_avoid_inf,
    reach_avoid_stay_dp,
    safety_dp,
    stream_reducer,
)

OBJECTIVES = ("safety", "min-exit", "reach-avoid", "terminal-reach-avoid")

#: the objectives with a target (``--reach``) and avoid sets: "reach by k ≤ T" and "in the target at k = T"
REACH_KINDS = ("reach-avoid", "terminal-reach-avoid")

#: per objective: (plain name, what V_0 is), for every table header and the ``--json`` output (issue 25 item 4)
OBJECTIVE_NAMES = {
    "safety": ("safety", "worst-case P(stay in the safe cells at j = 0..T)"),
    "min-exit": ("min-exit", "1 − min-max P(reach the sink or leave the kept cells within T)"),
    "reach-avoid": ("reach-avoid by T", "worst-case P(reach the target at some j ≤ T, avoiding the avoid set and "
                                        "the sink before)"),
    "terminal-reach-avoid": ("terminal reach-avoid", "worst-case P(in the target at j = T, outside the avoid set "
                                                     "and the sink at j < T)"),
}


def reducer(mdp: MDP, w_mask: np.ndarray | None = None, *, max_bytes: int = DEFAULT_BLOCK_BYTES,
            cache_bytes: int = DEFAULT_CACHE_BYTES, implicit: bool = True, horizon: int = 0,
            max_memory: int | None = None) -> tuple[Reduce, str]:
    """(reduce, backend) for ``mdp`` with the adversary restricted to ``w_mask`` (None: all of W̃'s grid).

    ``backend`` is ``"lattice"`` (implicit DP on the lattice plan) or ``"streamed"`` (rows). The lattice
    DP's tables are planned within ``max_memory`` bytes (None: half the available memory), with room for the
    programme's values over ``horizon`` steps (:func:`cfabs.dp.lattice_table.make_index`).
    """
    if implicit:
        try:
            plan, lat = from_mdp(mdp)
        except AbstractionError:
            pass
        else:
            nw = plan.shape[1]
            wm = None if w_mask is None else np.asarray(w_mask, dtype=bool).reshape(nw)
            if wm is not None and not wm.any():
                raise AbstractionError("the adversary has no internal input to choose (empty w_mask)")
            idx = make_index(plan, wm, max_memory=max_memory, reserve=reserve_bytes(plan.shape[0], plan.shape[2], horizon))

            def reduce(v_ext: np.ndarray, op: str) -> np.ndarray:
                return reduced_q(plan, lat, v_ext, w_op=op, index=idx)

            return reduce, "lattice"
    return stream_reducer(mdp, w_mask, max_bytes, cache_bytes), "streamed"


def enlarge_box(box: np.ndarray, eps: float) -> np.ndarray:
    """The box enlarged by ``eps`` in every coordinate."""
    return shrink_box(box, -eps)


def box_cells(grid: BoxGrid, boxes: list[np.ndarray], grow: float) -> np.ndarray:
    """Cells whose centre lies in some closed box of ``boxes`` grown by ``grow`` (negative: shrunk)."""
    mask = np.zeros(grid.size, dtype=bool)
    for b in boxes:
        mask |= safe_cells(grid, shrink_box(b, -grow))
    return mask


@dataclass(frozen=True)
class Objective:
    """What ``synthesize`` optimises per subsystem (boxes already parsed per subsystem name).

    ``kind``: "safety" (max-min P(stay in the safe cells)), "min-exit" (min-max P(reach the sink or leave the
    keep cells), stored as 1 − that), "reach-avoid" (max-min P(reach the target by T before the avoid cells and
    the sink)), "terminal-reach-avoid" (max-min P(in the target at T, outside the avoid cells and the sink
    before): the exact-time reach-avoid of SReachTools and ArchCompStochasticModels.jl, ``docs/derivations.md``
    §17). ``infinite``: reach-avoid by interval iteration to ``tolerance``.
    """

    kind: str = "safety"
    reach: dict[str, np.ndarray] | None = None
    avoid: tuple[dict[str, np.ndarray], ...] = ()
    infinite: bool = False
    tolerance: float = 1e-6

    @property
    def name(self) -> str:
        """The plain name of the objective solved (``OBJECTIVE_NAMES``), e.g. "reach-avoid by T"."""
        return OBJECTIVE_NAMES.get(self.kind, (self.kind, ""))[0]

    @property
    def meaning(self) -> str:
        """What the value V_0 of this objective is, in one phrase."""
        return OBJECTIVE_NAMES.get(self.kind, ("", self.kind))[1]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "name": self.name, "value": self.meaning,
                "horizon": "inf" if self.infinite else "finite",
                "tolerance": self.tolerance if self.infinite else None,
                "reach": None if self.reach is None else {k: _json_box(v) for k, v in self.reach.items()},
                "avoid": [{k: _json_box(v) for k, v in d.items()} for d in self.avoid]}


@dataclass(frozen=True)
class Solved:
    """One programme's result: policy (T, n_x), success value (T + 1, n_x), backend, and for ∞ the upper bound."""

    policy: np.ndarray
    value: np.ndarray
    backend: str
    upper: np.ndarray | None = None


def reach_avoid_cells(a: AuxSubsystem, obj: Objective, eps: float,
                      safe_box: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(target, avoid) cells: reach boxes shrunk by ε; avoid boxes enlarged by ε, and cells outside the shrunk safe box."""
    grid = a.state_grid
    if obj.reach is None:
        raise UsageError(f"{obj.kind} needs a target: pass --reach BOX", "reach")
    target = box_cells(grid, [obj.reach[a.name]], -eps)
    avoid = box_cells(grid, [d[a.name] for d in obj.avoid], eps)
    if safe_box is not None:
        avoid |= ~safe_cells(grid, shrink_box(safe_box, eps))
    if not target.any():
        raise UsageError(f"no cell centre of {a.name!r} lies in its reach box {obj.reach[a.name].tolist()} shrunk by "
                         f"ε = {eps:g}; enlarge it, refine grid.state or pass a smaller epsilon", "reach")
    return target, avoid


def solve(mdp: MDP, obj: Objective, keep: np.ndarray, target: np.ndarray | None, avoid: np.ndarray | None,
          w_mask: np.ndarray | None, T: int, *, max_bytes: int = DEFAULT_BLOCK_BYTES,
          cache_bytes: int = DEFAULT_CACHE_BYTES, progress: Callable[[int], None] | None = None,
          max_memory: int | None = None) -> Solved:
    """Run the objective's programme on one MDP (implicit lattice DP where it applies, else streamed rows).

    ``max_memory`` (bytes; None: half the available memory) bounds the lattice DP's tables.
    """
    nx = int(mdp.shape[0])
    if obj.kind == "safety":
        try:
            plan, lat = from_mdp(mdp)
        except AbstractionError:
            pol, val = safety_dp(mdp, keep, T, internal_mask=w_mask, max_bytes=max_bytes, cache_bytes=cache_bytes,
                                 progress=progress)
            return Solved(pol, val, "streamed")
        pol, val = lattice_safety_dp(plan, lat, keep, T, internal_mask=w_mask, progress=progress, max_memory=max_memory)
        return Solved(pol, val, "lattice")
    red, backend = reducer(mdp, w_mask, max_bytes=max_bytes, cache_bytes=cache_bytes, horizon=max(T, 1),
                           max_memory=max_memory)
    if obj.kind == "min-exit":
        pol, E = min_exit_dp(red, nx, T, keep, progress)
        return Solved(pol, 1.0 - E, backend)
    if obj.kind not in REACH_KINDS or target is None or avoid is None:
        raise UsageError(f"objective must be one of {', '.join(OBJECTIVES)}, found {obj.kind!r}", "objective")
    if obj.kind == "terminal-reach-avoid":
        if T < 1:
            raise UsageError(f"terminal reach-avoid asks for the target at one time T: expected a finite horizon "
                             f"T ≥ 1, found {'inf' if obj.infinite else T}; give --horizon T", "horizon")
        # avoid cells are decided (value 0 before T): the min-exit choice there, as for reach-avoid (_stay)
        pol, val, pe = reach_avoid_stay_dp(red, target, avoid, T, progress, terminal=True)
        return Solved(np.where(np.asarray(avoid, dtype=bool)[None, :], pe, pol).astype(np.int32), val, backend)
    if T > 0:  # the min-exit choice on decided states (_stay) in lockstep: one pass over the rows per step
        pol, val, pe = reach_avoid_stay_dp(red, target, avoid, T, progress)
        return Solved(np.where((target | avoid)[None, :], pe, pol).astype(np.int32), val, backend)
    pol, val, up = reach_avoid_inf(red, target, avoid, obj.tolerance, progress=progress)
    return Solved(_stay(red, pol, target | avoid), val, backend, up)


def _stay(red: Reduce, policy: np.ndarray, decided: np.ndarray) -> np.ndarray:
    """The reach-avoid policy with the min-exit choice on decided states (target, avoid), whose value is fixed.

    The reach-avoid value does not depend on ν̂ there, but the closed-loop exit mass of the guarantee
    (``docs/derivations.md`` §17) does: a subsystem that has reached its target should stay in its state set.
    """
    T, nx = policy.shape
    pe, _ = min_exit_dp(red, nx, T)
    return np.where(decided[None, :], pe, policy).astype(np.int32)
