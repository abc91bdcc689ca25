"""Closed-loop exit mass (issue 12 part 1): P(some abstract subsystem reaches the sink) under given ν̂.

Per subsystem ν̂ is the policy's time-varying choice (or one fixed input) and the internal input
is adversarial: over all of W̃'s grid (``adversary="full"``), or over what the neighbours produce
while they stay in assumed sets B_j (``"safe"``: B = the policies' safe cells, or the state sets),
in which case the event of subsystem i is "leave B_i or reach the sink". Union bound over
subsystems; soundness in ``docs/derivations.md`` §16.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..dp.lattice import closed_loop_exit as lattice_closed_loop_exit
from ..dp.lattice import from_mdp
from ..dp.objectives import reducer
from ..dp.safety import internal_mask, safe_cells, safe_internal_boxes
from ..dp.streamed import MDP, closed_loop_exit
from ..errors import AbstractionError, UsageError
from ..network.lift import AuxSubsystem, LiftedNetwork
from ..store.policies import PolicySet

ADVERSARIES = ("safe", "full")


@dataclass(frozen=True)
class ClosedLoopExit:
    """Per subsystem the closed-loop exit probability; ``total`` is their union bound."""

    per_subsystem: dict[str, float]
    adversary: str
    inputs: str  # "policies:<dir>" or "fixed input"
    assume: str  # "state sets" or "the policies' safe cells" (what B_j the adversary assumes; "—" for full)
    backends: dict[str, str]
    notes: list[str] = field(default_factory=list)

    @property
    def total(self) -> float:
        return min(1.0, float(sum(self.per_subsystem.values())))

    def to_dict(self) -> dict[str, Any]:
        return {"total": self.total, "per_subsystem": dict(self.per_subsystem), "adversary": self.adversary,
                "inputs": self.inputs, "assume": self.assume, "backends": sorted(set(self.backends.values())),
                "notes": list(self.notes)}


def policy_arrays(lifted: LiftedNetwork, T: int, policies: PolicySet | None,
                  fixed: Any) -> dict[str, np.ndarray]:
    """Per subsystem the input index per step and state, shape (T, n_x), from policies or a fixed ν̂."""
    out: dict[str, np.ndarray] = {}
    for a in lifted.subsystems:
        nx = a.state_grid.size
        if policies is None:
            out[a.name] = np.full((T, nx), fixed_index(a, fixed), dtype=np.int64)
            continue
        p = policies.policy.get(a.name)
        if p is None:
            if a.m:
                raise UsageError(f"no policy for subsystem {a.name!r} in {policies.path}", "policies")
            out[a.name] = np.zeros((T, nx), dtype=np.int64)
            continue
        p = np.asarray(p)
        if p.ndim != 2 or p.shape[1] != nx or p.shape[0] < T:
            raise UsageError(f"{a.name}: the policy has shape {p.shape}; the bound needs (≥ {T}, {nx}) "
                             "(synthesize with at least this horizon)", "policies")
        out[a.name] = p[:T].astype(np.int64)
    return out


def fixed_index(a: AuxSubsystem, value: Any) -> int:
    """Index of the representative input equal to ``value`` (one number: every component)."""
    inputs = np.asarray(a.inputs, dtype=float).reshape(a.inputs.shape[0], a.m)
    if a.m == 0:
        return 0
    v = np.broadcast_to(np.asarray(value, dtype=float).reshape(-1), (a.m,))
    hit = np.flatnonzero(np.all(np.isclose(inputs, v[None, :], rtol=0, atol=1e-12), axis=1))
    if not hit.size:
        raise UsageError(f"{a.name}: ν̂ = {np.round(v, 12).tolist()} is not a representative input (expected one of "
                         f"{np.round(inputs[:6], 12).tolist()}{' …' if inputs.shape[0] > 6 else ''})", "input")
    return int(hit[0])


def internal_masks(subsystems: Sequence[AuxSubsystem], wboxes: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """:func:`cfabs.dp.safety.internal_mask` per subsystem; equal internal grids and boxes share one computation."""
    memo: dict[tuple[bytes, bytes, bytes, int, bytes], np.ndarray] = {}
    out: dict[str, np.ndarray] = {}
    for a in subsystems:
        g, box = a.internal_grid, np.asarray(wboxes[a.name], dtype=float)
        k = (np.asarray(g.starts, dtype=float).tobytes(), np.asarray(g.steps, dtype=float).tobytes(),
             np.asarray(g.counts, dtype=np.int64).tobytes(), int(a.n_disturbance), box.tobytes())
        if k not in memo:
            memo[k] = internal_mask(a, box)
        out[a.name] = memo[k]
    return out


def _assumed_cells(lifted: LiftedNetwork, policies: PolicySet | None) -> dict[str, np.ndarray] | None:
    """The policies' safe cells (from the manifest's ``safe_abstract``), or None when not recorded."""
    if policies is None:
        return None
    out = {}
    for a in lifted.subsystems:
        e = policies.manifest.get("subsystems", {}).get(a.name, {})
        box = e.get("safe_abstract")
        if box is None:
            return None
        out[a.name] = safe_cells(a.state_grid, np.array([[float(lo), float(hi)] for lo, hi in box], dtype=float))
    return out


def closed_loop_exit_mass(lifted: LiftedNetwork, mdps: Mapping[str, MDP], cells: list[int], horizon: int, *,
                          policies: PolicySet | None = None, fixed: Any = None,
                          adversary: str = "safe", max_memory: int | None = None,
                          progress: Callable[[str, int, int], None] | None = None) -> ClosedLoopExit:
    """The closed-loop exit mass (module docstring); with ``"safe"`` the smaller of the two assumptions.

    ``max_memory``: the lattice DP's memory plan (bytes; None: half the available memory).
    ``progress(message, done, total)``: after each subsystem's programme, ``done`` of ``total`` = N times the
    number of assumptions tried (one, or two with ``"safe"`` and policies whose safe cells are not all cells).
    """
    if adversary not in ADVERSARIES:
        raise UsageError(f"adversary must be one of {', '.join(ADVERSARIES)}, found {adversary!r}", "adversary")
    if (policies is None) == (fixed is None):
        raise UsageError("give either policies or a fixed input ν̂ for the closed-loop exit mass", "policies")
    T = int(horizon)
    pols = policy_arrays(lifted, T, policies, fixed)
    src = f"policies:{policies.path}" if policies is not None else f"fixed input {fixed!r}"
    every = {a.name: np.ones(a.state_grid.size, dtype=bool) for a in lifted.subsystems}
    N = len(lifted.subsystems)
    if adversary == "full":
        tick = None if progress is None else (lambda i: progress("closed-loop exit mass", i, N))
        per, be = _per_subsystem(lifted, mdps, cells, T, pols, every, None, max_memory, tick)
        return ClosedLoopExit(per, adversary, src, "—", be)
    options = [("state sets", every)]
    pc = _assumed_cells(lifted, policies)
    if pc is not None and any(not np.array_equal(pc[n], every[n]) for n in every):  # equal cells: the same programme
        options.append(("the policies' safe cells", pc))
    best: ClosedLoopExit | None = None
    for o, (label, keep) in enumerate(options):
        tick = None if progress is None else (
            lambda i, o=o: progress(f"closed-loop exit mass ({('state sets', 'safe cells')[o]})", o * N + i,
                                     len(options) * N))
        per, be = _per_subsystem(lifted, mdps, cells, T, pols, keep, safe_internal_boxes(lifted, keep), max_memory,
                                 tick)
        cand = ClosedLoopExit(per, adversary, src, label, be)
        if best is None or cand.total < best.total:
            best = cand
    assert best is not None
    return best


def _per_subsystem(lifted: LiftedNetwork, mdps: Mapping[str, MDP], cells: list[int], T: int,
                   pols: dict[str, np.ndarray], keep: dict[str, np.ndarray],
                   wboxes: dict[str, np.ndarray] | None,
                   max_memory: int | None = None,
                   tick: Callable[[int], None] | None = None) -> tuple[dict[str, float], dict[str, str]]:
    """e_i(x̂_i(0)) per subsystem; identical (MDP, policy, mask, B_i) share one programme. ``tick(i)``: i
    subsystems done."""
    cache: dict[tuple[int, bytes, bytes, bytes], tuple[np.ndarray, str]] = {}
    per: dict[str, float] = {}
    backends: dict[str, str] = {}
    wms = None if wboxes is None else internal_masks(lifted.subsystems, wboxes)
    for i, (a, cell) in enumerate(zip(lifted.subsystems, cells)):
        mdp = mdps[a.name]
        wm = None if wms is None else wms[a.name]
        pol, K = pols[a.name], keep[a.name]
        key = (id(getattr(mdp, "_backend", mdp)), pol.tobytes(), b"" if wm is None else np.packbits(wm).tobytes(), np.packbits(K).tobytes())
        if key not in cache:
            cache[key] = _programme(mdp, pol, T, wm, K, max_memory)
        e, backends[a.name] = cache[key]
        per[a.name] = 1.0 if cell < 0 else float(e[cell])
        if tick is not None:
            tick(i + 1)
    return per, backends


def _programme(mdp: MDP, pol: np.ndarray, T: int, wm: np.ndarray | None, K: np.ndarray,
               max_memory: int | None = None) -> tuple[np.ndarray, str]:
    """(e_0 per state, backend): the implicit lattice DP on the policy's pairs alone where it applies, else rows."""
    try:
        plan, lat = from_mdp(mdp)
    except AbstractionError:
        red, kind = reducer(mdp, wm)
        return closed_loop_exit(red, int(mdp.shape[0]), pol, T, K)[0], kind
    if wm is not None and not np.any(wm):
        raise AbstractionError("the adversary has no internal input to choose (empty w_mask)")
    return lattice_closed_loop_exit(plan, lat, pol, T, w_mask=wm, keep=K, max_memory=max_memory)[0], "lattice"
