"""docs/store.md's numpy-only reader: its ```python blocks run, and what they read is cfabs's own reader's P.

The blocks are executed in order in one namespace, in a directory holding `mdps/` (the example's path), for a
lattice store with a shared class (three identical cells, one set of files), a 2-D product-noise store (two
lattice axes), and the dense, sparse and prism formats.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from spec_texts import PLANAR, RING3, STORE_M2

from cfabs.spec import parse_spec
from cfabs.store import load_abstraction, write_abstraction

DOC = Path(__file__).resolve().parents[1] / "docs" / "store.md"
ATOL = 1e-12



def _blocks() -> list[str]:
    blocks = re.findall(r"^```python\n(.*?)^```", DOC.read_text(), flags=re.S | re.M)
    assert len(blocks) >= 4, "docs/store.md lost its python examples"
    return blocks


def _run_docs(d: Path, monkeypatch: pytest.MonkeyPatch) -> dict:
    monkeypatch.chdir(d)
    ns: dict = {"__name__": "store_docs"}
    for code in _blocks():
        exec(compile(code, str(DOC), "exec"), ns)  # noqa: S102 - the documentation's own examples
    return ns


@pytest.mark.parametrize(("text", "fmt"), [(RING3, "lattice"), (PLANAR, "lattice"), (STORE_M2, "lattice"),
                                           (STORE_M2, "dense"), (STORE_M2, "sparse"), (STORE_M2, "prism")])
def test_the_documented_reader_gives_cfabs_probabilities(tmp_path, monkeypatch, text, fmt):
    write_abstraction(parse_spec(text), tmp_path / "mdps", format=fmt, workers=1)
    ab = load_abstraction(tmp_path / "mdps")
    ns = _run_docs(tmp_path, monkeypatch)
    manifest = json.loads((tmp_path / "mdps" / "manifest.json").read_text())
    for s in manifest["subsystems"]:
        mdp = ab[s["name"]]
        ref = mdp.dense()
        ours = ns["lattice_dense"]("mdps", s["name"]) if s["format"] == "lattice" else ns["stored_dense"]("mdps", s["name"])
        assert ours.shape == ref.shape
        np.testing.assert_allclose(ours, ref, rtol=0, atol=ATOL)
        x_hat, w_hat, nu_hat = ns["points"](s)
        np.testing.assert_array_equal(x_hat, mdp.states)
        np.testing.assert_array_equal(w_hat, mdp.internal_inputs)
        np.testing.assert_array_equal(nu_hat, mdp.inputs)
    if text is RING3:  # one class: three subsystems, one set of files named after the first
        assert {tuple(s["files"]) for s in manifest["subsystems"]} == {("000-cell_1.plan.npz", "000-cell_1.C0.npy",
                                                                         "000-cell_1.S0.npy")}
    if text is PLANAR:
        assert any(int(np.load(tmp_path / "mdps" / s["files"][0])["ndim"]) == 2 for s in manifest["subsystems"])


def test_a_single_lattice_row_is_the_stored_transition(tmp_path, monkeypatch):
    write_abstraction(parse_spec(PLANAR), tmp_path / "mdps", workers=1)
    ab = load_abstraction(tmp_path / "mdps")
    ns = _run_docs(tmp_path, monkeypatch)
    mdp = ab["p"]
    nx, nw, nu, _ = mdp.shape
    for ix, iw, iu in [(0, 0, 0), (nx - 1, nw - 1, nu - 1), (nx // 2, nw // 2, 0)]:
        np.testing.assert_allclose(ns["lattice_row"](ns["open_lattice"]("mdps", "p"), ix, iw, iu), mdp.transition(ix, iw, iu),
                                   rtol=0, atol=ATOL)
