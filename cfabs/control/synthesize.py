"""Decentralised safety synthesis on the subsystems' finite MDPs (``Eq_2555`` refines it).

Per abstract subsystem a finite-horizon max-min safety programme (:func:`cfabs.dp.streamed.safety_dp`)
with the internal input as an adversary (``adversary="full"``: all of W̃_i's grid;
``"safe"``: what safe neighbours can produce), the network value as a product (independent
noises) or union bound, and the concrete guarantee network value − bound(``Eq_25``).
Derivations: ``docs/derivations.md`` §9.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..distributed import imap_ordered, scheduler_address
from ..dp.objectives import OBJECTIVES, REACH_KINDS, Objective, Solved, reach_avoid_cells, solve
from ..dp.safety import parse_safe, safe_cells, safe_internal_boxes, shrink_box
from ..dp.streamed import DEFAULT_BLOCK_BYTES, DEFAULT_CACHE_BYTES, MDP
from ..errors import CertificateError, SpecError, UsageError
from ..guarantee.bound import BoundReport, bound
from ..guarantee.closed_loop import internal_masks
from ..guarantee.envelope import subsystem_envelopes
from ..network.lift import AuxSubsystem, LiftedNetwork, lift
from ..report.members import describe_members
from ..spec import Spec, load_spec
from ..store import subsystem_key
from ..store.fit import open_mdps
from ..store.policies import PolicySet
from .results import (
    Guarantee,
    PolicyGroup,
    SubsystemResult,
    SynthesisResult,
    _error_correction,
    _safe_name,
    network_rule_value,
)

ADVERSARIES = ("safe", "full")
ProgressFn = Callable[[int, int], None]


# ----------------------------------------------------------------------------- the whole network


def noise_independent(lifted: LiftedNetwork, rtol: float = 1e-12) -> bool:
    """Whether the aggregated noises of different auxiliary subsystems are independent (block-diagonal covariance).

    Sparse: the covariance Σ_n (Φ^n R̄)(Φ^n R̄)ᵀ is formed in CSR and only its entries between different
    subsystems are compared with sqrt(Σ_kk Σ_ll) (correlation, not covariance: a small subsystem's correlated
    noise must not vanish next to a large one's). No network-sized dense matrix.
    """
    import scipy.sparse as sp

    cov = sp.csr_matrix(sum(m @ m.T for m in lifted.noise_maps_sparse())).tocoo()
    owner = np.repeat(np.arange(len(lifted.state_offsets) - 1), np.diff(lifted.state_offsets))
    off = (owner[cov.row] != owner[cov.col]) & (cov.data != 0.0)
    if not off.any():
        return True
    d = np.sqrt(np.clip(cov.tocsr().diagonal(), 0.0, None))
    denom = d[cov.row[off]] * d[cov.col[off]]
    vals = np.abs(cov.data[off])
    corr = np.divide(vals, denom, out=np.full(vals.shape, np.inf), where=denom > 0)
    return bool(np.max(corr, initial=0.0) <= rtol)


def _initial_cell(lifted: LiftedNetwork, a: AuxSubsystem, x0: np.ndarray) -> int:
    xi = x0[lifted.state_offsets[a.index]:lifted.state_offsets[a.index + 1]]
    return int(a.state_grid.index_of(xi)[0])


def synthesize(spec: Spec | str | Path, mdps: str | Path | Mapping[str, MDP], safe: Any = None, *,
               horizon: int | str | None = None, epsilon: float | None = None, adversary: str = "full",
               guarantee: bool = True, max_bytes: int = DEFAULT_BLOCK_BYTES, cache_bytes: int = DEFAULT_CACHE_BYTES,
               progress: ProgressFn | None = None, objective: str = "safety", reach: Any = None,
               avoid: Sequence[Any] = (), tolerance: float = 1e-6, verify: bool = True,
               scheduler: str | None = None, max_memory: int | None = None) -> SynthesisResult:
    """Decentralised synthesis on every subsystem's finite MDP (section "Compositional Controller Synthesis").

    Parameters
    ----------
    spec : Spec or path
    mdps : path or mapping
        A directory of ``cfabs abstract`` (any format; streamed from disk; lattice MDPs by the implicit DP)
        or a mapping name -> MDP (e.g. :func:`cfabs.store.build_abstraction`).
    safe : str, path, sequence or mapping, optional
        See :func:`cfabs.dp.safety.parse_safe` (required for ``"safety"``; for ``"min-exit"`` the box to keep,
        default the state set; for ``"reach-avoid"`` and ``"terminal-reach-avoid"`` cells outside it are avoided).
    horizon : int or "inf", optional
        T in M-steps (default: the spec's ``horizon``); "inf" (reach-avoid by T only): interval iteration to
        ``tolerance`` (:func:`cfabs.dp.streamed.reach_avoid_inf`).
    epsilon : float, optional
        The eq. (3.4) route: shrink of safe and reach boxes and growth of avoid boxes by ε, the ε of ``Thm_1a``;
        0 gives no concrete guarantee. Default (None): the envelope route (docs/derivations.md §18) — every
        subsystem's boxes are shrunk by its own sure error envelope, and the guarantee has no distance term;
        where no envelope fits (ρ(Γ) ≥ 1 over an infinite horizon, or a box it empties) the spec's ε is used
        and a note says why.
    adversary : {"safe", "full"}
        ``"full"`` (default) every point of W̃_i's grid, ``"safe"`` those generated by neighbours in their
        safe cells (not for reach-avoid: a neighbour that has reached its target may leave its box).
    objective : {"safety", "min-exit", "reach-avoid", "terminal-reach-avoid"}
        ``reach`` given implies "reach-avoid" (reach the target at some j ≤ T); "terminal-reach-avoid" asks for
        the target at j = T and outside the avoid boxes (inside ``safe``) at j < T (:func:`cfabs.dp.streamed.
        terminal_reach_avoid_dp`; the guarantee as for reach-avoid, ``docs/derivations.md`` §17).
    reach, avoid : box, and a sequence of boxes (parsed as ``safe``)
    guarantee : bool
        Compute the concrete guarantee (``cfabs bound``, with the closed-loop exit mass of the policies).
    progress : callable(done_steps, total_steps), optional
    verify : bool
        Check the MDP directory's data digests before use (default); False is ``--no-verify``.
    scheduler : str, optional
        A dask.distributed scheduler address (default ``$CFABS_SCHEDULER``): one DP per policy class
        runs there (the MDP files must be readable by the workers); the policies are bit-identical.
    max_memory : int, optional
        Bytes the lattice DPs (and the guarantee's exit-mass DPs) may allocate (None: half the available
        memory); a programme whose smallest piece does not fit is refused before any work.

    Raises
    ------
    InputError
        Bad boxes or options (``UsageError``), MDPs of another spec (``DataError``).
    """
    t0 = time.perf_counter()
    spec = spec if isinstance(spec, Spec) else load_spec(spec)
    lifted = lift(spec)
    obj, T = _objective(lifted, spec, objective, horizon, safe, reach, avoid, tolerance, adversary)
    eps = spec.epsilon if epsilon is None else float(epsilon)
    if not (eps >= 0 and math.isfinite(eps)):
        raise UsageError(f"epsilon must be finite and ≥ 0, found {eps}", "epsilon")
    boxes = parse_safe(safe, lifted) if safe not in (None, "") else None
    envelope_notes: list[str] = []
    shrink, route = (_envelope_shrink(lifted, boxes, obj, T, envelope_notes) if epsilon is None else (None, "eq. (3.4)"))
    if shrink is None:
        shrink = {a.name: np.full(a.n, eps) for a in lifted.subsystems}
    address = scheduler_address(scheduler)
    if address and isinstance(mdps, (str, Path)):  # workers open the files themselves: not relative to our cwd
        mdps = Path(mdps).resolve()
    fitted = open_mdps(mdps, lifted.subsystems, spec, lifted.M, same_spec=True, verify=verify)
    notes: list[str] = [] if fitted.verified else ["UNVERIFIED: the MDP data digests were not checked (--no-verify)"]
    notes += envelope_notes
    if boxes is None:
        boxes = {a.name: np.array(a.state_set, dtype=float) for a in lifted.subsystems}
        masks = {a.name: np.ones(a.state_grid.size, dtype=bool) for a in lifted.subsystems}
        shrunk = dict(boxes)
    else:
        masks, shrunk = _safe_masks(lifted, boxes, shrink)
        notes += _outside_note(lifted, boxes)
    keyed, wmasks = _policy_classes(lifted, boxes, masks, adversary, obj)
    groups, subs, T, inf = _solve(lifted, fitted.mdps, keyed, wmasks, masks, shrunk, boxes, T, max_bytes, cache_bytes,
                                  progress, notes, obj, shrink, safe not in (None, ""), address, max_memory)
    net_value, rule, union, indep = _network_value(lifted, subs, obj, notes)
    c = max(g.error_correction for g in groups)
    if c > 1e-12:
        notes.append(f"values lowered by T·(n_x+1)·e ≤ {c:.3g} for the MDPs' per-entry error bound e")
    res = SynthesisResult(spec=spec, lifted=lifted, horizon=T, epsilon=eps, adversary=adversary, safe=boxes,
                          groups=groups, subsystems=subs, network_value=net_value, network_rule=rule, union_value=union,
                          noise_independent=indep, guarantee=None, notes=notes,
                          mdp_manifest_hash=fitted.manifest_sha256, mdp_source=fitted.source,
                          objective=obj, infinite=inf)
    if guarantee and (eps > 0 or route == "envelope"):
        kind = "safety" if obj.kind == "safety" or (obj.kind == "min-exit" and safe not in (None, "")) else (
            "closeness" if obj.kind == "min-exit" else obj.kind)
        res.guarantee = _guarantee(spec, lifted, fitted.mdps, eps, T, net_value, rule, notes, res, kind, route, shrink,
                                   max_memory)
    elif guarantee:
        notes.append("no concrete guarantee with ε = 0 (the boxes were not shrunk)")
    res.seconds = time.perf_counter() - t0
    return res


def _network_value(lifted: LiftedNetwork, subs: Mapping[str, SubsystemResult], obj: Objective,
                   notes: list[str]) -> tuple[float, str, float, bool]:
    """(network value, rule, union value, noises independent): product when independent, else the union bound."""
    vals = np.array([r.initial_value for r in subs.values()])
    union = network_rule_value(vals, "union bound")
    indep = noise_independent(lifted)
    if indep and obj.kind not in REACH_KINDS:
        return network_rule_value(vals, "product"), "product", union, indep
    if obj.kind not in REACH_KINDS:
        notes.append("the aggregated noises of different subsystems are correlated (M > 1 mixes them), so the "
                     "network value is the union bound 1 − Σ(1 − V_i), not the product")
    return union, "union bound", union, indep


def _objective(lifted: LiftedNetwork, spec: Spec, objective: str, horizon: int | str | None, safe: Any, reach: Any,
               avoid: Sequence[Any], tolerance: float, adversary: str) -> tuple[Objective, int]:
    """The parsed objective and T (0 for an infinite horizon)."""
    kind = "reach-avoid" if reach is not None and objective == "safety" else objective
    if kind not in OBJECTIVES:
        raise UsageError(f"objective must be one of {', '.join(OBJECTIVES)}, found {objective!r}", "objective")
    if adversary not in ADVERSARIES:
        raise UsageError(f"adversary must be one of {', '.join(ADVERSARIES)}, found {adversary!r}", "adversary")
    if kind == "safety" and safe in (None, ""):
        raise UsageError("safety synthesis needs a safe box, e.g. --safe \"[-2,1.5]\"", "safe")
    if kind in REACH_KINDS and reach is None:
        raise UsageError(f"{kind} needs a target box: --reach BOX", "reach")
    if kind not in REACH_KINDS and (reach is not None or list(avoid)):
        raise UsageError(f"--reach/--avoid belong to reach-avoid or terminal-reach-avoid, not to the {kind} objective",
                         "reach")
    if kind in REACH_KINDS and adversary == "safe":
        raise UsageError(f"{kind} needs --adversary full: a neighbour that has reached its target is not kept in "
                         "a box, so the 'safe' assumption about its internal inputs does not hold", "adversary")
    infinite = isinstance(horizon, str) and horizon.strip().lower() in ("inf", "infinity")
    if infinite and kind == "terminal-reach-avoid":
        raise UsageError("terminal-reach-avoid asks for the target at one time T, and --horizon inf has none: "
                         "expected a finite horizon, found inf; give --horizon T, or use --objective reach-avoid "
                         "(reach at some time) with --horizon inf", "horizon")
    if infinite and kind != "reach-avoid":
        raise UsageError(f"--horizon inf applies to reach-avoid only: with Gaussian noise every state reaches the sink "
                         f"with positive probability, so the infinite-horizon {kind} value is trivial; give a finite "
                         "horizon", "horizon")
    if infinite:
        T = 0
    else:
        try:
            T = spec.horizon if horizon is None else int(horizon)
        except ValueError:
            raise UsageError(f"the horizon must be an integer or inf, found {horizon!r}", "horizon") from None
        if T < 1:
            raise UsageError(f"the horizon must be at least 1, found {T}", "horizon")
    obj = Objective(kind=kind, reach=None if reach is None else parse_safe(reach, lifted),
                    avoid=tuple(parse_safe(b, lifted) for b in avoid), infinite=infinite, tolerance=float(tolerance))
    return obj, T


def _shrink_text(w: np.ndarray) -> str:
    return f"ε = {float(w[0]):g}" if np.all(w == w[0]) else f"{np.round(w, 6).tolist()} per axis"


def _safe_masks(lifted: LiftedNetwork, boxes: dict[str, np.ndarray],
                shrink: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per subsystem, the safe cells of its box shrunk by ``shrink`` (per axis), and the shrunk box."""
    masks: dict[str, np.ndarray] = {}
    shrunk: dict[str, np.ndarray] = {}
    for a in lifted.subsystems:
        box = boxes[a.name]
        sbox = shrink_box(box, shrink[a.name])
        by = _shrink_text(shrink[a.name])
        if np.any(sbox[:, 0] > sbox[:, 1]):
            raise UsageError(f"the safe box {box.tolist()} of {a.name!r} shrunk by {by} is empty; "
                             "enlarge it or pass a smaller epsilon", "safe")
        mask = safe_cells(a.state_grid, sbox)
        if not mask.any():
            raise UsageError(
                f"no cell centre of {a.name!r} lies in its safe box {box.tolist()} shrunk by {by} "
                f"(state set {a.state_set.tolist()}, cell width {a.state_grid.widths.tolist()}); enlarge the box, "
                "refine grid.state or pass a smaller epsilon", "safe")
        masks[a.name], shrunk[a.name] = mask, sbox
    return masks, shrunk


def _envelope_shrink(lifted: LiftedNetwork, boxes: dict[str, np.ndarray] | None, obj: Objective, T: int,
                     notes: list[str]) -> tuple[dict[str, np.ndarray] | None, str]:
    """Per-axis shrink of every subsystem's boxes by its sure error envelope (derivations §18.3), or
    (None, "eq. (3.4)") with a note when no envelope fits. Members of one policy class (identical subsystems
    with the same boxes) share the largest shrink of the class, so that one programme serves them all."""
    env = subsystem_envelopes(lifted, T)
    if not np.all(np.isfinite(env.radius)):
        notes.append(f"no error envelope over an infinite horizon (ρ(Γ) ≈ {env.rho:.3g} ≥ 1): boxes shrunk by the "
                     "spec's ε, guarantee by eq. (3.4)")
        return None, "eq. (3.4)"
    groups: dict[tuple[bytes, bytes], list[AuxSubsystem]] = {}
    for a in lifted.subsystems:
        box_key = b"" if boxes is None else boxes[a.name].tobytes()
        groups.setdefault((subsystem_key(a), box_key), []).append(a)
    shrink: dict[str, np.ndarray] = {}
    for members in groups.values():
        w = np.max(np.stack([env.axis_of(m.name) for m in members]), axis=0)
        shrink.update({m.name: w for m in members})
    for a in lifted.subsystems:
        sets = ([] if boxes is None else [boxes[a.name]]) + ([] if obj.reach is None else [obj.reach[a.name]])
        for box in sets:
            if not safe_cells(a.state_grid, shrink_box(box, shrink[a.name])).any():
                notes.append(f"the error envelope of {a.name!r} ({np.round(shrink[a.name], 6).tolist()}) leaves no cell of "
                             f"its box {box.tolist()}: boxes shrunk by the spec's ε, guarantee by eq. (3.4)")
                return None, "eq. (3.4)"
    kind = "invariant" if env.invariant is not None else f"iterated over T = {T} (ρ(Γ) ≈ {env.rho:.3g})"
    widest = max(lifted.subsystems, key=lambda a: float(np.max(shrink[a.name])))
    notes.append(f"boxes shrunk by each subsystem's sure error envelope ({kind}; widest {widest.name!r}: "
                 f"{np.round(shrink[widest.name], 6).tolist()}; derivations §18): the guarantee has no distance term")
    return shrink, "envelope"


PolicyClassKey = tuple[str, bytes, bytes | None]


def _policy_classes(lifted: LiftedNetwork, boxes: dict[str, np.ndarray], masks: dict[str, np.ndarray],
                    adversary: str, obj: Objective | None = None,
                    ) -> tuple[dict[PolicyClassKey, list[AuxSubsystem]], dict[str, np.ndarray | None]]:
    """Identical subsystems with the same boxes and adversary share one programme (and one file)."""
    wboxes = safe_internal_boxes(lifted, masks) if adversary == "safe" else None
    keyed: dict[PolicyClassKey, list[AuxSubsystem]] = {}
    wmasks: dict[str, np.ndarray | None] = {}
    wms = None if wboxes is None else internal_masks(lifted.subsystems, wboxes)
    for a in lifted.subsystems:
        wm = None if wms is None else wms[a.name]
        wmasks[a.name] = wm
        extra = b"" if obj is None or obj.reach is None else obj.reach[a.name].tobytes()
        extra += b"".join(d[a.name].tobytes() for d in (obj.avoid if obj is not None else ()))
        k = (subsystem_key(a), boxes[a.name].tobytes() + extra, None if wm is None else np.packbits(wm).tobytes())
        keyed.setdefault(k, []).append(a)
    return keyed, wmasks


def _outside_note(lifted: LiftedNetwork, boxes: dict[str, np.ndarray]) -> list[str]:
    free = [a.name for a in lifted.subsystems if not np.any(np.isfinite(boxes[a.name]))]
    unbounded = ([f"the safe box of {describe_members(free)} is unbounded on every axis: it constrains nothing, so "
                  "the value there is only the probability that the abstraction stays on its grid (no sink); give "
                  "the bounds the property needs"] if free else [])
    outside = sorted({a.name for a in lifted.subsystems
                      if np.any(np.isfinite(boxes[a.name]) & ((boxes[a.name] < a.state_set[:, :1])
                                                             | (boxes[a.name] > a.state_set[:, 1:])))})
    if not outside:
        return unbounded
    return unbounded + [f"the safe box of {outside[:3]}{' …' if len(outside) > 3 else ''} reaches beyond the state "
                        "set; leaving the state set (the sink) counts as unsafe"]


def _solve(lifted: LiftedNetwork, ab: Mapping[str, MDP], keyed: dict[PolicyClassKey, list[AuxSubsystem]],
           wmasks: dict[str, np.ndarray | None], masks: dict[str, np.ndarray], shrunk: dict[str, np.ndarray],
           boxes: dict[str, np.ndarray], T: int, max_bytes: int, cache_bytes: int, progress: ProgressFn | None,
           notes: list[str], obj: Objective, shrink: Mapping[str, np.ndarray], has_safe: bool,
           address: str | None = None, max_memory: int | None = None,
           ) -> tuple[list[PolicyGroup], dict[str, SubsystemResult], int, dict[str, Any] | None]:
    """One programme per policy class; the per-subsystem initial values (error-corrected); T; ∞-horizon facts."""
    classes = list(keyed.values())
    cells: dict[str, tuple[np.ndarray | None, np.ndarray | None]] = {}
    for members in classes:
        a = members[0]
        cells[a.name] = (reach_avoid_cells(a, obj, float(np.max(shrink[a.name])), boxes[a.name] if has_safe else None)
                         if obj.kind in REACH_KINDS else (None, None))
    inf = None
    uppers: dict[str, np.ndarray] = {}
    items = [(ab[m[0].name], masks[m[0].name], cells[m[0].name][0], cells[m[0].name][1], wmasks[m[0].name])
             for m in classes]
    if T == 0:  # interval iteration per class, then every class on the largest iteration count
        runs = (list(imap_ordered(_solve_one, items, (obj, 0, max_bytes, cache_bytes, max_memory), address=address)) if address
                else [_solve_one((obj, 0, max_bytes, cache_bytes, max_memory), it) for it in items])
        T = max(r.policy.shape[0] for r in runs)
        uppers = {m[0].name: np.asarray(r.upper) for m, r in zip(classes, runs)}
        inf = {"tolerance": obj.tolerance, "iterations": T, "method": "interval iteration (lower B^k(1_R), upper "
               "B^k(1_not_avoid)); the stored policy is the T-step policy, its value is a lower bound for ever"}
    total = T * len(keyed)
    if progress is not None:
        progress(0, total)
    groups: list[PolicyGroup] = []
    subs: dict[str, SubsystemResult] = {}
    gaps: list[float] = []
    x0 = lifted.spec.initial_state
    remote = imap_ordered(_solve_one, items, (obj, T, max_bytes, cache_bytes, max_memory), address=address) if address else None
    for gi, ((key, _, _), members) in enumerate(keyed.items()):
        a = members[0]
        mdp = ab[a.name]

        def step(k: int, base: int = gi * T) -> None:
            if progress is not None:
                progress(base + k, total)

        wm = wmasks[a.name]
        target, avoid = cells[a.name]
        if remote is not None:  # the class's DP ran on the cluster
            r = next(remote)
            step(T)
        else:
            r = solve(mdp, obj, masks[a.name], target, avoid, wm, T, max_bytes=max_bytes, cache_bytes=cache_bytes,
                      max_memory=max_memory,
                      progress=step)
        policy, value = r.policy, r.value
        safe_mask = masks[a.name] if avoid is None else ~avoid
        corrs = {m.name: _error_correction(ab[m.name], T) for m in members}
        groups.append(PolicyGroup(
            key=key, members=[m.name for m in members], file=f"{gi:03d}-{_safe_name(a.name)}.npz", policy=policy,
            value=value, inputs=np.asarray(a.inputs, dtype=float).reshape(a.inputs.shape[0], a.m),
            states=a.state_grid.centres(), safe=boxes[a.name], safe_abstract=shrunk[a.name], safe_mask=safe_mask,
            shape=mdp.shape, internal_mask=np.ones(mdp.shape[1], dtype=bool) if wm is None else wm,
            error_correction=max(corrs.values()), truncation=float(mdp.truncation)))
        for m in members:
            cell = _initial_cell(lifted, m, x0)
            v = 0.0 if cell < 0 else float(value[0, cell])
            if cell < 0:
                notes.append(f"{m.name}: the initial state lies outside the state set; its value is 0")
            elif inf is not None:
                gaps.append(float(uppers[a.name][cell]) - v)
            subs[m.name] = SubsystemResult(name=m.name, group=gi, initial_cell=cell,
                                           initial_value=max(0.0, v - corrs[m.name]))
    if inf is not None:
        inf["gap_at_initial_cells"] = max(gaps, default=0.0)
        inf["upper"] = {n: float(uppers[groups[r.group].members[0]][r.initial_cell]) if r.initial_cell >= 0 else 0.0
                        for n, r in subs.items()}
    return groups, {a.name: subs[a.name] for a in lifted.subsystems}, T, inf


def _solve_one(shared: tuple[Objective, int, int, int, int | None],
               item: tuple[MDP, np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]) -> Solved:
    """One class's programme (here or on a dask worker): ``shared`` = (objective, T, max_bytes, cache_bytes,
    max_memory)."""
    obj, T, max_bytes, cache_bytes, max_memory = shared
    mdp, keep, target, avoid, wm = item
    return solve(mdp, obj, keep, target, avoid, wm, T, max_bytes=max_bytes, cache_bytes=cache_bytes,
                 max_memory=max_memory)


def _guarantee(spec: Spec, lifted: LiftedNetwork, ab: Mapping[str, MDP], eps: float, T: int, net_value: float,
               rule: str, notes: list[str], res: SynthesisResult, kind: str, route: str = "eq. (3.4)",
               shrink: Mapping[str, np.ndarray] | None = None, max_memory: int | None = None) -> Guarantee | None:
    """The concrete guarantee of the objective (``kind``), with the closed-loop exit mass of the new policies.

    Envelope route (§18) for safety: the network value itself (no certificate needed). Otherwise from
    :func:`cfabs.bound` with the policies; None (with a note) when no bound holds.
    """
    ps = PolicySet(path=Path("<synthesized>"), manifest=res.manifest(),
                   policy={n: res.group_of(n).policy for n in res.subsystems},
                   inputs={n: res.group_of(n).inputs for n in res.subsystems},
                   value={n: res.group_of(n).value for n in res.subsystems})
    b = None
    missing = [a.name for a in lifted.subsystems if a.certificate is None]
    if route == "envelope" and kind == "safety" and missing:  # eq. (3.4) would refuse after a whole check
        notes.append(f"no closeness figure (eq. (3.4) needs certificates; {len(missing)} subsystem(s) have none, "
                     f"e.g. {missing[0]!r}): the envelope route needs none")
    else:
        b = _bound_or_note(spec, lifted, ab, eps, T, ps, kind, res.adversary, route, notes, max_memory)
        if b is None and not (route == "envelope" and kind == "safety"):
            return None
    cl = None if b is None else b.closed_loop
    guar = Guarantee(epsilon=eps, horizon=T, network_value=net_value, network_rule=rule,
                     theorem_bound=None if b is None else b.bound, combined_bound=None if b is None else b.combined_bound,
                     exit_mass=None if b is None or b.exit is None else b.exit.total, objective=kind,
                     closed_loop_exit=None if cl is None else cl.total,
                     closed_loop_combined=None if b is None else b.closed_loop_combined, route=route,
                     shrink=None if shrink is None else {k: [float(x) for x in v] for k, v in shrink.items()},
                     envelope_closed_loop=None if b is None else b.envelope_closed_loop,
                     sure_radius=None if b is None else b.sure_radius)
    if guar.vacuous:
        notes.append(f"the concrete guarantee is vacuous: {guar.vacuity()} against network value {net_value:.3g}; "
                     + ("refine the grids, or trade ε: a larger ε lowers bound(eq. (3.4)) but shrinks the safe boxes "
                        "(`cfabs bound --sweep`); without --epsilon the envelope route has no distance term"
                        if route != "envelope" else
                        "the abstract value itself is small: refine the grids or enlarge the boxes"))
    return guar


def _bound_or_note(spec: Spec, lifted: LiftedNetwork, ab: Mapping[str, MDP], eps: float, T: int, ps: PolicySet,
                   kind: str, adversary: str, route: str, notes: list[str],
                   max_memory: int | None = None) -> BoundReport | None:
    """:func:`cfabs.bound` under the new policies, or None with a note naming what failed."""
    try:
        return bound(spec, eps if eps > 0 else spec.epsilon, T, mdps={a.name: ab[a.name] for a in lifted.subsystems},
                     policies=ps, adversary="full" if kind in REACH_KINDS else adversary, max_memory=max_memory)
    except (CertificateError, SpecError) as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        why = "; ".join(lines[:6]) + (" …" if len(lines) > 6 else "")
        if route == "envelope" and kind == "safety":
            notes.append("no closeness figure (eq. (3.4) needs certificates): " + why)
        else:
            notes.append("no concrete guarantee: " + why)
        return None
