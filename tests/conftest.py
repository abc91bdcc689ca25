"""Shared helpers of the foundation tests: a minimal valid spec to override field by field.

``kit.base()`` is a fresh dict of a small valid network (two scalar subsystems,
``a`` with an input and ``b`` without, swapped coupling ``w_a = x_b``,
``w_b = x_a``, certificates on both). ``kit.text(mod)`` applies ``mod`` to it and
dumps YAML with every list in flow style and every mapping in block style, so
each field sits on its own line. ``kit.pos(text, path)`` finds where a YAML path
sits in that text by walking PyYAML's node tree (independently of cfabs'
source map).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

import cfabs

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "specs"

_BASE: dict[str, Any] = {
    "version": 1,
    "name": "t",
    "M": 1,
    "horizon": 3,
    "epsilon": 0.5,
    "initial_state": 0.125,
    "subsystems": [
        {
            "name": "a",
            "A": [[0.5]],
            "B": [[1.0]],
            "D": [[0.1]],
            "R": [[1.0]],
            "sets": {"state": [[0.0, 1.0]], "input": [[0.0, 1.0]], "internal": [[0.0, 1.0]]},
            "grid": {"state": 0.25, "input": 0.5, "internal": 0.25},
            "certificate": {"Mtilde": [[1.0]], "K": [[0.0]], "kappa_hat": 0.5, "pi": 1.0,
                            "X11": [[1.0]], "X12": [[0.0]], "X22": [[0.0]]},
        },
        {
            "name": "b",
            "A": [[0.5]],
            "D": [[0.1]],
            "R": [[1.0]],
            "sets": {"state": [[0.0, 1.0]], "internal": [[0.0, 1.0]]},
            "grid": {"state": 0.25, "internal": 0.25},
            "certificate": {"Mtilde": [[1.0]], "kappa_hat": 0.5, "pi": 1.0,
                            "X11": [[1.0]], "X12": [[0.0]], "X22": [[0.0]]},
        },
    ],
    "coupling": {"G": [[0.0, 1.0], [1.0, 0.0]]},
    "network": {"mu": 1.0, "mu_bar": 0.1},
}


class _FlowListDumper(yaml.SafeDumper):
    pass


def _represent_list(dumper: yaml.SafeDumper, value: list) -> yaml.Node:
    flow = not any(isinstance(x, dict) for x in value)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", value, flow_style=flow)


_FlowListDumper.add_representer(list, _represent_list)


def dump_yaml(data: Any) -> str:
    """YAML text: mappings in block style, lists of numbers/lists in flow style."""
    return yaml.dump(data, Dumper=_FlowListDumper, sort_keys=False, default_flow_style=False)


def node_position(text: str, path: tuple, *, key: bool = False) -> tuple[int, int]:
    """1-based (line, column) of the value (or, with ``key``, the key) at ``path``."""
    node = yaml.compose(text, Loader=yaml.SafeLoader)
    key_node = None
    for part in path:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                if k.value == str(part):
                    key_node, node = k, v
                    break
            else:
                raise KeyError(f"{part!r} not in the YAML at {path}")
        elif isinstance(node, yaml.SequenceNode):
            key_node, node = None, node.value[part]
        else:
            raise KeyError(f"{part!r}: scalar reached at {path}")
    target = key_node if key else node
    return target.start_mark.line + 1, target.start_mark.column + 1


class SpecKit:
    """Builds spec texts from the minimal valid spec and inspects the errors cfabs reports."""

    source = "x.yaml"

    @staticmethod
    def base() -> dict[str, Any]:
        return copy.deepcopy(_BASE)

    def text(self, mod: Callable[[dict], Any] | None = None) -> str:
        data = self.base()
        if mod is not None:
            mod(data)
        return dump_yaml(data)

    def parse(self, text: str) -> cfabs.Spec:
        return cfabs.parse_spec(text, source=self.source)

    def error(self, text: str) -> cfabs.SpecError:
        with pytest.raises(cfabs.SpecError) as info:
            cfabs.parse_spec(text, source=self.source)
        return info.value

    def issues(self, text: str) -> list[cfabs.SpecIssue]:
        return self.error(text).issues

    def only_issue(self, text: str) -> cfabs.SpecIssue:
        issues = self.issues(text)
        assert len(issues) == 1, [i.format() for i in issues]
        return issues[0]

    def issue_at(self, text: str, path: str) -> cfabs.SpecIssue:
        found = [i for i in self.issues(text) if i.path == path]
        assert found, f"no issue at {path}; got {[i.format() for i in self.issues(text)]}"
        return found[0]

    pos = staticmethod(node_position)


@pytest.fixture
def kit() -> SpecKit:
    return SpecKit()


@pytest.fixture(scope="session")
def traffic_spec() -> cfabs.Spec:
    return cfabs.load_spec(SPECS / "traffic-ring-50.yaml")


@pytest.fixture(scope="session")
def case1_spec() -> cfabs.Spec:
    return cfabs.load_spec(SPECS / "case1-unstabilizable.yaml")


@pytest.fixture(scope="session")
def nonlinear_spec() -> cfabs.Spec:
    return cfabs.load_spec(SPECS / "nonlinear-complete-500.yaml")


@pytest.fixture(scope="session")
def motivating_spec() -> cfabs.Spec:
    return cfabs.load_spec(SPECS / "motivating-example.yaml")


@pytest.fixture
def runner() -> CliRunner:
    """A CliRunner with stdout and stderr kept apart (the one definition for every CLI test)."""
    return CliRunner()
