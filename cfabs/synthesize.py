"""Decentralised safety synthesis on the subsystems' finite MDPs (``Eq_2555`` refines it).

Per abstract subsystem a finite-horizon max-min safety programme (:func:`cfabs.dp.safety_dp`)
with the internal input as an adversary (``adversary="full"``: all of W̃_i's grid;
``"safe"``: what safe neighbours can produce), the network value as a product (independent
noises) or union bound, and the concrete guarantee network value − bound(``Eq_25``).
Derivations: ``docs/derivations.md`` §9.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .bound import bound
from .dp import DEFAULT_BLOCK_BYTES, DEFAULT_CACHE_BYTES, MDP, safety_dp
from .errors import CertificateError, SpecError, UsageError
from .lift import AuxSubsystem, LiftedNetwork, lift
from .safety import internal_mask, parse_safe, safe_cells, safe_internal_boxes, shrink_box
from .spec import Spec, load_spec
from .store import subsystem_key
from .store.fit import open_mdps
from .store.policies import _json_box, write_policy_dir, write_policy_manifest

ADVERSARIES = ("safe", "full")
ProgressFn = Callable[[int, int], None]




# ----------------------------------------------------------------------------- safe sets


# ----------------------------------------------------------------------------- dynamic programming


# ----------------------------------------------------------------------------- results


@dataclass
class PolicyGroup:
    """One synthesized policy, shared by identical subsystems with the same safe box.

    Attributes
    ----------
    key : str
        ``subsystem_key`` of the members (hash of everything their MDP depends on).
    members : list of str
    file : str
        ``<file>.npz`` inside the policies directory.
    policy : ndarray of int32, shape (T, n_x)
    value : ndarray, shape (T + 1, n_x)
    inputs : ndarray, shape (n_u, m)
    states : ndarray, shape (n_x, n)
        Representative states (cell centres).
    safe : ndarray, shape (n, 2)
        The requested safe box.
    safe_abstract : ndarray, shape (n, 2)
        The box the programme used: ``safe`` shrunk by ε.
    safe_mask : ndarray of bool, shape (n_x,)
    shape : (n_x, n_w, n_u, n_x + 1)
    internal_mask : ndarray of bool, shape (n_w,)
        Internal inputs the adversary could choose.
    error_correction : float
        T (n_x + 1) e for the MDP's per-entry error bound e (``SubsystemMDP.error_bound``: lattice positions,
        quadrature, sharing; 0 when exact), subtracted from the reported values (largest over the members).
    """

    key: str
    members: list[str]
    file: str
    policy: np.ndarray
    value: np.ndarray
    inputs: np.ndarray
    states: np.ndarray
    safe: np.ndarray
    safe_abstract: np.ndarray
    safe_mask: np.ndarray
    shape: tuple[int, int, int, int]
    internal_mask: np.ndarray | None = None
    error_correction: float = 0.0
    truncation: float = 0.0

    @property
    def horizon(self) -> int:
        return int(self.policy.shape[0])

    def policy_inputs(self) -> np.ndarray:
        """``inputs[policy]``: the input value per step and state, shape (T, n_x, m)."""
        return self.inputs[self.policy]


@dataclass(frozen=True)
class SubsystemResult:
    """Per subsystem: its group, initial abstract cell and the worst-case safety probability from it."""

    name: str
    group: int
    initial_cell: int
    initial_value: float

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "group": self.group, "initial_cell": self.initial_cell,
                "initial_value": self.initial_value}


@dataclass(frozen=True)
class Guarantee:
    """P(concrete network safe) ≥ ``lower`` (derivation in the module docstring)."""

    epsilon: float
    horizon: int
    network_value: float
    network_rule: str
    theorem_bound: float
    combined_bound: float | None
    exit_mass: float | None

    @property
    def lower(self) -> float:
        """network lower bound − bound(Eq_25), clamped at 0."""
        return max(0.0, self.network_value - self.theorem_bound)

    @property
    def lower_combined(self) -> float | None:
        """network lower bound − combined bound of ``cfabs bound`` (weaker), clamped at 0."""
        return None if self.combined_bound is None else max(0.0, self.network_value - self.combined_bound)

    @property
    def vacuous(self) -> bool:
        return self.lower <= 0.0

    def derivation(self) -> list[str]:
        lines = [
            f"A = every abstract subsystem stays in its safe box shrunk by ε = {self.epsilon:g} at j = 0..{self.horizon}",
            f"P(A) ≥ {self.network_value:.6g} ({self.network_rule} of the per-subsystem worst-case values)",
            f"D = ‖x(jM) − x̂(jM)‖ ≥ ε for some j ≤ {self.horizon} before the sink; P(D) ≤ bound(Eq_25) = {self.theorem_bound:.6g}",
            "on A ∩ Dᶜ every x_i(jM) lies within ε of a centre in the shrunk box, hence in the safe box",
            f"P(concrete network safe) ≥ P(A) − P(D) ≥ {self.network_value:.6g} − {self.theorem_bound:.6g} = {self.lower:.6g}",
        ]
        if self.combined_bound is not None:
            lines.append(f"(with the combined bound of `cfabs bound`, {self.combined_bound:.6g} = theorem + exit mass "
                         f"{self.exit_mass:.3g}: ≥ {self.lower_combined:.6g}; the exit mass is already inside P(A))")
        return lines

    def to_dict(self) -> dict[str, Any]:
        return {"epsilon": self.epsilon, "horizon": self.horizon, "network_value": self.network_value,
                "network_rule": self.network_rule, "theorem_bound": self.theorem_bound,
                "combined_bound": self.combined_bound, "exit_mass": self.exit_mass, "lower": self.lower,
                "lower_combined": self.lower_combined, "vacuous": self.vacuous, "derivation": self.derivation()}


@dataclass
class SynthesisResult:
    """Everything ``cfabs synthesize`` computes; :meth:`write` stores the policies directory."""

    spec: Spec
    lifted: LiftedNetwork
    horizon: int
    epsilon: float
    adversary: str
    safe: dict[str, np.ndarray]
    groups: list[PolicyGroup]
    subsystems: dict[str, SubsystemResult]
    network_value: float
    network_rule: str
    union_value: float
    noise_independent: bool
    guarantee: Guarantee | None
    notes: list[str] = field(default_factory=list)
    mdp_manifest_hash: str | None = None
    mdp_source: str = "given"
    seconds: float = 0.0

    def group_of(self, name: str) -> PolicyGroup:
        return self.groups[self.subsystems[name].group]

    def manifest(self) -> dict[str, Any]:
        """The ``policies/manifest.json`` contract (read by ``cfabs simulate``)."""
        subs = {}
        for name, r in self.subsystems.items():
            g = self.groups[r.group]
            subs[name] = {"file": g.file, "group": g.key, "shared": len(g.members) > 1,
                          "initial_cell": r.initial_cell, "initial_value": r.initial_value,
                          "safe_abstract": _json_box(g.safe_abstract), "shape": list(g.shape),
                          "adversary_internal_inputs": int(g.internal_mask.sum()) if g.internal_mask is not None else g.shape[1],
                          "error_correction": g.error_correction, "truncation": g.truncation}
        return {
            "cfabs_policies": 1,
            "spec_name": self.spec.name,
            "spec_path": str(self.spec.source) if self.spec.source is not None else None,
            "spec_hash": self.spec.text_hash,
            "mdp_manifest_hash": self.mdp_manifest_hash,
            "mdp_source": self.mdp_source,
            "M": int(self.lifted.M),
            "horizon": int(self.horizon),
            "epsilon": float(self.epsilon),
            "adversary": self.adversary,
            "safe": {k: _json_box(v) for k, v in self.safe.items()},
            "network": {"value": self.network_value, "rule": self.network_rule, "union_value": self.union_value,
                        "noise_independent": self.noise_independent},
            "guarantee": None if self.guarantee is None else self.guarantee.to_dict(),
            "notes": list(self.notes),
            "seconds": self.seconds,
            "subsystems": subs,
        }

    def to_dict(self) -> dict[str, Any]:
        m = self.manifest()
        m["groups"] = [{"file": g.file, "members": len(g.members), "first": g.members[0], "shape": list(g.shape),
                        "safe_cells": int(g.safe_mask.sum())} for g in self.groups]
        return m

    def write(self, out: str | Path, *, force: bool = False) -> Path:
        """Write the policies directory atomically (temporary sibling, then rename)."""
        def fill(d: Path) -> None:
            for g in self.groups:
                np.savez(d / g.file, policy=g.policy, inputs=g.inputs, value=g.value, safe_mask=g.safe_mask,
                         states=g.states, safe_abstract=g.safe_abstract, policy_input=g.policy_inputs(),
                         internal_mask=g.internal_mask if g.internal_mask is not None else np.ones(g.shape[1], dtype=bool))
            write_policy_manifest(d, self.manifest())  # with the digest of every policy file (store.policies)

        return write_policy_dir(out, fill, force=force)


# ----------------------------------------------------------------------------- the whole network


def noise_independent(lifted: LiftedNetwork, rtol: float = 1e-12) -> bool:
    """Whether the aggregated noises of different auxiliary subsystems are independent (block-diagonal covariance)."""
    maps = lifted.noise_maps()
    cov = sum(m @ m.T for m in maps)
    off = np.array(cov, dtype=float, copy=True)
    xo = lifted.state_offsets
    for i in range(len(xo) - 1):
        off[xo[i]:xo[i + 1], xo[i]:xo[i + 1]] = 0.0
    # correlation, not covariance: a small subsystem's correlated noise must not vanish next to a large one's
    d = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    denom = np.outer(d, d)
    corr = np.divide(np.abs(off), denom, out=np.where(np.abs(off) > 0, np.inf, 0.0), where=denom > 0)
    return bool(np.max(corr, initial=0.0) <= rtol)


def _initial_cell(lifted: LiftedNetwork, a: AuxSubsystem, x0: np.ndarray) -> int:
    xi = x0[lifted.state_offsets[a.index]:lifted.state_offsets[a.index + 1]]
    return int(a.state_grid.index_of(xi)[0])


def synthesize(spec: Spec | str | Path, mdps: str | Path | Mapping[str, MDP], safe: Any, *,
               horizon: int | None = None, epsilon: float | None = None, adversary: str = "full",
               guarantee: bool = True, max_bytes: int = DEFAULT_BLOCK_BYTES, cache_bytes: int = DEFAULT_CACHE_BYTES,
               progress: ProgressFn | None = None, verify: bool = True) -> SynthesisResult:
    """Decentralised safety synthesis on every subsystem's finite MDP (section "Compositional Controller Synthesis").

    Parameters
    ----------
    spec : Spec or path
    mdps : path or mapping
        A directory of ``cfabs abstract`` (any format; streamed from disk) or a mapping
        name -> MDP (e.g. :func:`cfabs.store.build_abstraction`).
    safe : str, path, sequence or mapping
        See :func:`cfabs.safety.parse_safe`.
    horizon : int, optional
        T in M-steps (default: the spec's ``horizon``).
    epsilon : float, optional
        Shrink of the safe boxes and ε of ``Thm_1a`` (default: the spec's ``epsilon``); 0 synthesises on the
        safe boxes themselves and gives no concrete guarantee.
    adversary : {"safe", "full"}
        The internal inputs the adversary may choose: ``"full"`` (default) every point of W̃_i's
        grid (the paper's FAUST² set-up), ``"safe"`` those generated by neighbours in their safe
        cells (their safety guarantee, which is all the network bound needs: tighter, still valid).
    guarantee : bool
        Compute the concrete guarantee (runs ``cfabs bound``: LMI checks and the exit-mass programme).
    progress : callable(done_steps, total_steps), optional
    verify : bool
        Check the MDP directory's data digests before use (default); False is ``--no-verify``.

    Raises
    ------
    InputError
        Bad safe boxes or options (``UsageError``), MDPs of another spec (``DataError``).
    """
    t0 = time.perf_counter()
    spec = spec if isinstance(spec, Spec) else load_spec(spec)
    lifted = lift(spec)
    T = spec.horizon if horizon is None else int(horizon)
    if T < 1:
        raise UsageError(f"the horizon must be at least 1, found {T}", "horizon")
    eps = spec.epsilon if epsilon is None else float(epsilon)
    if not (eps >= 0 and math.isfinite(eps)):
        raise UsageError(f"epsilon must be finite and ≥ 0, found {eps}", "epsilon")
    if adversary not in ADVERSARIES:
        raise UsageError(f"adversary must be one of {', '.join(ADVERSARIES)}, found {adversary!r}", "adversary")
    boxes = parse_safe(safe, lifted)
    fitted = open_mdps(mdps, lifted.subsystems, spec, lifted.M, same_spec=True, verify=verify)
    notes: list[str] = [] if fitted.verified else ["UNVERIFIED: the MDP data digests were not checked (--no-verify)"]
    masks, shrunk = _safe_masks(lifted, boxes, eps)
    keyed, wmasks = _policy_classes(lifted, boxes, masks, adversary)
    notes += _outside_note(lifted, boxes)
    groups, subs = _solve(lifted, fitted.mdps, keyed, wmasks, masks, shrunk, boxes, T, max_bytes, cache_bytes,
                          progress, notes)
    vals = np.array([r.initial_value for r in subs.values()])
    union = float(max(0.0, 1.0 - np.sum(1.0 - vals)))
    indep = noise_independent(lifted)
    if indep:
        net_value, rule = float(np.prod(vals)), "product"
    else:
        net_value, rule = union, "union bound"
        notes.append("the aggregated noises of different subsystems are correlated (M > 1 mixes them), so the network "
                     "value is the union bound 1 − Σ(1 − V_i), not the product")
    c = max(g.error_correction for g in groups)
    if c > 1e-12:
        notes.append(f"values lowered by T·(n_x+1)·e ≤ {c:.3g} for the MDPs' per-entry error bound e")
    guar = None
    if guarantee and eps > 0:
        guar = _guarantee(spec, lifted, fitted.mdps, eps, T, net_value, rule, notes)
    elif guarantee:
        notes.append("no concrete guarantee with ε = 0 (the safe boxes were not shrunk)")
    return SynthesisResult(spec=spec, lifted=lifted, horizon=T, epsilon=eps, adversary=adversary, safe=boxes,
                           groups=groups, subsystems=subs, network_value=net_value, network_rule=rule, union_value=union,
                           noise_independent=indep, guarantee=guar, notes=notes,
                           mdp_manifest_hash=fitted.manifest_sha256, mdp_source=fitted.source,
                           seconds=time.perf_counter() - t0)


def _safe_masks(lifted: LiftedNetwork, boxes: dict[str, np.ndarray],
                eps: float) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per subsystem, the safe cells of its box shrunk by ε, and the shrunk box."""
    masks: dict[str, np.ndarray] = {}
    shrunk: dict[str, np.ndarray] = {}
    for a in lifted.subsystems:
        box = boxes[a.name]
        sbox = shrink_box(box, eps)
        if np.any(sbox[:, 0] > sbox[:, 1]):
            raise UsageError(f"the safe box {box.tolist()} of {a.name!r} shrunk by ε = {eps:g} is empty; "
                             "enlarge it or pass a smaller epsilon", "safe")
        mask = safe_cells(a.state_grid, sbox)
        if not mask.any():
            raise UsageError(
                f"no cell centre of {a.name!r} lies in its safe box {box.tolist()} shrunk by ε = {eps:g} "
                f"(state set {a.state_set.tolist()}, cell width {a.state_grid.widths.tolist()}); enlarge the box, "
                "refine grid.state or pass a smaller epsilon", "safe")
        masks[a.name], shrunk[a.name] = mask, sbox
    return masks, shrunk


PolicyClassKey = tuple[str, bytes, bytes | None]


def _policy_classes(lifted: LiftedNetwork, boxes: dict[str, np.ndarray], masks: dict[str, np.ndarray],
                    adversary: str) -> tuple[dict[PolicyClassKey, list[AuxSubsystem]], dict[str, np.ndarray | None]]:
    """Identical subsystems with the same safe box and adversary share one programme (and one file)."""
    wboxes = safe_internal_boxes(lifted, masks) if adversary == "safe" else None
    keyed: dict[PolicyClassKey, list[AuxSubsystem]] = {}
    wmasks: dict[str, np.ndarray | None] = {}
    for a in lifted.subsystems:
        wm = None if wboxes is None else internal_mask(a, wboxes[a.name])
        wmasks[a.name] = wm
        k = (subsystem_key(a), boxes[a.name].tobytes(), None if wm is None else np.packbits(wm).tobytes())
        keyed.setdefault(k, []).append(a)
    return keyed, wmasks


def _outside_note(lifted: LiftedNetwork, boxes: dict[str, np.ndarray]) -> list[str]:
    outside = sorted({a.name for a in lifted.subsystems
                      if np.any(np.isfinite(boxes[a.name]) & ((boxes[a.name] < a.state_set[:, :1])
                                                             | (boxes[a.name] > a.state_set[:, 1:])))})
    if not outside:
        return []
    return [f"the safe box of {outside[:3]}{' …' if len(outside) > 3 else ''} reaches beyond the state set; "
            "leaving the state set (the sink) counts as unsafe"]


def _solve(lifted: LiftedNetwork, ab: Mapping[str, MDP], keyed: dict[PolicyClassKey, list[AuxSubsystem]],
           wmasks: dict[str, np.ndarray | None], masks: dict[str, np.ndarray], shrunk: dict[str, np.ndarray],
           boxes: dict[str, np.ndarray], T: int, max_bytes: int, cache_bytes: int, progress: ProgressFn | None,
           notes: list[str]) -> tuple[list[PolicyGroup], dict[str, SubsystemResult]]:
    """One safety programme per policy class; the per-subsystem initial values (error-corrected)."""
    total = T * len(keyed)
    if progress is not None:
        progress(0, total)
    groups: list[PolicyGroup] = []
    subs: dict[str, SubsystemResult] = {}
    x0 = lifted.spec.initial_state
    for gi, ((key, _, _), members) in enumerate(keyed.items()):
        a = members[0]
        mdp = ab[a.name]

        def step(k: int, base: int = gi * T) -> None:
            if progress is not None:
                progress(base + k, total)

        wm = wmasks[a.name]
        policy, value = safety_dp(mdp, masks[a.name], T, internal_mask=wm, max_bytes=max_bytes,
                                  cache_bytes=cache_bytes, progress=step)
        corrs = {m.name: _error_correction(ab[m.name], T) for m in members}
        groups.append(PolicyGroup(
            key=key, members=[m.name for m in members], file=f"{gi:03d}-{_safe_name(a.name)}.npz", policy=policy,
            value=value, inputs=np.asarray(a.inputs, dtype=float).reshape(a.inputs.shape[0], a.m),
            states=a.state_grid.centres(), safe=boxes[a.name], safe_abstract=shrunk[a.name], safe_mask=masks[a.name],
            shape=mdp.shape, internal_mask=np.ones(mdp.shape[1], dtype=bool) if wm is None else wm,
            error_correction=max(corrs.values()), truncation=float(mdp.truncation)))
        for m in members:
            cell = _initial_cell(lifted, m, x0)
            v = 0.0 if cell < 0 else float(value[0, cell])
            if cell < 0:
                notes.append(f"{m.name}: the initial state lies outside the state set; its value is 0")
            subs[m.name] = SubsystemResult(name=m.name, group=gi, initial_cell=cell,
                                           initial_value=max(0.0, v - corrs[m.name]))
    return groups, {a.name: subs[a.name] for a in lifted.subsystems}


def _guarantee(spec: Spec, lifted: LiftedNetwork, ab: Mapping[str, MDP], eps: float, T: int, net_value: float,
               rule: str, notes: list[str]) -> Guarantee | None:
    """P(concrete network safe) ≥ network value − bound(Eq_25), or None (with a note) when no bound holds."""
    try:
        b = bound(spec, eps, T, mdps={a.name: ab[a.name] for a in lifted.subsystems})
    except (CertificateError, SpecError) as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        notes.append("no concrete guarantee: " + "; ".join(lines[:6]) + (" …" if len(lines) > 6 else ""))
        return None
    guar = Guarantee(epsilon=eps, horizon=T, network_value=net_value, network_rule=rule,
                     theorem_bound=b.bound, combined_bound=b.combined_bound,
                     exit_mass=None if b.exit is None else b.exit.total)
    if guar.vacuous:
        notes.append(f"the concrete guarantee is vacuous: bound(Eq_25) = {b.bound:.3g} ≥ network value "
                     f"{net_value:.3g}; refine the grids or increase ε (see `cfabs bound --sweep`)")
    return guar


def _error_correction(mdp: MDP, T: int) -> float:
    """T (n_x + 1) e for the per-entry error bound e of the stored probabilities (1 when unbounded)."""
    err = float(mdp.error_bound)
    c = T * int(mdp.shape[3]) * err if err > 0 else 0.0
    return c if math.isfinite(c) else 1.0


def _safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


# ----------------------------------------------------------------------------- reading policies back


# ----------------------------------------------------------------------------- the refined controller


# ----------------------------------------------------------------------------- plots


