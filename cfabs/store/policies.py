"""The policy directory of ``cfabs synthesize``: one manifest, one ``.npz`` per policy group, one reader."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError, SynthesisError
from ..spec import Spec
from .atomic import write_dir_atomic
from .sizing import MANIFEST

POLICY_MANIFEST = "manifest.json"


def _json_box(box: np.ndarray) -> list[list[float | str]]:
    return [[_json_num(v) for v in row] for row in np.asarray(box, dtype=float)]


def _json_num(v: float) -> float | str:
    return float(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")


def write_policy_dir(out: str | Path, fill: Callable[[Path], None], *, force: bool = False) -> Path:
    """Create directory ``out`` by ``fill(tmp)`` atomically (:func:`cfabs.atomic.write_dir_atomic`).

    Raises
    ------
    SynthesisError
        ``out`` exists and ``force`` is false.
    """
    write_dir_atomic(out, fill, force=force, error=SynthesisError)
    return Path(out)


@dataclass
class PolicySet:
    """Policies read from a directory: manifest and per-subsystem arrays (identical subsystems share arrays)."""

    path: Path
    manifest: dict[str, Any]
    policy: dict[str, np.ndarray]
    inputs: dict[str, np.ndarray]
    value: dict[str, np.ndarray]

    @property
    def horizon(self) -> int:
        return int(self.manifest["horizon"])

    @property
    def objective(self) -> dict[str, Any]:
        """The synthesis objective recorded in the manifest (``{"kind": "safety"}`` for older directories)."""
        obj = self.manifest.get("objective")
        return dict(obj) if isinstance(obj, dict) else {"kind": "safety"}


def read_policies(path: str | Path, spec: Spec | None = None, mdps: str | Path | None = None) -> PolicySet:
    """Read ``policies/`` and check it against ``spec`` (and the MDP directory ``mdps``) by hash.

    Raises
    ------
    DataError
        Missing or malformed files, or a spec / MDP manifest hash that differs from the one recorded.
    """
    d = Path(path)
    mf = d / POLICY_MANIFEST
    if not mf.is_file():
        raise DataError(f"{d} holds no policies ({POLICY_MANIFEST} missing); create them with `cfabs synthesize`",
                                  str(d))
    try:
        man = json.loads(mf.read_text(encoding="utf-8"))
        entries = man["subsystems"]
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"cannot read {mf}: {exc}", str(mf)) from None
    if spec is not None and man.get("spec_hash") != spec.text_hash:
        raise DataError(f"the policies in {d} were synthesized for another spec (sha256 "
                                  f"{str(man.get('spec_hash'))[:12]}…, this spec {spec.text_hash[:12]}…); run "
                                  "`cfabs synthesize` again", str(mf))
    if mdps is not None:
        got = hashlib.sha256((Path(mdps) / MANIFEST).read_bytes()).hexdigest()
        if man.get("mdp_manifest_hash") != got:
            raise DataError(f"the policies in {d} were synthesized on other MDPs than {mdps}; run "
                                      "`cfabs synthesize` again", str(mf))
    cache: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    pol, inp, val = {}, {}, {}
    for name, e in entries.items():
        f = str(e.get("file", ""))
        if f not in cache:
            try:
                with np.load(d / f, allow_pickle=False) as z:
                    cache[f] = (np.asarray(z["policy"]), np.asarray(z["inputs"], dtype=float), np.asarray(z["value"]))
            except (OSError, ValueError, KeyError) as exc:
                raise DataError(f"cannot read the policy of {name!r} ({d / f}): {exc}", str(mf)) from None
        pol[name], inp[name], val[name] = cache[f]
    return PolicySet(path=d, manifest=man, policy=pol, inputs=inp, value=val)


@dataclass(frozen=True)
class Policy:
    """A synthesized policy of one abstract subsystem (the contract of ``cfabs synthesize``).

    Attributes
    ----------
    policy : ndarray of int, shape (T, n_x)
        Input index at M-step t for abstract state index x.
    inputs : ndarray, shape (n_u, m)
        Representative inputs ν̂.
    value : ndarray or None, shape (T + 1, n_x)
    """

    name: str
    policy: np.ndarray
    inputs: np.ndarray
    value: np.ndarray | None = None


def load_policies(path: str | Path) -> tuple[dict[str, Policy], dict[str, Any]]:
    """Read ``policies/manifest.json`` and each subsystem's ``.npz``.

    Returns
    -------
    (dict name -> Policy, manifest dict)

    Raises
    ------
    DataError
        Missing or malformed manifest or policy files.
    """
    ps = read_policies(path)  # the one reader of the synthesize contract
    out: dict[str, Policy] = {}
    for name, pol in ps.policy.items():
        pol = np.asarray(pol)
        inputs = np.asarray(ps.inputs[name], dtype=float)
        if pol.ndim != 2 or not np.issubdtype(pol.dtype, np.integer):
            raise DataError(f"{name}: 'policy' must be an integer array (T, n_x), found {pol.dtype} {pol.shape}",
                            str(Path(path) / POLICY_MANIFEST))
        if inputs.ndim == 1:
            inputs = inputs.reshape(-1, 1)
        out[str(name)] = Policy(str(name), pol, inputs, np.asarray(ps.value[name], dtype=float))
    return out, ps.manifest
