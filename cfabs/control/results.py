"""What `synthesize` returns: policy groups, per-subsystem results, the concrete guarantee and the whole result
with its writers (docs/derivations.md §9).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..dp.objectives import REACH_KINDS, Objective
from ..dp.streamed import MDP
from ..errors import UsageError
from ..network.lift import LiftedNetwork
from ..spec import Spec
from ..store.atomic import write_file_atomic
from ..store.policies import _json_box, write_policy_dir, write_policy_manifest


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
    """Per subsystem: its group, initial abstract cell and the worst-case value of the objective from it
    (``Objective.meaning``; the MDPs' row-error correction subtracted)."""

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
    theorem_bound: float | None  # None: eq. (3.4) could not be evaluated (no certificate; envelope route only)
    combined_bound: float | None
    exit_mass: float | None
    objective: str = "safety"  # "safety" (a safe box), "closeness" (min-exit, no box), "reach-avoid" or
    # "terminal-reach-avoid"
    closed_loop_exit: float | None = None
    closed_loop_combined: float | None = None
    route: str = "eq. (3.4)"  # how the boxes were shrunk: "envelope" (derivations §18) or by ε ("eq. (3.4)")
    shrink: dict[str, list[float]] | None = None  # per subsystem, per axis
    envelope_closed_loop: float | None = None  # closed-loop exit mass + row error when ε exceeds the sure radius
    sure_radius: float | None = None

    def _closed_loop_term(self) -> float | None:
        """The probability charged to the closed loop: closed-loop combined bound, or (§18, where it applies)
        only the closed-loop exit mass and row error."""
        cands = [v for v in (self.closed_loop_combined, self.envelope_closed_loop) if v is not None]
        if self.route == "envelope" and self.objective in REACH_KINDS:
            return self.envelope_closed_loop
        return min(cands) if cands else None

    @property
    def lower(self) -> float:
        """The concrete lower bound of the objective (``docs/derivations.md`` §9, §16, §17, §18), clamped at 0.

        safety: network value − bound(eq. (3.4)), or the network value itself on the envelope route (§18.3);
        closeness: 1 − closed-loop combined bound (or, where ε exceeds the sure radius, 1 − closed-loop exit
        mass − row error); reach-avoid and terminal reach-avoid: network value (union) − that term (0 when it is
        not computed).
        """
        if self.objective == "safety":
            if self.route == "envelope":
                return max(0.0, self.network_value)
            return 0.0 if self.theorem_bound is None else max(0.0, self.network_value - self.theorem_bound)
        term = self._closed_loop_term()
        if term is None:
            return 0.0
        base = 1.0 if self.objective == "closeness" else self.network_value
        return max(0.0, base - term)

    def vacuity(self) -> str:
        """What made the guarantee vacuous, in one phrase."""
        if self.objective == "safety" and self.route != "envelope":
            return f"bound(eq. (3.4)) = {self.theorem_bound:.3g}" if self.theorem_bound is not None else "no eq. (3.4) bound"
        term = self._closed_loop_term()
        return "no closed-loop bound" if term is None else f"closed-loop term {term:.3g}"

    @property
    def lower_combined(self) -> float | None:
        """network lower bound − combined bound of ``cfabs bound`` (weaker), clamped at 0."""
        return None if self.combined_bound is None else max(0.0, self.network_value - self.combined_bound)

    @property
    def vacuous(self) -> bool:
        return self.lower <= 0.0

    def derivation(self) -> list[str]:
        if self.objective != "safety":
            return self._derivation_closed_loop()
        if self.route == "envelope":
            widest = max(self.shrink or {"-": [0.0]}, key=lambda k: max((self.shrink or {}).get(k, [0.0])))
            return [
                "A = every abstract subsystem stays in its safe box shrunk by its own sure error envelope "
                f"(widest: {widest} by {[round(w, 6) for w in (self.shrink or {}).get(widest, [])]}) at j = 0..{self.horizon}",
                f"P(A) ≥ {self.network_value:.6g} ({self.network_rule} of the per-subsystem worst-case values, MDP row "
                "error already subtracted)",
                "on A no abstract subsystem reaches the sink, so every error stays inside its envelope (derivations "
                "§18.3, surely) and every x_i(jM) lies in its safe box",
                f"P(concrete network safe) ≥ P(A) ≥ {self.network_value:.6g} (no distance term)",
            ]
        lines = [
            f"A = every abstract subsystem stays in its safe box shrunk by ε = {self.epsilon:g} at j = 0..{self.horizon}",
            f"P(A) ≥ {self.network_value:.6g} ({self.network_rule} of the per-subsystem worst-case values)",
            f"D = ‖x(jM) − x̂(jM)‖ ≥ ε for some j ≤ {self.horizon} before the sink; P(D) ≤ bound(eq. (3.4)) = {self.theorem_bound:.6g}",
            "on A ∩ Dᶜ every x_i(jM) lies within ε of a centre in the shrunk box, hence in the safe box",
            f"P(concrete network safe) ≥ P(A) − P(D) ≥ {self.network_value:.6g} − {self.theorem_bound:.6g} = {self.lower:.6g}",
        ]
        if self.combined_bound is not None:
            lines.append(f"(with the combined bound of `cfabs bound`, {self.combined_bound:.6g} = theorem + exit mass "
                         f"{self.exit_mass:.3g}: ≥ {self.lower_combined:.6g}; the exit mass is already inside P(A))")
        if self.closed_loop_combined is not None:
            lines.append(f"closeness under these policies: P(‖x − x̂‖ < ε at every jM and no sink) ≥ 1 − "
                         f"{self.closed_loop_combined:.6g} (theorem + closed-loop exit mass {self.closed_loop_exit:.3g} + row error)")
        return lines

    def _derivation_closed_loop(self) -> list[str]:
        cl = self._closed_loop_term()
        if cl is None:
            return ["no concrete guarantee: the closed-loop combined bound could not be computed"]
        if cl == self.envelope_closed_loop:
            head = [f"closed-loop exit mass under these policies ≤ {self.closed_loop_exit:.6g}; ε exceeds the sure "
                    f"distance {self.sure_radius:.4g} (derivations §18), so only the exit mass and the row error count: {cl:.6g}"]
        else:
            head = [f"closed-loop exit mass under these policies ≤ {self.closed_loop_exit:.6g}; closed-loop combined "
                    f"bound (theorem {self.theorem_bound:.6g} + exit mass + row error) = {cl:.6g}"]
        if self.objective == "closeness":
            return head + [f"P(‖x(jM) − x̂(jM)‖ < ε for j ≤ {self.horizon} and no abstract sink) ≥ 1 − {cl:.6g} = "
                           f"{self.lower:.6g}"]
        by = 'its error envelope' if self.route == 'envelope' else f'ε = {self.epsilon:g}'
        if self.objective == "terminal-reach-avoid":
            return head + [
                f"A = every abstract subsystem is in its target (shrunk by {by}) at j = {self.horizon} and outside its "
                f"avoid set (enlarged alike) at j < {self.horizon}; P(A ∩ no sink) ≥ {self.network_value:.6g} (union "
                "bound)",
                "on A ∩ {no sink} ∩ {‖x − x̂‖ < ε at every jM} the concrete network is in its target boxes at "
                f"{self.horizon}M and avoids at the times jM before",
                f"P(concrete terminal reach-avoid) ≥ {self.network_value:.6g} − {cl:.6g} = {self.lower:.6g}"]
        return head + [
            f"A = every abstract subsystem reaches its target (shrunk by {by}) before its avoid set "
            f"(enlarged alike) within {self.horizon} steps; P(A ∩ no sink) ≥ {self.network_value:.6g} (union bound)",
            "on A ∩ {no sink} ∩ {‖x − x̂‖ < ε at every jM} the concrete network reaches and avoids at the times jM",
            f"P(concrete reach-avoid) ≥ {self.network_value:.6g} − {cl:.6g} = {self.lower:.6g}"]

    def to_dict(self) -> dict[str, Any]:
        return {"epsilon": self.epsilon, "horizon": self.horizon, "network_value": self.network_value,
                "network_rule": self.network_rule, "theorem_bound": self.theorem_bound,
                "combined_bound": self.combined_bound, "exit_mass": self.exit_mass, "lower": self.lower,
                "lower_combined": self.lower_combined, "vacuous": self.vacuous, "derivation": self.derivation(),
                "objective": self.objective, "closed_loop_exit": self.closed_loop_exit,
                "closed_loop_combined": self.closed_loop_combined, "route": self.route, "shrink": self.shrink,
                "envelope_closed_loop": self.envelope_closed_loop, "sure_radius": self.sure_radius}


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
    objective: Objective = field(default_factory=Objective)
    infinite: dict[str, Any] | None = None  # --horizon inf: iterations, tolerance, gap, upper values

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
            "objective": self.objective.to_dict(),
            "infinite_horizon": self.infinite,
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

    def viability(self, alpha: float) -> ViabilitySet:
        """The stochastic viability set at level ``alpha``: per policy group the cells with V_0 ≥ α, and the
        network's product of per-subsystem sets at the split level α_i (:class:`ViabilitySet`).

        Raises
        ------
        UsageError
            ``alpha`` is not a number in [0, 1].
        """
        return viability_set(self, alpha)

    def write(self, out: str | Path, *, force: bool = False) -> Path:
        """Write the policies directory atomically (temporary sibling, then rename)."""
        def fill(d: Path) -> None:
            for g in self.groups:
                np.savez(d / g.file, policy=g.policy, inputs=g.inputs, value=g.value, safe_mask=g.safe_mask,
                         states=g.states, safe_abstract=g.safe_abstract, policy_input=g.policy_inputs(),
                         internal_mask=g.internal_mask if g.internal_mask is not None else np.ones(g.shape[1], dtype=bool))
            write_policy_manifest(d, self.manifest())  # with the digest of every policy file (store.policies)

        return write_policy_dir(out, fill, force=force)


def cell_values(g: PolicyGroup) -> np.ndarray:
    """V_0 of every cell of ``g``'s subsystems as reported: ``value[0]`` minus the group's row-error correction
    (``error_correction``, the largest over the members), clamped at 0 — as ``SubsystemResult.initial_value``."""
    return np.clip(np.asarray(g.value[0], dtype=float) - g.error_correction, 0.0, None)


def split_level(alpha: float, n: int, rule: str) -> float:
    """The per-subsystem level α_i whose product set ×_i {V_i ≥ α_i} has network value ≥ ``alpha``.

    ``rule`` "product" (network value Π_i V_i, docs/derivations.md §9): α_i = α^(1/n), so Π_i α_i = α;
    "union bound" (1 − Σ_i (1 − V_i), §9 and §17): α_i = 1 − (1 − α)/n, so 1 − Σ_i (1 − α_i) = α.
    An equal split; any α_i with Π α_i ≥ α (or Σ (1 − α_i) ≤ 1 − α) would do.
    """
    if n < 1:
        raise UsageError(f"a network needs at least one subsystem, found {n}", "viability")
    return float(alpha ** (1.0 / n)) if rule == "product" else float(1.0 - (1.0 - alpha) / n)


def network_rule_value(vals: np.ndarray, rule: str) -> float:
    """The network value of per-subsystem values ``vals`` under ``rule`` ("product" or "union bound")."""
    v = np.asarray(vals, dtype=float)
    return float(np.prod(v)) if rule == "product" else float(max(0.0, 1.0 - np.sum(1.0 - v)))


@dataclass(frozen=True)
class ViabilityCells:
    """One policy group's part of a :class:`ViabilitySet` (its members share the MDP, boxes and value).

    Attributes
    ----------
    group, members, file
        The :class:`PolicyGroup` (index in ``SynthesisResult.groups``), its subsystems and policy file.
    value : ndarray, shape (n_x,)
        V_0 per cell (:func:`cell_values`).
    centres, lo, hi : ndarray, shape (n_x, n)
        Representative points and cell bounds.
    alpha, alpha_i : float
        The level of the per-subsystem set and of the network's product factor (α_i ≥ α).
    """

    group: int
    members: list[str]
    file: str
    value: np.ndarray
    centres: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    alpha: float
    alpha_i: float

    @property
    def index(self) -> np.ndarray:
        """Cells with V_0 ≥ α (the per-subsystem viability set), ascending."""
        return np.flatnonzero(self.value >= self.alpha)

    @property
    def network_index(self) -> np.ndarray:
        """Cells with V_0 ≥ α_i: this subsystem's factor of the network's product set."""
        return np.flatnonzero(self.value >= self.alpha_i)

    def to_dict(self) -> dict[str, Any]:
        idx = self.index
        return {"group": self.group, "members": list(self.members), "file": self.file, "n_x": int(self.value.size),
                "count": int(idx.size), "index": idx.tolist(), "centre": self.centres[idx].tolist(),
                "lo": self.lo[idx].tolist(), "hi": self.hi[idx].tolist(), "value": self.value[idx].tolist(),
                "network_count": int(self.network_index.size), "network_index": self.network_index.tolist()}


@dataclass(frozen=True)
class ViabilitySet:
    """The stochastic viability set {x̂(0) : V_0(x̂(0)) ≥ α} of a synthesis (issue 25 item 2).

    Per subsystem (policy group) the cells whose value V_0 (:func:`cell_values`) is ≥ α. For the network the value
    from x̂(0) = (x̂_1, …, x̂_N) is ``network_rule`` of the V_0^i(x̂_i) (product with independent noises for safety
    and min-exit, else the union bound; ``docs/derivations.md`` §9, §17), so the network set is not a product of
    per-subsystem sets; it contains the product ×_i {V_0^i ≥ α_i} at the equal split α_i (:func:`split_level`),
    on which the network value is ≥ ``network_lower`` ≥ α (None: some factor is empty).
    """

    alpha: float
    alpha_i: float
    network_rule: str
    n_subsystems: int
    objective: Objective
    horizon: int
    groups: list[ViabilityCells]
    network_lower: float | None
    concrete: str
    spec_name: str = ""
    spec_hash: str | None = None

    def summary(self) -> dict[str, Any]:
        """Everything but the cells (for ``--json``)."""
        return {"alpha": self.alpha, "objective": self.objective.kind, "objective_name": self.objective.name,
                "value": f"{self.objective.meaning} from each cell at j = 0 (abstract V_0, MDP row-error correction "
                         "subtracted)",
                "horizon": self.horizon,
                "network": {"rule": self.network_rule, "subsystems": self.n_subsystems, "alpha_i": self.alpha_i,
                            "split": ("alpha_i = alpha^(1/N)" if self.network_rule == "product"
                                      else "alpha_i = 1 - (1 - alpha)/N"),
                            "lower": self.network_lower,
                            "statement": (f"the network value from x̂(0) is the {self.network_rule} of the per-subsystem "
                                          "values; the product of the per-subsystem sets at alpha_i (network_index) is "
                                          "inside the network's viability set, with network value ≥ lower ≥ alpha "
                                          "there" + ("" if self.network_lower is not None else
                                                     "; empty: some subsystem has no cell with V_0 ≥ alpha_i"))},
                "concrete": self.concrete,
                "groups": [{"members": len(c.members), "first": c.members[0], "count": int(c.index.size),
                            "n_x": int(c.value.size), "network_count": int(c.network_index.size)}
                           for c in self.groups]}

    def to_dict(self) -> dict[str, Any]:
        d = self.summary()
        d = {"cfabs_viability": 1, "spec_name": self.spec_name, "spec_hash": self.spec_hash, **d,
             "groups": [c.to_dict() for c in self.groups]}
        return d

    def write(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON atomically (:func:`cfabs.store.atomic.write_file_atomic`)."""
        return write_file_atomic(path, json.dumps(self.to_dict(), indent=1) + "\n", option="--viability-out")


def viability_set(res: SynthesisResult, alpha: float) -> ViabilitySet:
    """:meth:`SynthesisResult.viability`."""
    try:
        a = float(alpha)
    except (TypeError, ValueError):
        raise UsageError(f"the viability level must be a probability in [0, 1], found {alpha!r}", "viability") from None
    if not (0.0 <= a <= 1.0):
        raise UsageError(f"the viability level must be a probability in [0, 1], found {alpha!r}; e.g. --viability 0.9",
                         "viability")
    n = len(res.subsystems)
    ai = split_level(a, n, res.network_rule)
    subs = {s.name: s for s in res.lifted.subsystems}
    cells: list[ViabilityCells] = []
    mins: list[float] = []
    for gi, g in enumerate(res.groups):
        grid = subs[g.members[0]].state_grid
        centres = grid.centres()
        v = cell_values(g)
        c = ViabilityCells(group=gi, members=list(g.members), file=g.file, value=v, centres=centres,
                           lo=centres - grid.widths / 2, hi=centres + grid.widths / 2, alpha=a, alpha_i=ai)
        cells.append(c)
        sel = v[c.network_index]
        mins += [float(sel.min()) if sel.size else math.nan] * len(g.members)
    lower = None if any(math.isnan(m) for m in mins) else network_rule_value(np.array(mins), res.network_rule)
    gr = res.guarantee
    if gr is not None and gr.objective == "safety" and gr.route == "envelope":
        concrete = ("safety on the envelope route: P(concrete network safe) ≥ the network value from every initial "
                    "state whose cells are in the sets (the envelope starts from the cell-error norm, for any x(0); "
                    "docs/derivations.md §18.3, §18.5)")
    else:
        concrete = ("abstract values only: the concrete guarantee that synthesize prints is computed for the spec's "
                    "initial state")
    return ViabilitySet(alpha=a, alpha_i=ai, network_rule=res.network_rule, n_subsystems=n, objective=res.objective,
                        horizon=res.horizon, groups=cells, network_lower=lower, concrete=concrete,
                        spec_name=res.spec.name, spec_hash=res.spec.text_hash)


def _error_correction(mdp: MDP, T: int) -> float:
    """T (n_x + 1) e for the per-entry error bound e of the stored probabilities (1 when unbounded)."""
    err = float(mdp.error_bound)
    c = T * int(mdp.shape[3]) * err if err > 0 else 0.0
    return c if math.isfinite(c) else 1.0


def _safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
