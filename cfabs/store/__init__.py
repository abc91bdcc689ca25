"""The on-disk contracts of cfabs: abstraction (MDP) directories and policy directories.

Planning and sizing (:mod:`.sizing`), the identity of subsystems (:mod:`.identity`),
raw ``.npy`` I/O (:mod:`.npyio`), chunked workers (:mod:`.workers`), the atomic
writer (:mod:`.write`, :mod:`.atomic`) and the readers with the one check that
an abstraction fits a spec (:mod:`.read`, :mod:`.fit`); the manifest schema
(:mod:`.manifest`) and the file digests verified before any data are used
(:mod:`.digest`). The formats are described in ``docs/store.md``.
"""

from .atomic import write_dir_atomic
from .identity import sharing_error, subsystem_key
from .read import Abstraction, SubsystemMDP, build_abstraction, load_abstraction, sink_reachability
from .sizing import (
    BASE_RSS,
    DEFAULT_CHUNK_BYTES,
    DEFAULT_FORMAT,
    DEFAULT_MAX_ENTRIES,
    FORMATS,
    MANIFEST,
    PRISM_MAX_ENTRIES,
    AbstractionPlan,
    SizeEstimate,
    check_plan,
    default_max_memory,
    estimate,
    fmt_bytes,
    machine_memory,
    plan_abstraction,
    storage_format,
)
from .write import BuildResult, write_abstraction

__all__ = [
    "BASE_RSS",
    "DEFAULT_CHUNK_BYTES",
    "DEFAULT_FORMAT",
    "DEFAULT_MAX_ENTRIES",
    "FORMATS",
    "MANIFEST",
    "PRISM_MAX_ENTRIES",
    "Abstraction",
    "AbstractionPlan",
    "BuildResult",
    "SizeEstimate",
    "SubsystemMDP",
    "build_abstraction",
    "check_plan",
    "default_max_memory",
    "estimate",
    "fmt_bytes",
    "load_abstraction",
    "machine_memory",
    "plan_abstraction",
    "sharing_error",
    "sink_reachability",
    "storage_format",
    "subsystem_key",
    "write_abstraction",
    "write_dir_atomic",
]
