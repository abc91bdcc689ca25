"""cfabs: compositional finite abstractions of networks of stochastic control systems.

Implements Lavaei, Soudjani, Zamani, *Compositional Abstraction of Large-Scale
Stochastic Systems: A Relaxed Dissipativity Approach* (NAHS 2020). Only the exceptions are
imported at once; every other name (``check``, ``load_spec``, ``certify`` with cvxpy, ...) is
imported on first use, so that ``cfabs --help`` and ``cfabs check`` start fast.

>>> import cfabs
>>> spec = cfabs.load_spec("specs/traffic-ring-50.yaml")
>>> cfabs.check(spec).verdict
'pass'
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .errors import (
    AbstractionError,
    CertificateError,
    CfabsError,
    DataError,
    InputError,
    LiftingError,
    SpecError,
    SpecIssue,
    SynthesisError,
    UsageError,
)

if TYPE_CHECKING:  # the lazily imported names (``_LAZY``), for type checkers
    from .certification.search import CertifyResult, apply_certificates, certify
    from .conditions.check import CheckReport, check
    from .control.controller import Controller
    from .control.export import export_controller
    from .control.synthesize import synthesize
    from .guarantee.bound import BoundReport, bound
    from .network.lift import AuxSubsystem, LiftedNetwork, lift
    from .simulation.simulate import simulate
    from .spec import Spec, load_spec, parse_spec
    from .store import SubsystemMDP, build_abstraction, load_abstraction

__version__ = "0.1.0"

#: names imported on first use, and their modules
_LAZY = {
    "CheckReport": ".conditions.check", "check": ".conditions.check",
    "AuxSubsystem": ".network.lift", "LiftedNetwork": ".network.lift", "lift": ".network.lift",
    "Spec": ".spec", "load_spec": ".spec", "parse_spec": ".spec",
    "BoundReport": ".guarantee.bound", "bound": ".guarantee.bound",
    "CertifyResult": ".certification.search", "apply_certificates": ".certification.search",
    "certify": ".certification.search",
    "Controller": ".control.controller", "export_controller": ".control.export",
    "simulate": ".simulation.simulate",
    "synthesize": ".control.synthesize",
    "SubsystemMDP": ".store", "build_abstraction": ".store", "load_abstraction": ".store",
}


def __getattr__(name: str) -> Any:
    """Import a lazily exported name (``_LAZY``) on first use."""
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "AbstractionError",
    "AuxSubsystem",
    "BoundReport",
    "CertificateError",
    "CertifyResult",
    "CfabsError",
    "CheckReport",
    "Controller",
    "DataError",
    "InputError",
    "LiftedNetwork",
    "LiftingError",
    "Spec",
    "SpecError",
    "SpecIssue",
    "SubsystemMDP",
    "SynthesisError",
    "UsageError",
    "apply_certificates",
    "bound",
    "build_abstraction",
    "certify",
    "check",
    "export_controller",
    "lift",
    "load_abstraction",
    "load_spec",
    "parse_spec",
    "simulate",
    "synthesize",
]
