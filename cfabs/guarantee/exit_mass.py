"""Exit mass (convention 8 of docs/method.md): the worst-case probability that an abstract subsystem reaches
the sink within the horizon, open loop from the stored or in-memory MDPs, or closed loop under policies.
Derivations: docs/derivations.md §4 and §16.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..conditions.check import CheckReport
from ..dp.lattice import from_mdp
from ..dp.lattice import worst_case_exit as lattice_worst_case_exit
from ..dp.streamed import worst_case_exit
from ..errors import AbstractionError, UsageError
from ..network.lift import AuxSubsystem
from ..store.fit import open_mdps
from ..store.identity import class_key, sharing_error
from ..store.policies import PolicySet, read_policies
from ..store.read import build_abstraction
from .closed_loop import ClosedLoopExit, closed_loop_exit_mass

#: MDPs up to this many entries are built in memory when no ``mdps`` directory is given.
ON_THE_FLY_LIMIT = 20_000_000


@dataclass(frozen=True)
class ExitMass:
    """Worst-case probability that abstract subsystems reach the sink within the horizon."""

    per_subsystem: dict[str, float]
    truncation: dict[str, float]  # per-step row error (total variation): sparse cutoff + (n_x + 1)·entry error bound
    source: str  # "mdps:<dir>" or "built in memory"

    @property
    def total(self) -> float:
        """Union bound over subsystems, clamped to 1."""
        return min(1.0, float(sum(self.per_subsystem.values())))

    @property
    def truncation_total(self) -> float:
        return float(sum(self.truncation.values()))

#: (MDP per subsystem, source, per-entry sharing error, SHA-256 of the MDP manifest that was loaded or None)
Opened = tuple[dict[str, Any], str, dict[str, float], str | None]


def open_exit_mdps(report: CheckReport, mdps: str | Path | Mapping[str, Any] | None = None,
                   on_the_fly_limit: int = ON_THE_FLY_LIMIT) -> Opened | None:
    """(MDP per subsystem, source, per-entry sharing error, manifest hash) for the exit masses, or None when not
    computable.

    ``mdps`` is a directory written by ``cfabs abstract`` or a mapping from subsystem name to abstraction;
    without it, MDPs of at most ``on_the_fly_limit`` entries are built in memory.
    """
    subs = [s.aux for s in report.subsystems]
    if mdps is not None:
        fitted = open_mdps(mdps, subs, report.spec, report.lifted.M)  # manifest error_bound has the sharing error
        return dict(fitted.mdps), fitted.source, {}, fitted.manifest_sha256
    if any(a.mdp_entries() > on_the_fly_limit for a in subs):
        return None
    cache: dict[bytes, tuple[Any, AuxSubsystem]] = {}
    abstractions = {}
    sharing: dict[str, float] = {}
    for a in subs:
        k = class_key(a)
        if k not in cache:
            cache[k] = (build_abstraction(a), a)
        abstractions[a.name], rep_aux = cache[k]
        # a member built from another (equal to 12 digits) subsystem's MDP: bound the difference per entry
        sharing[a.name] = 0.0 if rep_aux is a else float(sharing_error(rep_aux, a))
    return abstractions, "built in memory", sharing, None


def _worst_case(ab: Any, horizon: int, progress: Callable[[int], None] | None,
                max_memory: int | None = None) -> np.ndarray:
    """Open-loop worst-case exit per state: the implicit lattice DP when it applies, else streamed rows."""
    try:
        plan, lat = from_mdp(ab)
    except AbstractionError:
        return worst_case_exit(ab, horizon, progress=progress)
    return lattice_worst_case_exit(plan, lat, horizon, progress=progress, max_memory=max_memory)


def exit_mass(report: CheckReport, cells: list[int], horizon: int,
              mdps: str | Path | Mapping[str, Any] | None = None,
              on_the_fly_limit: int = ON_THE_FLY_LIMIT,
              progress: Callable[[str, int, int], None] | None = None, opened: Opened | None = None,
              max_memory: int | None = None) -> ExitMass | None:
    """Worst-case sink probabilities per subsystem (convention 8), or None when not computable.

    MDPs as :func:`open_exit_mdps` (or already ``opened``). ``progress(message, done, total)`` is called with
    ``done`` of the ``total`` subsystems finished: after each one, and at each DP step of a programme (members
    sharing one stored MDP share its programme, so most subsystems of a large network take no time).
    """
    subs = [s.aux for s in report.subsystems]
    got = opened if opened is not None else open_exit_mdps(report, mdps, on_the_fly_limit)
    if got is None:
        return None
    abstractions, source, sharing, _ = got
    values: dict[int, np.ndarray] = {}
    per: dict[str, float] = {}
    trunc: dict[str, float] = {}
    N = len(subs)
    for i, (a, cell) in enumerate(zip(subs, cells)):
        ab = abstractions[a.name]
        key = id(getattr(ab, "_backend", ab))  # members sharing one stored MDP share its backend
        if key not in values:
            step = None if progress is None else (
                lambda t, name=a.name, i=i: progress(f"exit mass ({name}, DP {t}/{horizon})", i, N))
            values[key] = _worst_case(ab, horizon, step, max_memory)
        per[a.name] = float(values[key][cell])
        # per step a row of the stored MDP differs from eq:trans_prob by at most its truncation
        # (sparse cutoff) plus (n_x + 1) times the per-entry error bound, in total variation
        entry_error = float(ab.error_bound) + sharing.get(a.name, 0.0)
        trunc[a.name] = float(ab.truncation) + ab.shape[3] * entry_error
        if progress is not None:
            progress("exit mass", i + 1, N)
    return ExitMass(per_subsystem=per, truncation=trunc, source=source)


def _closed_loop(rep: CheckReport, cells: list[int], T: int, mdps: Any, opened: Opened | None,
                 policies: str | Path | PolicySet | None, input: Any, adversary: str,
                 max_memory: int | None = None,
                 progress: Callable[[str, int, int], None] | None = None) -> ClosedLoopExit | None:
    """The closed-loop exit mass under policies or a fixed ν̂ (None when neither is given); ``progress`` as
    :func:`cfabs.guarantee.closed_loop.closed_loop_exit_mass`."""
    if policies is None and input is None:
        return None
    if policies is not None and input is not None:
        raise UsageError("give either policies or a fixed input, not both", "policies")
    if opened is None:
        raise UsageError("the closed-loop exit mass needs the MDPs: pass --mdps DIR", "mdps")
    ps = policies
    if progress is not None:
        progress("reading the policies" if policies is not None else "closed-loop exit mass", 0, 0)
    if policies is not None and not isinstance(policies, PolicySet):
        # paired with the MDP manifest that was verified and loaded, not one re-read from the path (issue 22)
        ps = read_policies(policies, rep.spec, mdps if isinstance(mdps, (str, Path)) else None,
                           mdp_manifest_hash=opened[3])
    return closed_loop_exit_mass(rep.lifted, opened[0], cells, T, policies=ps,  # type: ignore[arg-type]
                                 fixed=input, adversary=adversary, max_memory=max_memory, progress=progress)
