"""One system alone (issue 15 item 4): no D, no G, no internal set, no network block.

Every command runs on ``specs/single-system.yaml`` through the CLI. The bound is compared
with ``Eq_25`` evaluated by hand from the certificate printed in the spec (M̃ = I, κ̂ = 0.8,
π = 1): α = 1, κ = 1 − κ̂, ψ = (1 + 2/π) q², q = ½‖(δ, δ)‖, no β terms.
"""

from __future__ import annotations

import json
import math

import numpy as np
from helpers_bound import SPECS, eq25
from helpers_cli import invoke

from cfabs.spec import load_spec, parse_spec

SINGLE = SPECS / "single-system.yaml"


def test_check_passes_with_the_local_lmi_alone(runner):
    res = invoke(runner, "check", SINGLE, "--json")
    assert res.exit_code == 0, res.stdout + res.stderr
    out = json.loads(res.stdout)
    sub = out["subsystems"][0]
    assert sub["D_aux"] == [[], []] and sub["grid"]["internal_inputs"] == 1
    assert out["network"]["mu_bar"]["status"] == "not needed"
    assert out["network"]["compositional_lmi"]["holds"]
    # the local margin by hand: λmin(κ̂ I − (1 + π) AᵀA)
    A = np.array([[0.6, 0.1], [0.0, 0.5]])
    want = float(np.linalg.eigvalsh(0.8 * np.eye(2) - 2.0 * A.T @ A)[0])
    assert math.isclose(sub["local_lmi"]["margin"], want, rel_tol=1e-9)
    assert sub["c_aux"] == [0.05, -0.02]


def test_bound_is_eq25_of_the_single_system(runner):
    res = invoke(runner, "bound", SINGLE, "--json")
    assert res.exit_code == 0, res.stdout + res.stderr
    out = json.loads(res.stdout)
    q = 0.5 * math.hypot(0.1, 0.1)
    psi = (1 + 2 / 1.0) * q ** 2
    V0 = 2 * 0.05 ** 2  # x(0) = 0 lies on a cell edge: x̂(0) = (0.05, 0.05)
    want, branch = eq25(V0, 0.5 ** 2, psi, 1 - 0.8, 5)
    assert math.isclose(out["bound"], want, rel_tol=1e-12)
    assert out["branch"] == branch and out["psi_beta"] == 0.0
    assert any("single system" in n for n in out["notes"])


def test_certify_writes_a_spec_that_checks(runner, tmp_path):
    dst = tmp_path / "certified.yaml"
    res = invoke(runner, "certify", SINGLE, "--all", "--out", dst)
    assert res.exit_code == 0, res.stdout + res.stderr
    cert = load_spec(dst).subsystems[0].certificate
    assert cert is not None and cert.X11 is not None and cert.X11.shape == (0, 0)
    assert invoke(runner, "check", dst).exit_code == 0
    assert "X11:" not in dst.read_text()  # nothing to write without internal inputs


def test_abstract_and_synthesize(runner, tmp_path):
    mdps, pols = tmp_path / "mdps", tmp_path / "pol"
    res = invoke(runner, "abstract", SINGLE, "--out", mdps)
    assert res.exit_code == 0, res.stdout + res.stderr
    manifest = json.loads((mdps / "manifest.json").read_text())
    assert manifest["subsystems"][0]["shape"][:3] == [400, 1, 4]
    res = invoke(runner, "bound", SINGLE, "--mdps", mdps, "--json")
    assert res.exit_code == 0
    assert json.loads(res.stdout)["combined_bound"] < 0.5
    res = invoke(runner, "synthesize", SINGLE, "--mdps", mdps, "--safe", "[[-1, 1], [-1, 1]]", "--eps", "0.3",
                 "--out", pols)
    assert res.exit_code == 0, res.stdout + res.stderr
    assert (pols / "manifest.json").exists()


def test_coupling_is_required_with_internal_inputs():
    text = SINGLE.read_text().split("    certificate:")[0].replace("    R: [[0.05", "    D: [[1.0], [0.0]]\n    R: [[0.05")
    try:
        parse_spec(text)
    except ValueError as exc:
        assert "coupling" in str(exc) and "required key is missing" in str(exc)
    else:
        raise AssertionError("a subsystem with D and no coupling was accepted")
