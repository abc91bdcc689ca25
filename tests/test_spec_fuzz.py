"""Fuzzing the spec loader and ``cfabs check`` with mutated shipped specs (issue 13).

Mutations are structural (delete, rename, duplicate or retype a key; replace a
value with a random YAML scalar, list or mapping) and on raw bytes (flip,
insert, delete, duplicate a line). ``load_spec`` must succeed or raise
``SpecError`` within 2 s; ``cfabs check`` must exit 0, 1 or 2 with no traceback.
The default run draws 240 loader and 40 CLI examples; ``-m slow`` draws more.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import cfabs
from cfabs.cli import app

SPECS = Path(__file__).resolve().parents[1] / "specs"
TEXTS = {p.name: p.read_bytes() for p in sorted(SPECS.glob("*.yaml"))}
FAST = sorted(n for n in TEXTS if "500" not in n)  # `check` on the 500-node spec takes 2 s
LIMIT_S = 2.0

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.sampled_from(["auto", "exact", "yes", "1e-6", "1.0e-9", ".inf", "-.nan", "~", "sin", "ring", "a/b", ""]),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                      max_leaves=10)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, prefix + (i,))
    return out


def _mutate(data: Any, path: tuple, op: str, value: Any) -> Any:
    parent = data
    for part in path[:-1]:
        parent = parent[part]
    last = path[-1]
    if op == "delete":
        del parent[last]
    elif op == "rename" and isinstance(parent, dict):
        parent[str(last) + "x"] = parent.pop(last)
    elif op == "duplicate" and isinstance(parent, list):
        parent.insert(last, parent[last])
    elif op == "scale" and isinstance(parent[last], (int, float)) and not isinstance(parent[last], bool):
        parent[last] = parent[last] * 10**6
    else:
        parent[last] = value
    return data


@st.composite
def structural(draw: st.DrawFn) -> bytes:
    name = draw(st.sampled_from(sorted(TEXTS)))
    data = yaml.safe_load(TEXTS[name])
    for _ in range(draw(st.integers(min_value=1, max_value=3))):
        paths = _paths(data)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        data = _mutate(data, path, draw(st.sampled_from(["delete", "rename", "duplicate", "scale", "set", "set"])), draw(values))
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, allow_unicode=draw(st.booleans())).encode()


@st.composite
def raw_bytes(draw: st.DrawFn, names: list[str] | None = None) -> bytes:
    buf = bytearray(TEXTS[draw(st.sampled_from(names or sorted(TEXTS)))])
    for _ in range(draw(st.integers(min_value=1, max_value=4))):
        i = draw(st.integers(min_value=0, max_value=len(buf) - 1))
        op = draw(st.sampled_from(["flip", "insert", "delete", "line"]))
        if op == "flip":
            buf[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            buf[i:i] = draw(st.binary(min_size=1, max_size=4) | st.sampled_from([b"&a ", b"*a", b"<<: ", b"!!", b"[", b"{", b"\t", b"\x00"]))
        elif op == "delete":
            del buf[i:i + draw(st.integers(1, 8))]
        else:
            start = buf.rfind(b"\n", 0, i) + 1
            end = buf.find(b"\n", i) + 1 or len(buf)
            buf[start:start] = buf[start:end]  # a duplicated line (often a duplicate key)
    return bytes(buf)


def _load(tmp: Path, data: bytes) -> str:
    path = tmp / "fuzz.yaml"
    path.write_bytes(data)
    t0 = time.perf_counter()
    try:
        cfabs.load_spec(path)
        outcome = "ok"
    except cfabs.SpecError as exc:
        assert exc.issues, "a SpecError lists its issues"
        outcome = "spec error"
    assert time.perf_counter() - t0 < LIMIT_S, data[:200]
    return outcome


mutants = st.one_of(structural(), raw_bytes())
_settings = {"deadline": None, "suppress_health_check": [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]}


@settings(max_examples=240, **_settings)
@given(mutants)
def test_loader_never_crashes(tmp_path, data):
    _load(tmp_path, data)


@pytest.mark.slow
@settings(max_examples=3000, **_settings)
@given(mutants)
def test_loader_never_crashes_long(tmp_path, data):
    _load(tmp_path, data)


def _check(tmp: Path, data: bytes) -> None:
    path = tmp / "fuzz.yaml"
    path.write_bytes(data)
    t0 = time.perf_counter()
    res = CliRunner().invoke(app, ["check", str(path)])
    out = res.output + (res.stderr if res.stderr_bytes is not None else "")
    assert res.exit_code in (0, 1, 2), (res.exit_code, repr(res.exception), data[:300])
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert "Traceback" not in out
    assert time.perf_counter() - t0 < 10 * LIMIT_S


@st.composite
def fast_structural(draw: st.DrawFn) -> bytes:
    return draw(structural().filter(lambda b: b"count: 500" not in b))


@settings(max_examples=40, **_settings)
@given(st.one_of(fast_structural(), raw_bytes(FAST)))
def test_check_cli_never_crashes(tmp_path, data):
    _check(tmp_path, data)


@pytest.mark.slow
@settings(max_examples=600, **_settings)
@given(st.one_of(fast_structural(), raw_bytes(FAST)))
def test_check_cli_never_crashes_long(tmp_path, data):
    _check(tmp_path, data)


# --- crashes the fuzzing found beyond the loader (in lift/grid/lmi): now located spec errors ------------------------


def _crashes_check(text: str) -> None:
    spec = cfabs.parse_spec(text)  # the spec itself is valid
    with pytest.raises(cfabs.SpecError) as info:
        cfabs.check(spec)
    assert all(i.line is not None for i in info.value.issues)  # located


def test_subnormal_ring_gain_is_a_spec_error():
    """exact_internal_grid divided by a step that underflows to 0 (ZeroDivisionError)."""
    text = TEXTS["traffic-ring-50-coarse.yaml"].decode().replace("G: {ring: {gain: 1.0}}", "G: {ring: {gain: 5.0e-324}}")
    assert "5.0e-324" in text
    _crashes_check(text)


def test_huge_D_is_a_lifting_error():
    """The lifting overflowed to inf and network_lmi's eigvalsh raised LinAlgError."""
    d = yaml.safe_load(TEXTS["case1-unstabilizable.yaml"])
    d["subsystems"][1]["D"] = 1e300
    _crashes_check(yaml.safe_dump(d))
