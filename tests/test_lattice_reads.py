"""The lattice DP reads a stored per-x̂ lattice once per programme when the memory plan keeps every x̂'s lattices
(``keep_x``), not at every step and chunk (BAS 4-D on 0.1-wide cells: 107 s, 56 s of it system time, -> 27 s)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import cfabs
from cfabs.dp import lattice_table
from cfabs.store import npyio
from cfabs.store.write import write_abstraction

ROOT = Path(__file__).resolve().parents[1]
SAFE = "[[19.5, 20.5], [19.5, 20.5], [-inf, inf], [-inf, inf]]"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    d = tmp_path_factory.mktemp("bas")
    spec = cfabs.load_spec(ROOT / "specs" / "arch" / "bas-4d-v1.yaml")
    write_abstraction(spec, d / "m", workers=1)
    return spec, d / "m"


def _run(spec, mdps, monkeypatch, *, keep: bool):
    calls = []
    read = npyio.NpyFile.read

    def counted(self, start, stop):
        calls.append((str(self.file.path), start, stop))
        return read(self, start, stop)

    monkeypatch.setattr(npyio.NpyFile, "read", counted)
    if not keep:
        monkeypatch.setattr(lattice_table, "CACHE_SHARE", 0.0)  # keep_x off: the rows are read per chunk and step
    res = cfabs.synthesize(spec, mdps, SAFE, guarantee=False, epsilon=0.0)
    monkeypatch.undo()
    return res, calls


def test_stored_lattices_are_read_once_and_give_the_same_values(store, monkeypatch):
    spec, mdps = store
    kept, calls_kept = _run(spec, mdps, monkeypatch, keep=True)
    fresh, calls_fresh = _run(spec, mdps, monkeypatch, keep=False)
    lattice_reads = [c for c in calls_kept if ".C" in Path(c[0]).name or ".S" in Path(c[0]).name]
    assert lattice_reads, "the BAS store has per-x̂ lattice files"
    assert len({c[0] for c in lattice_reads}) == len(lattice_reads)  # each file read once
    assert len(calls_fresh) > len(calls_kept)
    for g_new, g_old in zip(kept.groups, fresh.groups):
        np.testing.assert_array_equal(g_new.value, g_old.value)
        np.testing.assert_array_equal(g_new.policy, g_old.policy)
