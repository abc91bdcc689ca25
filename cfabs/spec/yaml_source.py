"""Read YAML while remembering where every value sits in the file, refusing what a spec never needs.

PyYAML's composer keeps marks on nodes, so we compose once, build the plain
Python data from the same nodes, and keep a table from YAML path to position.
The loader is hardened against hostile input: explicit tags, merge keys,
recursive aliases, nesting deeper than a cap and alias expansion beyond a node
budget ("billion laughs") are located :class:`SpecError` issues. Booleans follow
YAML 1.2 (only ``true``/``false``; ``yes``/``no``/``on``/``off`` stay strings).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.events import AliasEvent, MappingEndEvent, ScalarEvent, SequenceEndEvent, SequenceStartEvent
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode
from yaml.parser import Parser
from yaml.reader import Reader
from yaml.resolver import Resolver
from yaml.scanner import Scanner

from ..errors import SpecError, SpecIssue

Path = tuple[str | int, ...]
Position = tuple[int | None, int | None]

_BOOL_TAG = "tag:yaml.org,2002:bool"
_MERGE_TAG = "tag:yaml.org,2002:merge"


@dataclass
class SourceMap:
    """Positions (1-based line, column) of values and mapping keys by YAML path."""

    values: dict[Path, tuple[int, int]] = field(default_factory=dict)
    keys: dict[Path, tuple[int, int]] = field(default_factory=dict)
    names: dict[int, str] = field(default_factory=dict)  # subsystems[k].name, to name a subsystem in messages

    def subject(self, path: Path) -> str | None:
        """The name of the subsystem ``path`` lies in (``('subsystems', 3, 'A')`` -> ``'room4'``), if it has one."""
        if len(path) >= 2 and path[0] == "subsystems" and isinstance(path[1], int):
            return self.names.get(path[1])
        return None

    def locate(self, path: Path, *, key: bool = False) -> Position:
        """Position of ``path`` or of its longest known prefix."""
        p = tuple(path)
        if key and p in self.keys:
            return self.keys[p]
        while p:
            if p in self.values:
                return self.values[p]
            p = p[:-1]
        return self.values.get((), (None, None))


def format_path(path: Path) -> str:
    """``('subsystems', 0, 'A')`` -> ``subsystems[0].A``."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


class _Resolver(Resolver):
    """PyYAML's resolver with YAML 1.2 booleans (no ``yes``/``no``/``on``/``off``)."""

    yaml_implicit_resolvers = {
        ch: [(tag, rx) for tag, rx in rules if tag != _BOOL_TAG] for ch, rules in Resolver.yaml_implicit_resolvers.items()
    }


_Resolver.add_implicit_resolver(_BOOL_TAG, re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF"))


class _Refused(yaml.MarkedYAMLError):
    """A YAML construct a spec never needs, at its mark."""


class _PythonParser(Exception):
    """Raised on the fast path where libyaml and PyYAML's Python parser could differ: the Python parser decides."""


#: where libyaml accepts what PyYAML's Python parser refuses (tabs, ``?`` in flow scalars, ``>#``) or counts
#: columns differently (BOMs): texts with these are parsed in Python
_PYTHON_ONLY = re.compile(r"[\t?\ufeff]|[|>][-+0-9]*#")


class _Checks(Composer):
    """A composer that refuses explicit tags and nesting deeper than ``max_depth`` (events from a parser mixin)."""

    max_depth: int
    depth: int

    def compose_node(self, parent: Node | None, index: Any) -> Node | None:
        event = self.peek_event()  # type: ignore[attr-defined]
        if not isinstance(event, AliasEvent):
            tag = getattr(event, "tag", None)
            if tag is not None and tag != "!":
                raise _Refused(problem=f"explicit YAML tags such as {tag!r} are not allowed in a spec; write a plain value",
                               problem_mark=event.start_mark)
        self.depth += 1
        try:
            if self.depth > self.max_depth:
                raise _Refused(problem=f"nesting deeper than {self.max_depth} levels; a spec needs at most about 8",
                               problem_mark=event.start_mark)
            return Composer.compose_node(self, parent, index)
        finally:
            self.depth -= 1


class _Loader(Reader, Scanner, Parser, _Checks, SafeConstructor, _Resolver):
    """A safe loader (PyYAML's Python parser) whose composer refuses explicit tags and deep nesting."""

    def __init__(self, text: str, max_depth: int) -> None:
        Reader.__init__(self, text)
        Scanner.__init__(self)
        Parser.__init__(self)
        Composer.__init__(self)
        SafeConstructor.__init__(self)
        _Resolver.__init__(self)
        self.max_depth = max_depth
        self.depth = 0


def _compose_events(text: str, max_depth: int) -> Node | None:
    """The node graph of ``text``, composed by :class:`_Checks` from libyaml's events.

    PyYAML's Python parser decides whenever libyaml finds a problem (so that every YAML problem
    keeps PyYAML's message and position) and wherever the two could differ (``_PYTHON_ONLY``,
    empty values): the graph, marks included, is always the one the Python parser composes.
    """
    if _CLoader is not None and not _PYTHON_ONLY.search(text):
        c_loader = _CLoader(text, max_depth)
        try:
            return Composer.get_single_node(c_loader)  # Composer's, not CParser's own (which skips the checks)
        except (yaml.YAMLError, _PythonParser):
            pass
        finally:
            c_loader.dispose()
    loader = _Loader(text, max_depth)
    try:
        return loader.get_single_node()
    finally:
        loader.dispose()


def _c_loader() -> type[Any] | None:
    """:class:`_Loader` with libyaml's scanner and parser (``None`` when PyYAML was built without libyaml)."""
    try:
        from yaml._yaml import CParser
    except ImportError:  # pragma: no cover - such a PyYAML parses in Python only
        return None

    class CLoader(CParser, _Checks, SafeConstructor, _Resolver):
        def __init__(self, text: str, max_depth: int) -> None:
            Reader(text)  # control characters: PyYAML's ReaderError (libyaml rejects them too)
            CParser.__init__(self, text)
            Composer.__init__(self)
            SafeConstructor.__init__(self)
            _Resolver.__init__(self)
            self.max_depth = max_depth
            self.depth = 0

        def compose_node(self, parent: Node | None, index: Any) -> Node | None:
            """PyYAML's ``Composer.compose_node`` (no path resolvers) with the checks, fused for speed.

            Anything unusual (an explicit tag, deep nesting, an empty value, an undefined alias, a
            repeated anchor) leaves it to the Python parser, which reports it.
            """
            event: Any = self.get_event()
            kind = type(event)
            if kind is AliasEvent:
                if event.anchor not in self.anchors:
                    raise _PythonParser("undefined alias")
                return self.anchors[event.anchor]
            anchor, tag = event.anchor, event.tag
            if (tag is not None and tag != "!") or self.depth >= self.max_depth or anchor in self.anchors:
                raise _PythonParser("an explicit tag, deep nesting or a repeated anchor")
            node: Node
            if kind is ScalarEvent:
                if event.value == "" and not event.style:
                    raise _PythonParser("an empty value: libyaml places it at the next token, PyYAML after the ':'")
                node = ScalarNode(self.resolve(ScalarNode, event.value, event.implicit),  # type: ignore[no-untyped-call]
                                  event.value,
                                  event.start_mark, event.end_mark, style=event.style)
                if anchor is not None:
                    self.anchors[anchor] = node
                return node
            self.depth += 1
            if kind is SequenceStartEvent:
                items: list[Any] = []
                node = SequenceNode(self.resolve(SequenceNode, None, event.implicit),  # type: ignore[no-untyped-call]
                                    items, event.start_mark, None,
                                    flow_style=event.flow_style)
                if anchor is not None:
                    self.anchors[anchor] = node
                while not self.check_event(SequenceEndEvent):
                    items.append(self.compose_node(node, None))
            else:
                pairs: list[Any] = []
                node = MappingNode(self.resolve(MappingNode, None, event.implicit),  # type: ignore[no-untyped-call]
                                   pairs, event.start_mark, None,
                                   flow_style=event.flow_style)
                if anchor is not None:
                    self.anchors[anchor] = node
                while not self.check_event(MappingEndEvent):
                    key = self.compose_node(node, None)
                    pairs.append((key, self.compose_node(node, key)))
            end: Any = self.get_event()
            node.end_mark = end.end_mark
            self.depth -= 1
            return node

    return CLoader


_CLoader = _c_loader()


def _mark(node: Node) -> tuple[int, int]:
    return node.start_mark.line + 1, node.start_mark.column + 1


def _reader_position(text: str, exc: yaml.reader.ReaderError) -> tuple[int, int]:
    pos = max(0, int(exc.position))
    line = text.count("\n", 0, pos) + 1
    return line, pos - (text.rfind("\n", 0, pos) + 1) + 1


def _compose(text: str, source: str | None, max_depth: int) -> Node | None:
    """The node graph of ``text``; every YAML problem becomes a located :class:`SpecError`."""
    try:
        return _compose_events(text, max_depth)
    except yaml.reader.ReaderError as exc:
        rline, rcol = _reader_position(text, exc)
        msg = f"character {exc.character!r} is not allowed in YAML (control characters and NUL are refused)"
        raise SpecError([SpecIssue("", msg, rline, rcol)], source) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line: int | None = mark.line + 1 if mark else None
        col: int | None = mark.column + 1 if mark else None
        msg = f"malformed YAML: {exc.problem or exc}" if not isinstance(exc, _Refused) else str(exc.problem)
        if exc.context:
            msg += f" ({exc.context})"
        raise SpecError([SpecIssue("", msg, line, col)], source) from None
    except yaml.YAMLError as exc:
        raise SpecError([SpecIssue("", f"malformed YAML: {exc}", 1, 1)], source) from None


def _expanded_size(root: Node, max_nodes: int, max_depth: int) -> SpecIssue | None:
    """None when ``root`` expands (aliases copied out) to at most ``max_nodes`` nodes within ``max_depth``."""
    sizes: dict[int, int] = {}
    busy: set[int] = set()

    def size(node: Node, depth: int) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in busy:
            raise _Refused(problem="recursive alias: an anchor refers to itself", problem_mark=node.start_mark)
        if depth > max_depth:
            raise _Refused(problem=f"nesting deeper than {max_depth} levels once aliases are expanded", problem_mark=node.start_mark)
        busy.add(key)
        total = 1
        if isinstance(node, SequenceNode):
            children: list[Node] = list(node.value)
        elif isinstance(node, MappingNode):
            children = [n for pair in node.value for n in pair]
        else:
            children = []
        for child in children:
            total += size(child, depth + 1)
            if total > max_nodes:
                raise _Refused(problem=f"aliases expand to more than {max_nodes} YAML nodes (limit max_yaml_nodes); "
                                       "write the values out or lift the limit", problem_mark=node.start_mark)
        busy.discard(key)
        sizes[key] = total
        return total

    try:
        size(root, 1)
    except _Refused as exc:
        mark = exc.problem_mark
        return SpecIssue("", str(exc.problem), mark.line + 1 if mark else None, mark.column + 1 if mark else None)
    return None


def _plainly_small(text: str, max_nodes: int) -> bool:
    """Whether ``text`` can need no :func:`_expanded_size` walk: no alias (``*``) and too short for max_nodes nodes.

    Without aliases the graph is a tree: its depth is the composer's (which refuses more than max_depth)
    and its nodes occupy the text; a character starts at most three of them (``?`` alone is a mapping with
    an empty key and an empty value), so a tree has at most 3 len(text) + 1 nodes.
    """
    return "*" not in text and 3 * len(text) + 1 <= max_nodes


class _Builder:
    """Plain data from a (size-checked) node graph, with positions and located problems."""

    def __init__(self, constructor: SafeConstructor) -> None:
        self.constructor = constructor
        self.smap = SourceMap()
        self.issues: list[SpecIssue] = []

    def scalar(self, node: ScalarNode, path: Path) -> Any:
        try:
            make = self.constructor.yaml_constructors.get(node.tag)  # what construct_object calls for a scalar
            return make(self.constructor, node) if make is not None else self.constructor.construct_object(node)
        except (ValueError, TypeError, OverflowError, ArithmeticError, yaml.YAMLError) as exc:
            line, col = _mark(node)
            self.issues.append(SpecIssue(format_path(path), f"cannot read the value {node.value!r}: {exc}", line, col))
            return None

    def mapping(self, node: MappingNode, path: Path) -> dict[Any, Any]:
        out: dict[Any, Any] = {}
        for knode, vnode in node.value:
            line, col = _mark(knode)
            if knode.tag == _MERGE_TAG:
                self.issues.append(SpecIssue(format_path(path), "merge keys (<<) are not supported; write the keys out", line, col))
                continue
            if not isinstance(knode, ScalarNode):
                self.issues.append(SpecIssue(format_path(path), "a mapping key must be a plain name, found a list or mapping", line, col))
                continue
            key = self.scalar(knode, path)
            kpath = path + (key if isinstance(key, (str, int)) else str(key),)
            if key in out:
                self.issues.append(SpecIssue(format_path(kpath), "duplicate key; each key may appear once", line, col))
            self.smap.keys[kpath] = (line, col)
            out[key] = self.build(vnode, kpath)
        if len(path) == 2 and path[0] == "subsystems" and isinstance(path[1], int) and isinstance(out.get("name"), str):
            self.smap.names[path[1]] = out["name"]
        return out

    def build(self, node: Node, path: Path) -> Any:
        self.smap.values[path] = _mark(node)
        if isinstance(node, MappingNode):
            return self.mapping(node, path)
        if isinstance(node, SequenceNode):
            return [self.build(v, path + (i,)) for i, v in enumerate(node.value)]
        assert isinstance(node, ScalarNode)
        return self.scalar(node, path)


def load_yaml(text: str, source: str | None = None, *, max_nodes: int = 1_000_000, max_depth: int = 32) -> tuple[Any, SourceMap]:
    """Parse YAML text into plain data plus a :class:`SourceMap`.

    Raises
    ------
    SpecError
        For malformed YAML (with its line and column), for constructs a spec
        never needs (tags, merge keys, recursive or exploding aliases, deep
        nesting, control characters) and for duplicate keys, which PyYAML would
        otherwise silently overwrite.
    """
    root = _compose(text, source, max_depth)
    if root is None:
        return None, SourceMap()
    if not _plainly_small(text, max_nodes):
        too_big = _expanded_size(root, max_nodes, max_depth)
        if too_big is not None:
            raise SpecError([too_big], source)
    builder = _Builder(_Loader("", max_depth))
    data = builder.build(root, ())
    if builder.issues:
        raise SpecError(builder.issues, source)
    return data, builder.smap
