"""Objectives of synthesis and of the closed-loop exit mass, on one reducer per (MDP, adversary).

A *reducer* (:data:`cfabs.dp.Reduce`) returns op over the adversary's ŵ of the Q-values of every
(x̂, ν̂): :func:`reducer` takes the implicit lattice DP (:mod:`cfabs.lattice_dp`, no rows) when the MDP is
a lattice-format product-noise :class:`~cfabs.mdp.KernelPlan`, else the streamed rows
(:func:`cfabs.dp.stream_reducer`); the programmes of :mod:`cfabs.dp` run on either. Box helpers turn
``--reach``/``--avoid``/``--safe`` boxes into abstract cells with the ε-shrinking / enlarging of the
concrete guarantee (``docs/derivations.md`` §12–13).
"""

from __future__ import annotations

import numpy as np

from .dp import DEFAULT_BLOCK_BYTES, DEFAULT_CACHE_BYTES, MDP, Reduce, stream_reducer
from .errors import AbstractionError
from .grid import BoxGrid
from .lattice_dp import _index, from_mdp, reduced_q
from .safety import safe_cells, shrink_box

OBJECTIVES = ("safety", "min-exit", "reach-avoid")


def reducer(mdp: MDP, w_mask: np.ndarray | None = None, *, max_bytes: int = DEFAULT_BLOCK_BYTES,
            cache_bytes: int = DEFAULT_CACHE_BYTES, implicit: bool = True) -> tuple[Reduce, str]:
    """(reduce, backend) for ``mdp`` with the adversary restricted to ``w_mask`` (None: all of W̃'s grid).

    ``backend`` is ``"lattice"`` (implicit DP on the lattice plan) or ``"streamed"`` (rows).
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
            idx = _index(plan, wm)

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
