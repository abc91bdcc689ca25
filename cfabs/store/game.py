"""The max-min game of every subsystem of a store, for Storm (:func:`export_game`; the files: :func:`.prism.write_game`).

Kept apart from :mod:`.prism`, which the store's size estimates import, because it loads a store
(:mod:`.read`, which needs the DP's lattice reader).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..errors import UsageError
from .atomic import write_dir_atomic
from .prism import write_game
from .read import load_abstraction


def export_game(abstraction: Any, out: str | Path, *, horizon: int, init: Mapping[str, Sequence[int]] | None = None,
                safe: Mapping[str, Any] | None = None, target: Mapping[str, Any] | None = None,
                avoid: Mapping[str, Any] | None = None, force: bool = False, verify: bool = True) -> dict[str, list[str]]:
    """Write the adversarial export (:func:`write_game`) of every subsystem of an abstraction into directory ``out``.

    Files ``NNN-name.game.drn``, ``.game.props``, ``.game.json`` and ``NNN-name.sta`` per subsystem, ``NNN`` its
    position in the manifest; subsystems that share one stored MDP get one export each (their labels may differ).
    The directory is written atomically (:func:`cfabs.store.atomic.write_dir_atomic`).

    Parameters
    ----------
    abstraction : Abstraction or path
        A loaded abstraction, or the directory of ``cfabs abstract`` (loaded with ``verify``).
    out : path
    horizon : int
        T in M-steps for the bounded properties.
    init : mapping subsystem name -> cells, optional
        Cells labelled ``init`` (default: the manifest's ``init_states`` where recorded, else none).
    safe, target, avoid : mapping subsystem name -> ndarray of bool (n_x,), optional
        Objective cells per subsystem (:func:`write_game`).
    force : bool
        Replace an existing ``out``.

    Returns
    -------
    dict
        Subsystem name -> file names written.

    Raises
    ------
    UsageError, DataError, OutputExistsError
        Bad masks or horizon; an implicit lattice MDP (no rows to export: rebuild with a larger ``--max-entries``
        or another format); ``out`` exists without ``force``.
    """
    ab = abstraction if not isinstance(abstraction, (str, Path)) else load_abstraction(abstraction, verify=verify)
    subs = {s["name"]: s for s in ab.manifest["subsystems"]}
    for what, m in (("init", init), ("safe", safe), ("target", target), ("avoid", avoid)):
        unknown = sorted(set(m or {}) - set(subs))
        if unknown:
            raise UsageError(f"{what}: expected subsystem names among {sorted(subs)}, found {unknown}", what)

    def fill(tmp: Path) -> dict[str, list[str]]:
        files: dict[str, list[str]] = {}
        for k, (nm, mdp) in enumerate(ab.items()):
            cells = (init or {}).get(nm, subs[nm].get("init_states") or [])
            files[nm] = write_game(mdp, tmp, f"{k:03d}-{nm}", name=nm, horizon=horizon, init=cells,
                                   safe=(safe or {}).get(nm), target=(target or {}).get(nm), avoid=(avoid or {}).get(nm))
        return files

    return write_dir_atomic(out, fill, force=force)


__all__ = ["export_game"]
