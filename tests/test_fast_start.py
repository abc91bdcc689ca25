"""Fast start (issue 16): heavy modules are imported only by the commands that use them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("cvxpy", "scipy.stats", "scipy.linalg", "scipy.special", "scipy.signal", "matplotlib", "stormpy")


def _loaded_after(statement: str) -> list[str]:
    code = f"import sys, json\n{statement}\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("statement", ["import cfabs", "import cfabs.cli.check", "import cfabs.cli", "import cfabs.cli.main"])
def test_light_imports_pull_no_heavy_module(statement):
    assert _loaded_after(statement) == []


def test_lazy_api_names_resolve_to_the_functions():
    """cfabs.certify / cfabs.bound are the functions, even after their submodules were imported."""
    out = _loaded_after("import cfabs, cfabs.bound, cfabs.certify\n"
                        "assert callable(cfabs.bound) and cfabs.bound.__module__ == 'cfabs.bound'\n"
                        "assert callable(cfabs.certify) and cfabs.certify.__module__ == 'cfabs.certify'\n"
                        "from cfabs.certify import CertifyResult\nassert cfabs.CertifyResult is CertifyResult")
    assert "cvxpy" in out  # certify itself does need cvxpy
