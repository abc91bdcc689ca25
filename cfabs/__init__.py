"""cfabs: compositional finite abstractions of networks of stochastic control systems.

Implements Lavaei, Soudjani, Zamani, *Compositional Abstraction of Large-Scale
Stochastic Systems: A Relaxed Dissipativity Approach* (NAHS 2020).

>>> import cfabs
>>> spec = cfabs.load_spec("specs/traffic-ring-50.yaml")
>>> report = cfabs.check(spec)
>>> report.verdict
'pass'
"""

from .bound import BoundReport, bound
from .certify import CertifyResult, apply_certificates, certify
from .check import CheckReport, check
from .controller import Controller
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
from .lift import AuxSubsystem, LiftedNetwork, lift
from .simulate import simulate
from .spec import Spec, load_spec, parse_spec
from .store import SubsystemMDP, build_abstraction, load_abstraction
from .synthesize import synthesize

__version__ = "0.1.0"

__all__ = [
    "AuxSubsystem",
    "BoundReport",
    "CertifyResult",
    "CertificateError",
    "CfabsError",
    "CheckReport",
    "Controller",
    "LiftedNetwork",
    "LiftingError",
    "SynthesisError",
    "UsageError",
    "DataError",
    "InputError",
    "AbstractionError",
    "Spec",
    "SpecError",
    "SpecIssue",
    "SubsystemMDP",
    "apply_certificates",
    "bound",
    "build_abstraction",
    "certify",
    "check",
    "lift",
    "load_abstraction",
    "load_spec",
    "parse_spec",
    "simulate",
    "synthesize",
]
