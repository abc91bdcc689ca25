"""specs/arch/*.yaml: the ARCH-COMP stochastic benchmarks (docs/arch-comp.md).

Every spec loads and ``cfabs check`` exits with the code its header declares (``# expect: check N``);
per family, the spec's matrices equal the source's definition, recomputed here from the source's own
numbers (the integrator chain from Ts; the others from the numbers printed in the cited files), atol 1e-12.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from helpers_cli import invoke
from typer.testing import CliRunner

from cfabs.spec import load_spec

ARCH = Path(__file__).resolve().parents[1] / "specs" / "arch"
SPECS = sorted(ARCH.glob("*.yaml"))
ATOL = 1e-12


def _expected_rc(path: Path) -> int:
    m = re.search(r"^# expect: check (\d+)\s*$", path.read_text(), re.MULTILINE)
    assert m, f"{path.name}: no '# expect: check N' line in its header"
    return int(m.group(1))


def test_the_benchmarks_are_there() -> None:
    names = {p.stem for p in SPECS}
    assert {"integrator-chain-2d", "bas-4d-v1", "bas-4d-v2", "bas-7d", "anaesthesia-3d"} <= names


@pytest.mark.parametrize("path", SPECS, ids=lambda p: p.stem)
def test_check_exit_code_is_the_declared_one(runner: CliRunner, path: Path) -> None:
    text = path.read_text()
    assert re.search(r"^# .*[Ss]ource", text, re.MULTILINE), "the header cites its source"
    load_spec(path)
    res = invoke(runner, "check", path)
    assert res.exit_code == _expected_rc(path), res.output


def _sub(name: str, i: int = 0):  # noqa: ANN202 - a spec subsystem
    return load_spec(ARCH / f"{name}.yaml").subsystems[i]


def _close(a: object, b: object) -> None:
    np.testing.assert_allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=0, atol=ATOL)


def test_integrator_chain_is_the_discretised_double_integrator() -> None:
    # getChainOfIntegLtiSystem(2, Ts, ...) / IMPaCT IC_*.cpp / integrator_chain.jl: x_i += sum_j Ts^(j-i)/(j-i)! x_j,
    # input gain Ts^(n-i+1)/(n-i+1)!, noise variance 0.01 per axis
    ts, n = 0.1, 2
    A = np.array([[ts ** (j - i) / math.factorial(j - i) if j >= i else 0.0 for j in range(n)] for i in range(n)])
    B = np.array([[ts ** (n - i) / math.factorial(n - i)] for i in range(n)])
    s = _sub("integrator-chain-2d")
    _close(s.A, A)
    _close(s.B, B)
    _close(s.R @ s.R.T, 0.01 * np.eye(2))
    assert load_spec(ARCH / "integrator-chain-2d.yaml").horizon == 5


BAS4_A = [[0.6682, 0, 0.02632, 0], [0, 0.6830, 0, 0.02096], [1.0005, 0, -0.000499, 0], [0, 0.8004, 0, 0.1996]]
BAS4_B = [[0.1320], [0.1402], [0], [0]]
BAS4_SIGMA = [0.0774, 0.0774, 0.3872, 0.3098]


def test_bas_4d_variants_follow_their_sources() -> None:
    v1, v2 = _sub("bas-4d-v1"), _sub("bas-4d-v2")
    for s in (v1, v2):
        _close(s.A, BAS4_A)
        _close(s.B, BAS4_B)
    # v1, SReachTools buildingAutomationSystem4D.m: dist_mu = [3.3378; ...], cov = diag(Sigma).^2 (gains)
    _close(v1.c, [3.3378, 2.9272, 13.0207, 10.4166])
    _close(v1.R @ v1.R.T, np.diag(BAS4_SIGMA) ** 2)
    # v2, IMPaCT BA_4d.cpp: Q = {3.4378, ...}, sigma = sqrt(...) (variances)
    _close(v2.c, [3.4378, 2.9272, 13.0207, 10.4166])
    _close(v2.R @ v2.R.T, np.diag(BAS4_SIGMA))


def test_bas_7d_network_reassembles_the_monolithic_model() -> None:
    # IMPaCT ex_7DBAS-S/BAS7D.cpp: A, std = sqrt(1/p_i)
    A = np.array([[0.9678, 0, 0.0036, 0, 0.0036, 0, 0.0036], [0, 0.9682, 0, 0.0034, 0, 0.0034, 0.0034],
                  [0.0106, 0, 0.9494, 0, 0, 0, 0], [0, 0.0097, 0, 0.9523, 0, 0, 0], [0.0106, 0, 0, 0, 0.9494, 0, 0],
                  [0, 0.0097, 0, 0, 0, 0.9523, 0], [0.0106, 0.0097, 0, 0, 0, 0, 0.9794]])
    p = [51.2821, 50.0, 21.7865, 23.5294, 25.1889, 26.5252, 91.7431]
    spec = load_spec(ARCH / "bas-7d.yaml")
    G = spec.G.toarray() if hasattr(spec.G, "toarray") else np.asarray(spec.G)
    D = np.zeros((7, 7))
    for i, s in enumerate(spec.subsystems):
        D[i, i] = float(np.asarray(s.D).item())
    whole = np.diag([float(np.asarray(s.A).item()) for s in spec.subsystems]) + D @ G
    _close(whole, A)
    _close([float(np.asarray(s.R).item()) ** 2 for s in spec.subsystems], [1 / x for x in p])


def test_anaesthesia_matrices() -> None:
    # IMPaCT ARCH-COMP/2025/AS/AS.cpp: x+ = A x + b (u0 + u1), variance 0.001 per axis
    A = [[0.8192, 0.03412, 0.01265], [0.01646, 0.9822, 0.0001], [0.0009, 0.00002, 0.9989]]
    b = np.array([[0.01883], [0.0002], [0.00001]])
    s = _sub("anaesthesia-3d")
    _close(s.A, A)
    _close(s.B, np.hstack([b, b]))
    _close(s.R @ s.R.T, 0.001 * np.eye(3))


def test_2025_simplified_instances() -> None:
    pd = _sub("package-delivery-2d")  # PD_target_p1.cpp: 0.9 x1 + 1.4 u1, 0.8 x2 + 1.4 u2, variance 0.02
    _close(pd.A, np.diag([0.9, 0.8]))
    _close(pd.B, 1.4 * np.eye(2))
    _close(pd.R @ pd.R.T, 0.02 * np.eye(2))
    pr = _sub("patrol-robot-2d")  # PR_minimal.cpp: x + 2 u0 (cos u1, sin u1), sigma = sqrt(1/1.3333)
    _close(pr.A, np.eye(2))
    _close(pr.B, np.eye(2))
    _close(pr.R @ pr.R.T, np.eye(2) / 1.3333)
