"""Safe YAML loading that remembers where every key and value came from.

The loader builds plain Python data (dict, list, str, int, float, bool, None) and a map from
each value's path (``("steps", 2, "with", "camera")``) to its line and column, so that any later
check can point at the key or value at fault. It is stricter than ``yaml.safe_load``:

- scalars resolve by the YAML 1.2 core schema (``1e-3`` is a float; ``yes``/``no``/``on`` stay
  strings; only ``true``/``false`` are booleans);
- no tags beyond the core ones (``!!str``, ``!!int``, ``!!float``, ``!!bool``, ``!!null``,
  ``!!seq``, ``!!map``): nothing can build an object;
- duplicate keys, non-string keys and merge keys (``<<``) are errors, not silent overrides;
- files over :data:`MAX_BYTES` or not regular (a FIFO, a device: read only up to the cap plus
  one byte, never waited on), nesting deeper than :data:`MAX_DEPTH`, recursive aliases and alias
  expansion beyond :data:`MAX_NODES` nodes or :data:`MAX_EXPANDED_BYTES` of text (the "billion
  laughs") are refused.
"""

from __future__ import annotations

import errno
import math
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from yaml.events import ScalarEvent
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from microalign.engine._core.errors import Diagnostics, Problem, RecipeError

__all__ = [
    "MAX_BYTES",
    "MAX_DEPTH",
    "MAX_EXPANDED_BYTES",
    "MAX_NODES",
    "DataPath",
    "FileRefused",
    "Located",
    "Span",
    "load_file",
    "load_text",
    "read_limited",
]

MAX_BYTES = 1 << 20
MAX_DEPTH = 64
MAX_NODES = 100_000
MAX_EXPANDED_BYTES = 8 * MAX_BYTES
"""The scalars' text, aliases expanded, at most: one long string aliased a thousand times asks
for gigabytes in few nodes."""

Path_ = tuple[str | int, ...]
DataPath = Path_
"""Where a value is in a loaded tree: its keys and indexes from the root."""

_CORE = "tag:yaml.org,2002:"
_ALLOWED_TAGS = {_CORE + t for t in ("str", "int", "float", "bool", "null", "seq", "map")}
_INT = re.compile(r"[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+")
_FLOAT = re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?")
_INF = re.compile(r"[-+]?\.(inf|Inf|INF)")
_NAN = re.compile(r"\.(nan|NaN|NAN)")
_NULL = {"", "~", "null", "Null", "NULL"}
_TRUE = {"true", "True", "TRUE"}
_FALSE = {"false", "False", "FALSE"}


@dataclass(frozen=True)
class Span:
    """A position in a source file; ``line`` and ``col`` count from 1."""

    line: int
    col: int


@dataclass
class Located:
    """Plain data plus where each part of it came from."""

    data: Any
    file: str
    values: dict[Path_, Span] = field(default_factory=dict)
    keys: dict[Path_, Span] = field(default_factory=dict)
    overrides: dict[Path_, str] = field(default_factory=dict)
    """Paths set from the command line (``--set``), with the text given there."""
    invalid: set[Path_] = field(default_factory=set)
    """Paths whose value the loader refused (a forbidden tag, say): already reported, so later
    checks stay quiet about them."""
    problems: list[Problem] = field(default_factory=list)
    """Problems found while loading that left the data usable (duplicate keys, refused tags)."""
    line_lengths: list[int] = field(default_factory=list)
    """Characters in each line of the source (an offset along a value must stay on its line)."""

    def is_invalid(self, path: Path_) -> bool:
        return tuple(path) in self.invalid

    def where(self, path: Path_, *, key: bool = False) -> Span:
        """The span of the value (or, with ``key=True``, the key) at ``path``; for a path that
        does not exist (a missing field), the nearest existing ancestor's."""
        table = self.keys if key else self.values
        p = tuple(path)
        while p:
            if p in table:
                return table[p]
            if p in self.values:
                return self.values[p]
            p = p[:-1]
        return self.values.get((), Span(1, 1))

    def locate(self, path: Path_, *, key: bool = False) -> tuple[str, Span]:
        """``(file, span)`` of a path; values given by ``--set`` point at the option."""
        p = tuple(path)
        for n in range(len(p), 0, -1):
            if p[:n] in self.overrides:
                return f"--set {self.overrides[p[:n]]}", Span(1, 1)
        return self.file, self.where(p, key=key)

    def error(self, path: Path_, message: str, *, key: bool = False, offset: int = 0) -> RecipeError:
        """A :class:`RecipeError` at ``path``; ``offset`` moves along a one-line value."""
        file, span = self.locate(path, key=key)
        on_a_line = offset and file == self.file and 0 < span.line <= len(self.line_lengths)
        if on_a_line and span.col + offset > self.line_lengths[span.line - 1] + 1:  # folded over lines
            offset = 0
        return RecipeError(file, span.line, span.col + offset, message)


class _Loader(yaml.SafeLoader):
    """A composer only: no implicit resolvers (we resolve scalars ourselves), and scalar nodes
    remember whether their tag was written explicitly."""

    yaml_implicit_resolvers: dict[str, Any] = {}  # noqa: RUF012 - PyYAML's class-level table

    def compose_scalar_node(self, anchor: Any) -> ScalarNode:
        event = self.get_event()  # type: ignore[no-untyped-call]
        if not isinstance(event, ScalarEvent):  # PyYAML only calls this on a scalar event
            raise yaml.composer.ComposerError(None, None, "expected a scalar", event.start_mark)
        explicit = event.tag not in (None, "!")
        tag = event.tag if explicit else self.resolve(ScalarNode, event.value, event.implicit)  # type: ignore[no-untyped-call]
        node = ScalarNode(tag, event.value, event.start_mark, event.end_mark, style=event.style)  # type: ignore[arg-type]
        node.explicit_tag = explicit  # type: ignore[attr-defined]
        if anchor is not None:
            self.anchors[anchor] = node
        return node


def _span(node: Node) -> Span:
    return Span(node.start_mark.line + 1, node.start_mark.column + 1)


def _plain_scalar(text: str) -> Any:
    if text in _NULL:
        return None
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    if _INT.fullmatch(text):
        if text.startswith("0o"):
            return int(text[2:], 8)
        if text.startswith("0x"):
            return int(text[2:], 16)
        return int(text)
    if _FLOAT.fullmatch(text):
        return float(text)
    if _INF.fullmatch(text):
        return -math.inf if text.startswith("-") else math.inf
    if _NAN.fullmatch(text):
        return math.nan
    return text


_MAX_DIGITS = 300  # a longer number is refused (Python refuses ints of over 4300 digits)
_BAD = object()  # a scalar whose explicit tag does not fit its text (already reported)


class _Builder:
    def __init__(self, file: str) -> None:
        self.out = Located(None, file)
        self.diag = Diagnostics()
        self.count = 0
        self.bytes = 0  # text of the scalars built, aliases expanded
        self.seen: set[int] = set()
        self.aliases = 0

    def fail(self, node: Node, message: str) -> None:
        s = _span(node)
        self.diag.add(self.out.file, s.line, s.col, message)

    def build(self, node: Node, path: Path_, active: frozenset[int]) -> Any:
        self.count += 1
        if self.count > MAX_NODES:
            top = self.out.where(path[:1], key=True)
            raise _Refused(
                top, f"the file expands to more than {MAX_NODES} nodes through aliases (alias bomb)"
            )
        if id(node) in active:
            raise _Refused(node, "recursive alias: a node contains itself")
        if len(path) > MAX_DEPTH:
            raise _Refused(node, f"nesting deeper than {MAX_DEPTH} levels")
        if id(node) in self.seen and not isinstance(node, ScalarNode):
            self.aliases += 1
        self.seen.add(id(node))
        span = _span(node)
        if isinstance(node, ScalarNode) and node.style in ("'", '"'):
            span = Span(span.line, span.col + 1)  # point at the text, not the opening quote
        self.out.values.setdefault(path, span)
        if node.tag not in _ALLOWED_TAGS and not node.tag.startswith("tag:yaml.org,2002:"):
            self.fail(node, f"tag {node.tag!r} is not allowed (recipes hold plain data only)")
            self.out.invalid.add(path)
            return None
        if node.tag not in _ALLOWED_TAGS:
            self.fail(node, f"tag !!{node.tag.removeprefix(_CORE)} is not allowed; use plain values")
            self.out.invalid.add(path)
            return None
        if isinstance(node, ScalarNode):
            self.bytes += len(node.value)
            if self.bytes > MAX_EXPANDED_BYTES:
                top = self.out.where(path[:1], key=True)
                raise _Refused(
                    top,
                    f"the file expands to more than {MAX_EXPANDED_BYTES >> 20} MiB of text through aliases "
                    "(alias bomb)",
                )
            value = self.scalar(node)
            if value is _BAD:
                self.out.invalid.add(path)
                return None
            return value
        inner = active | {id(node)}
        if isinstance(node, SequenceNode):
            return [self.build(child, (*path, i), inner) for i, child in enumerate(node.value)]
        if isinstance(node, MappingNode):
            return self.mapping(node, path, inner)
        self.fail(node, f"unexpected YAML node {type(node).__name__}")
        return None

    def scalar(self, node: ScalarNode) -> Any:
        text = node.value
        plain = node.style is None or getattr(node, "explicit_tag", False)
        if len(text) > _MAX_DIGITS and plain and (_INT.fullmatch(text) or _FLOAT.fullmatch(text)):
            self.fail(node, f"a number of {len(text)} characters is too long")
            return _BAD
        if not getattr(node, "explicit_tag", False):
            return _plain_scalar(text) if node.style is None else text
        kind = node.tag.removeprefix(_CORE)
        if kind == "str":
            return text
        value = _plain_scalar(text)
        ok = {
            "int": isinstance(value, int) and not isinstance(value, bool),
            "float": isinstance(value, (int, float)) and not isinstance(value, bool),
            "bool": isinstance(value, bool),
            "null": value is None,
        }.get(kind, False)
        if not ok:
            self.fail(node, f"{text!r} is not a valid !!{kind}")
            return _BAD
        return float(value) if kind == "float" else value

    def mapping(self, node: MappingNode, path: Path_, active: frozenset[int]) -> dict[str, Any]:
        result: dict[str, Any] = {}
        first: dict[str, Span] = {}
        for key_node, value_node in node.value:
            if key_node.tag == _CORE + "merge" or (
                isinstance(key_node, ScalarNode) and key_node.value == "<<" and key_node.style is None
            ):
                self.fail(key_node, "merge keys (<<) are not supported; write the keys out")
                self.out.invalid.add(path)
                continue
            if not isinstance(key_node, ScalarNode):
                self.fail(key_node, "a key must be a plain string, not a list or mapping")
                continue
            key = self.scalar(key_node)
            if key is _BAD:
                continue
            if not isinstance(key, str):
                self.fail(key_node, f"key {key_node.value!r} must be a string (quote it)")
                continue
            if key in first:
                prev = first[key]
                self.fail(key_node, f"duplicate key {key!r} (first given at line {prev.line})")
                continue
            first[key] = _span(key_node)
            child = (*path, key)
            self.out.keys[child] = _span(key_node)
            result[key] = self.build(value_node, child, active)
        return result


class _Refused(Exception):
    def __init__(self, where: Node | Span, message: str) -> None:
        self.span = where if isinstance(where, Span) else _span(where)
        self.message = message


_UNCLOSED = {
    "while parsing a flow sequence": "this '[' is never closed",
    "while parsing a flow mapping": "this '{' is never closed",
    "while scanning a quoted scalar": "this quoted string is never closed",
}


def _yaml_problem(file: str, exc: yaml.YAMLError, text: str) -> RecipeError:
    """PyYAML's error, reworded where its own words do not tell a user what to fix, and placed
    where the fault starts (the unclosed bracket, not the end of the file)."""
    if isinstance(exc, yaml.reader.ReaderError):  # a control character: PyYAML gives an offset
        lines = re.split("\r\n|[\r\n\x85\u2028\u2029]", text[: exc.position])  # YAML's line breaks
        line, col = len(lines), len(lines[-1]) + 1
        code = exc.character if isinstance(exc.character, int) else ord(str(exc.character)[:1] or "?")
        return RecipeError(
            file, line, col, f"invalid YAML: control character U+{code:04X} is not allowed in YAML text"
        )
    problem_mark = getattr(exc, "problem_mark", None)
    context_mark = getattr(exc, "context_mark", None)
    mark = problem_mark or context_mark
    line, col = (mark.line + 1, mark.column + 1) if mark is not None else (1, 1)
    problem = getattr(exc, "problem", None) or str(exc)
    context = getattr(exc, "context", None)
    lines = text.splitlines()
    if (
        context in _UNCLOSED
        and context_mark is not None
        and problem_mark is not None
        and (problem_mark.line != context_mark.line or "end" in problem)
    ):
        found = f" at line {problem_mark.line + 1}, column {problem_mark.column + 1}"
        return RecipeError(
            file,
            context_mark.line + 1,
            context_mark.column + 1,
            f"invalid YAML: {_UNCLOSED[context]} ({problem}{found})",
        )
    if problem == "mapping values are not allowed here" and 0 <= line - 1 < len(lines):
        indent = len(lines[line - 1]) - len(lines[line - 1].lstrip())
        return RecipeError(
            file,
            line,
            indent + 1,
            "invalid YAML: a key where none can start: is this line indented too deep, or does a "
            "value holding ': ' need quotes?",
        )
    if problem.startswith("expected <block end>") and 0 <= line - 1 < len(lines):
        indent = len(lines[line - 1]) - len(lines[line - 1].lstrip())
        return RecipeError(
            file,
            line,
            indent + 1,
            "invalid YAML: this line does not line up with the ones before it (check its indentation)",
        )
    if "found character '\\t'" in problem:
        return RecipeError(file, line, col, "invalid YAML: a tab character; indent with spaces")
    if context and not context.startswith("while"):
        message = f"invalid YAML: {context}, {problem}"  # "expected a single document, but found ..."
    else:
        message = f"invalid YAML: {problem}" + (f" ({context})" if context else "")
    return RecipeError(file, line, col, message)


def load_text(text: str, file: str = "<string>", *, lenient: bool = False) -> Located:
    """Parse YAML text into :class:`Located` data; raises :class:`RecipeError` with every
    problem found (syntax errors stop at the first). With ``lenient=True``, problems that leave
    the data usable (a duplicate key keeps its first value, a refused tag becomes null) are kept
    in ``Located.problems`` instead, so that later checks can report theirs alongside."""
    if len(text.encode("utf-8", "surrogatepass")) > MAX_BYTES:
        raise RecipeError(file, 1, 1, f"file is larger than {MAX_BYTES // 1024} KiB; refusing it")
    try:
        loader = _Loader(text)  # the reader refuses control characters here, before parsing
    except yaml.YAMLError as exc:
        raise _yaml_problem(file, exc, text) from None
    try:
        root = loader.get_single_node()
    except yaml.YAMLError as exc:
        raise _yaml_problem(file, exc, text) from None
    except RecursionError:
        raise RecipeError(file, 1, 1, f"nesting deeper than {MAX_DEPTH} levels") from None
    finally:
        loader.dispose()
    builder = _Builder(file)
    builder.out.line_lengths = [len(x) for x in re.split("\r\n|[\r\n\x85\u2028\u2029]", text)]
    if root is None:
        builder.out.values[()] = Span(1, 1)
        return builder.out
    try:
        builder.out.data = builder.build(root, (), frozenset())
    except _Refused as refused:
        s = refused.span
        raise RecipeError(file, s.line, s.col, refused.message) from None
    except RecursionError:
        raise RecipeError(file, 1, 1, f"nesting deeper than {MAX_DEPTH} levels") from None
    if not lenient:
        builder.diag.raise_if_any()
    builder.out.problems = list(builder.diag.problems)
    return builder.out


class FileRefused(ValueError):
    """A file :func:`read_limited` will not read: not a regular file, or over its size limit."""


_KINDS = {
    stat.S_IFIFO: "a FIFO (named pipe)",
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
    stat.S_IFSOCK: "a socket",
}


def _regular(path: str | Path, mode: int) -> None:
    if stat.S_ISDIR(mode):
        raise IsADirectoryError(errno.EISDIR, "is a directory", str(path))
    if not stat.S_ISREG(mode):
        raise FileRefused(f"is {_KINDS.get(stat.S_IFMT(mode), 'a special file')}, not a regular file")


def read_limited(path: str | Path, limit: int) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit`` of them.

    Looked at before it is opened, and opened without blocking and looked at again before it is
    read: a FIFO, a device or a socket is :class:`FileRefused` (reading ``/dev/zero`` never ends,
    a FIFO waits for a writer, a socket cannot be opened, opening a serial port moves its lines),
    and so is a file with more than ``limit`` bytes (read up to ``limit + 1``, whatever its size
    says: a file in ``/proc`` says 0). OSError for a file that cannot be opened."""
    _regular(path, os.stat(path).st_mode)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        _regular(path, st.st_mode)  # replaced since it was looked at
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(limit + 1)
    finally:
        os.close(fd)
    if len(data) > limit:
        size = max(st.st_size, len(data))
        raise FileRefused(
            f"file is {size}{'' if st.st_size >= len(data) else '+'} bytes, over the {limit} byte limit"
        )
    return data


def load_file(path: str | Path, *, lenient: bool = False) -> Located:
    """Read and parse a YAML file; unreadable, oversized, special or non-UTF-8 files are located errors."""
    name = str(path)
    try:
        raw = read_limited(path, MAX_BYTES)
    except FileNotFoundError:
        raise RecipeError(name, 1, 1, "no such file") from None
    except IsADirectoryError:
        raise RecipeError(name, 1, 1, "is a directory, not a file") from None
    except FileRefused as exc:
        raise RecipeError(name, 1, 1, str(exc)) from None
    except OSError as exc:
        raise RecipeError(name, 1, 1, f"cannot read: {exc.strerror}") from None
    except ValueError as exc:  # a NUL in the path
        raise RecipeError(name, 1, 1, f"cannot read: {exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        col = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise RecipeError(name, line, col, f"not UTF-8 text (byte 0x{raw[exc.start]:02x})") from None
    return load_text(text.removeprefix("\ufeff"), name, lenient=lenient)
