"""--help: exit codes, plain value labels, required options, and the same options as README; dead-end hints."""

from __future__ import annotations

import json
import math
import re

import pytest
import typer.main
from conftest import REPO
from helpers_cli import invoke

from cfabs.cli.main import app
from cfabs.conditions.diagnose import bound_terms
from cfabs.guarantee.constants import theorem_bound

COMMANDS = typer.main.get_command(app).commands  # type: ignore[attr-defined]
README = (REPO / "docs" / "reference.md").read_text()  # the commands' reference (moved out of README.md, issue 24)


def options(name: str) -> set[str]:
    return {o for p in COMMANDS[name].params for o in p.opts if o.startswith("--")} - {"--help"}


def readme_text(name: str) -> str:
    """The README's section ``### `cfabs NAME` ...`` and the commands-table row of NAME."""
    row = "\n".join(line for line in README.splitlines() if line.startswith(f"| `cfabs {name} "))
    m = re.search(rf"^### `cfabs {name}`.*?(?=^##)", README, flags=re.M | re.S)
    return row + "\n" + (m.group(0) if m else "")


def usage_options(name: str) -> set[str]:
    """Options on the README's usage lines of NAME (table row, indented synopsis, `$ cfabs NAME` lines)."""
    text = readme_text(name)
    lines = [line for line in text.splitlines()
             if line.startswith((f"| `cfabs {name} ", f"    cfabs {name} ", f"$ cfabs {name} ", "                 "))]
    return set(re.findall(r"--[A-Za-z][A-Za-z-]*", "\n".join(lines)))


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_lists_exit_codes_and_plain_labels(runner, name):
    r = invoke(runner, name, "--help")
    assert r.exit_code == 0
    text = " ".join(r.output.split())
    for code in ("0 success", "1 a condition fails", "2 invalid", "70 internal error", "130 interrupted"):
        assert code in text, (name, code)
    assert not re.search(r"<(bool|str|int|float|path|int range|float range)>", r.output), r.output


@pytest.mark.parametrize("name", sorted(set(COMMANDS) - {"schema"}))
def test_readme_and_help_list_the_same_options(name):
    documented = set(re.findall(r"--[A-Za-z][A-Za-z-]*", readme_text(name)))
    missing = options(name) - documented
    assert not missing, f"README's section of `cfabs {name}` does not mention {sorted(missing)}"
    unknown = usage_options(name) - options(name)
    assert not unknown, f"README's usage of `cfabs {name}` shows options that do not exist: {sorted(unknown)}"


def test_synthesize_safe_is_required_for_safety(runner, tmp_path):
    """--safe is optional for --objective min-exit / reach-avoid, and a usage error (exit 2) without it for safety."""
    safe = next(p for p in COMMANDS["synthesize"].params if "--safe" in p.opts)
    assert not safe.required and "required for --objective safety" in (safe.help or "")
    r = invoke(runner, "synthesize", REPO / "specs" / "traffic-ring-50-coarse.yaml", "--mdps", tmp_path)
    assert r.exit_code == 2 and "--safe" in r.output


@pytest.mark.parametrize("V0,alpha,psi_l,psi_b,kappa,T", [(0.1, 0.25, 0.3, 0.1, 0.05, 7), (0.0, 0.01, 0.02, 0.001, 0.6, 5),
                                                          (0.002, 0.25, 1e-4, 3e-5, 0.0165, 7)])
def test_bound_terms_recompose_eq25(V0, alpha, psi_l, psi_b, kappa, T):
    """Branch 2 is a sum of the V0 and ψ terms; branch 1 is 1 − (1 − V0/α)(1 − ψ-term) (closed forms of Eq_25)."""
    raw, branch = theorem_bound(V0, alpha, psi_l + psi_b, kappa, T)
    t = bound_terms(V0, alpha, psi_l, psi_b, kappa, T, branch)
    psi = t.grid + t.internal
    expect = 1 - (1 - t.initial) * (1 - psi) if branch == 1 else t.initial + psi
    assert math.isclose(raw, expect, rel_tol=1e-12)
    assert math.isclose(t.grid / max(t.internal, 1e-300), psi_l / psi_b, rel_tol=1e-12)


def test_vacuous_bound_names_the_dominant_term(runner, tmp_path):
    """The traffic ring (printed certificate holds) at ε = 0.05: the state-grid ψ term dominates, printed as in Eq_25."""
    spec = REPO / "specs" / "traffic-ring-50.yaml"
    r = invoke(runner, "bound", spec, "--eps", 0.05)
    assert r.exit_code == 1, r.output
    assert "P(close) ≥ 0.000%" not in r.output
    text = " ".join(r.output.split())
    assert "vacuous" in text and "dominant: ψ (state grids, δ)" in text and "--sweep" in text
    d = json.loads(invoke(runner, "bound", spec, "--eps", 0.05, "--json").stdout)
    assert d["branch"] == 2
    k, T = d["kappa"], d["horizon"]
    psi_term = d["psi"] / (k * d["alpha_eps"]) * (1 - (1 - k) ** T)  # branch 2 of Eq_25, by hand
    assert f"ψ {psi_term:.3g}," in text
    r = invoke(runner, "certify", spec, "--eps", 0.05, "--out", tmp_path / "c.yaml")  # certificates given: verified
    text = " ".join(r.output.split())
    assert "P(close) ≥ 0.000%" not in text and "dominant: ψ (state grids, δ)" in text


NONLINEAR_NO_INPUT = """\
version: 1
name: nl
M: 1
horizon: 5
epsilon: 0.5
initial_state: 0.0
subsystems:
  - name: n
    count: 2
    A: [[1.0]]
{B}    D: [[0.1]]
    R: [[0.05]]
    nonlinear: {{E: [[0.1]], F: [[0.1]], phi: sin, slope: [-1.0, 1.0]}}
    sets: {{state: [[-1.0, 1.0]]{U}}}
    grid: {{state: 0.05, {V}internal: 0.01}}
coupling:
  G: [[0, 0.1], [0.1, 0]]
"""


def test_infeasible_certify_names_the_local_lmi_and_what_helps(runner, tmp_path):
    """A nonlinear class without input (Ã' = 0.99 after the loop transformation, but E·F couples): no certificate.

    certify names each subsystem's Eq_88a with its violation and suggests an input; with that input it certifies.
    """
    spec = tmp_path / "nl.yaml"
    spec.write_text(NONLINEAR_NO_INPUT.format(B="", U="", V=""))
    r = invoke(runner, "certify", spec, "--out", tmp_path / "c.yaml")
    assert r.exit_code == 1, r.output
    text = " ".join(r.output.split())
    for name in ("n_1", "n_2"):
        m = re.search(rf"{name}: its local LMI \(eq\. \(5\.7\)\) is violated by ([0-9.e-]+) at the best κ̂ = [0-9.]+, π = [0-9.]+", text)
        assert m and float(m.group(1)) > 1e-6, text
    assert "an input (B, sets.input, grid.input)" in text
    spec.write_text(NONLINEAR_NO_INPUT.format(B="    B: [[1.0]]\n", U=", input: [[-0.5, 0.5]]", V="input: 0.25, "))
    r = invoke(runner, "certify", spec, "--out", tmp_path / "c.yaml")
    assert r.exit_code == 0, r.output


#: TeX labels of the paper's source (docs/method.md maps them to printed numbers) and the bare convention
#: numbers of docs/method.md: --help speaks in printed numbers ("Theorem 3.2", "eq. (3.4)", "Algorithm 1")
TEX_LABEL = re.compile(r"\b(Eq_\w+|Thm_\w+|Con_?\d\w*|Def_\w+|As_\w+|Lemma1)\b|algo:|eq:[A-Za-z]|overall-error"
                       r"|(?<!method\.md, )\bconvention \d")


@pytest.mark.parametrize("name", [None, *sorted(COMMANDS)])
def test_help_cites_printed_numbers_not_tex_labels(runner, name):
    r = invoke(runner, *([name] if name else []), "--help")
    assert r.exit_code == 0
    text = " ".join(r.stdout.split())  # rich wraps lines; labels must not hide behind a line break
    assert not TEX_LABEL.search(text), TEX_LABEL.search(text)


def test_the_label_pattern_catches_what_the_help_showed_before():
    for old in ("(algo:MC_app)", "Eq_25 bound", "(Thm_1a, Eq_25)", "on its MDP (convention 9).", "Con_1a", "Con111"):
        assert TEX_LABEL.search(old), old
    assert not TEX_LABEL.search("eq. (3.4), Theorem 3.2, Algorithm 1, docs/method.md, convention 9")
