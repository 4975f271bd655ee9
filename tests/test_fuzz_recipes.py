"""Fuzzing the recipe loader: mutated recipes never give a traceback.

The shipped recipes (recipes/*.yaml) and the documented examples (docs/examples/*.yaml) are
mutated at the text level (lines deleted, duplicated, swapped or re-indented; YAML tokens,
control characters, invalid UTF-8, huge numbers and deep nesting inserted) and at the data
level (parsed, a node replaced by a value of another type, keys deleted or added, step ids
renamed, ``${...}`` references broken, then dumped back). :func:`load_recipe` must either
compile the mutant or raise :class:`RecipeError` whose every problem is located inside the
mutant (``line`` and ``col`` from 1, within its lines) with a message; anything else is a bug,
shown by hypothesis as the falsifying mutant. One test runs the real ``microalign validate`` on
a sample of mutants.

The strategies and the input counter are shared with test_fuzz_calibration.py and
tests/serial/test_fuzz_replies.py. Every test counts the inputs it tried in
``$MICROALIGN_FUZZ_COUNTS`` (default /tmp/lead/fuzz_counts.json), per hypothesis profile.
"""

from __future__ import annotations

import copy
import fcntl
import json
import os
import re
import shutil
import string
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import Phase, given, settings
from hypothesis import strategies as st
from support import ROOT, run_cli

from microalign.engine._core.errors import RecipeError
from microalign.engine._recipe.check import Compiled
from microalign.engine._recipe.load import load_recipe

# ---------------------------------------------------------------------- counting inputs
COUNTS_FILE = Path(os.environ.get("MICROALIGN_FUZZ_COUNTS", "/tmp/lead/fuzz_counts.json"))
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "microalign")
EXAMPLES = settings.default.max_examples
"""Examples per property test: the profile's (100 by default, 500 with ``explore``)."""


class Tally:
    """How many inputs each test of one module tried, by outcome; merged into
    :data:`COUNTS_FILE` under the hypothesis profile when the module ends."""

    def __init__(self, module: str) -> None:
        self.module = module
        self.tests: dict[str, Counter[str]] = {}

    def record(self, test: str, outcome: str) -> None:
        counts = self.tests.setdefault(test, Counter())
        counts["inputs"] += 1
        counts[outcome] += 1

    def write(self) -> None:
        if not self.tests:
            return
        COUNTS_FILE.parent.mkdir(parents=True, exist_ok=True)
        with open(COUNTS_FILE.with_suffix(".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                merged = json.loads(COUNTS_FILE.read_text()) if COUNTS_FILE.exists() else {}
            except json.JSONDecodeError:
                merged = {}
            runs = merged.setdefault(PROFILE, {})
            for test, counts in self.tests.items():
                runs[f"{self.module}::{test}"] = dict(counts)
            COUNTS_FILE.write_text(json.dumps(merged, indent=2, sort_keys=True) + "\n")


def tally_fixture(tally: Tally) -> Callable[[], Iterator[None]]:
    """A module-scoped autouse fixture writing ``tally`` when the module's tests are done."""

    @pytest.fixture(scope="module", autouse=True)
    def _write_counts() -> Iterator[None]:
        yield
        tally.write()

    return _write_counts


TALLY = Tally("tests/test_fuzz_recipes.py")
_write_counts = tally_fixture(TALLY)


# ---------------------------------------------------------------------- mutants
@dataclass(frozen=True)
class Mutant:
    """A mutated file: where it came from, what was done to it, and its bytes."""

    source: str
    ops: tuple[str, ...]
    data: bytes

    def __repr__(self) -> str:  # what hypothesis prints for a falsifying example
        return f"Mutant(source={self.source!r}, ops={list(self.ops)!r},\n  data={self.data!r})"


def _deep(n: int, open_: bytes, close: bytes, leaf: bytes = b"1") -> bytes:
    return open_ * n + leaf + close * n


_ALIAS_BOMB = b"".join(
    b"b%d: &b%d [%s]\n" % (i, i, b", ".join([b"*b%d" % (i - 1)] * 9) if i else b"x") for i in range(9)
)

# one long string aliased many times: few nodes, megabytes of text
_STRING_BOMB = b"s: &s " + b"x" * 200_000 + b"\nmany: [" + b", ".join([b"*s"] * 60) + b"]\n"

TOKENS: list[bytes] = [
    # structure
    b":",
    b": ",
    b"- ",
    b"-",
    b"? ",
    b"{",
    b"}",
    b"[",
    b"]",
    b",",
    b"|",
    b">-",
    b"'",
    b'"',
    b"#",
    b"---\n",
    b"...\n",
    b"%YAML 1.1\n",
    b"%TAG ! tag:example.com,2000:\n",
    # anchors, aliases, tags, merge keys
    b"&a ",
    b"*a",
    b"*nope",
    b"&a [*a]",
    b"<<: *a",
    b"!!python/object:os.system ",
    b"!!python/object/apply:os.system [ls]",
    b"!!binary aGk=",
    b"!!set ",
    b"!!timestamp ",
    b"!!int ",
    b"!!float x",
    b"!!str ",
    b"!custom ",
    b"!<tag:yaml.org,2002:str> ",
    # templates
    b"${",
    b"${vars.",
    b"${nope.x}",
    b"$${",
    b"${a +}",
    b"${a.b[}",
    b"}}",
    # characters
    b"\t",
    b"\x00",
    b"\x07",
    b"\x1b[31m",
    b"\x7f",
    b"\r",
    b"\r\n",
    b"\n",
    b"    ",
    "\x85".encode(),
    "\u2028".encode(),
    "\ufeff".encode(),
    "\U0001f600".encode(),
    "\u00e9".encode(),
    # invalid UTF-8
    b"\xff",
    b"\xc3",
    b"\xc3(",
    b"\xed\xa0\x80",
    b"\xf4\x90\x80\x80",
    # numbers
    b"9" * 400,
    b"9" * 5000,
    b"-" + b"9" * 4400,
    b"0x" + b"F" * 600,
    b"1e99999",
    b"-1e-99999",
    b"1e308",
    b".inf",
    b"-.inf",
    b".nan",
    b"0x",
    b"0o9",
    b"-0",
    b"1_000",
    b"~",
    b"null",
    b"yes",
    b"2014-01-01",
    # nesting
    _deep(70, b"[", b"]"),
    _deep(2000, b"[", b"]"),
    _deep(70, b"{a: ", b"}"),
    b"- " * 80 + b"x",
    _ALIAS_BOMB,
    _STRING_BOMB,
    # expressions the parser and the evaluator recurse on, and numbers that overflow in them
    b'"${' + _deep(150, b"(", b")", b"vars.x") + b'}"',
    b'"${' + b" + ".join([b"1"] * 1000) + b'}"',
    b'"${' + b"not " * 300 + b'true}"',
    b'"${' + b"- " * 300 + b'1}"',
    b'"${1' + b"0" * 299 + b" * 1" + b"0" * 299 + b'}"',
    b'"${1.0e300 * 1.0e300}"',
    '"${\u0661\u0662 + 1}"'.encode(),
]

NUMBERS: list[bytes] = [
    b"9" * 400,
    b"9" * 4300,
    b"9" * 4301,
    b"-" + b"9" * 5000,
    b"0x" + b"F" * 5000,
    b"0o" + b"7" * 5000,
    b"1" + b"0" * 400 + b".5",
    b"1e99999",
    b"-1e-99999",
    b"4.9e-324",
    b"1.7976931348623157e308",
    b"-0",
    b"-0.0",
    b".inf",
    b"-.inf",
    b".nan",
    b"0x",
    b"0o8",
    b"1_000",
    b"+1",
    b"1.",
    b".5",
    b"1e3",
    b"0",
    b"-1",
    b"2147483648",
    b"-2147483649",
    b"9223372036854775808",
    b"true",
    b"~",
]
_NUMBER = re.compile(rb"(?<![\w.])-?[0-9]+(\.[0-9]+)?(?![\w.])")
_lines_of = st.integers(0, 10**6)  # an index, taken modulo the number of lines


@st.composite
def text_mutants(draw: st.DrawFn, sources: list[Path]) -> Mutant:
    """A source file with 1-4 text-level mutations."""
    path = draw(st.sampled_from(sources))
    lines = path.read_bytes().split(b"\n")
    ops: list[str] = []
    random_bytes = st.binary(min_size=1, max_size=12)
    random_text = st.text(min_size=1, max_size=12).map(str.encode)
    token = st.sampled_from(TOKENS) | random_bytes | random_text
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(
            st.sampled_from(
                [
                    "delete",
                    "duplicate",
                    "swap",
                    "indent",
                    "tab-indent",
                    "insert",
                    "insert",
                    "insert",
                    "replace-line",
                    "truncate",
                    "flip-byte",
                    "append",
                    "line-ends",
                    "number",
                    "number",
                ]
            )
        )
        n = len(lines)
        i = draw(_lines_of) % n
        if kind == "delete" and n > 1:
            del lines[i]
            ops.append(f"delete line {i + 1}")
        elif kind == "duplicate":
            lines.insert(i, lines[i])
            ops.append(f"duplicate line {i + 1}")
        elif kind == "swap":
            j = draw(_lines_of) % n
            lines[i], lines[j] = lines[j], lines[i]
            ops.append(f"swap lines {i + 1} and {j + 1}")
        elif kind == "indent":
            delta = draw(st.integers(-6, 6).filter(bool))
            body = lines[i].lstrip(b" ")
            indent = max(0, len(lines[i]) - len(body) + delta)
            lines[i] = b" " * indent + body
            ops.append(f"indent line {i + 1} by {delta:+d}")
        elif kind == "tab-indent":
            body = lines[i].lstrip(b" ")
            lines[i] = b"\t" + body
            ops.append(f"indent line {i + 1} with a tab")
        elif kind in ("insert", "replace-line"):
            tok = draw(token)
            if kind == "insert":
                col = draw(st.integers(0, 10**6)) % (len(lines[i]) + 1)
                lines[i] = lines[i][:col] + tok + lines[i][col:]
                ops.append(f"insert {tok[:40]!r} at line {i + 1} column {col + 1}")
            else:
                lines[i] = tok
                ops.append(f"replace line {i + 1} by {tok[:40]!r}")
        elif kind == "truncate":
            data = b"\n".join(lines)
            cut = draw(st.integers(0, 10**6)) % (len(data) + 1)
            lines = data[:cut].split(b"\n")
            ops.append(f"truncate at byte {cut}")
        elif kind == "flip-byte":
            data = bytearray(b"\n".join(lines))
            if data:
                at = draw(st.integers(0, 10**6)) % len(data)
                data[at] = draw(st.integers(0, 255))
                ops.append(f"byte {at} := {data[at]:#04x}")
            lines = bytes(data).split(b"\n")
        elif kind == "append":
            tok = draw(token)
            lines.append(tok)
            ops.append(f"append {tok[:40]!r}")
        elif kind == "number":
            data = b"\n".join(lines)
            found = list(_NUMBER.finditer(data))
            if found:
                m = found[draw(st.integers(0, 10**6)) % len(found)]
                new = draw(st.sampled_from(NUMBERS))
                data = data[: m.start()] + new + data[m.end() :]
                ops.append(f"number {m.group()!r} at byte {m.start()} := {new[:40]!r}")
            lines = data.split(b"\n")
        elif kind == "line-ends":
            end = draw(st.sampled_from([b"\r\n", b"\r", "\u2028".encode(), "\x85".encode()]))
            lines = b"\n".join(lines).replace(b"\n", end).split(b"\n")
            ops.append(f"line ends {end!r}")
    return Mutant(str(path.relative_to(ROOT)), tuple(ops), b"\n".join(lines))


# ---------------------------------------------------------------------- data-level mutants
def _paths(node: Any, path: tuple[Any, ...] = (), seen: set[int] | None = None) -> Iterator[tuple[Any, ...]]:
    """Every node's path in plain YAML data (mapping keys and list indices), the root first;
    a list or mapping reached twice (an alias, or one holding itself) is walked once."""
    seen = set() if seen is None else seen
    yield path
    if isinstance(node, (dict, list)):
        if id(node) in seen:
            return
        seen.add(id(node))
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _paths(value, (*path, key), seen)
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _paths(value, (*path, i), seen)


def _get(data: Any, path: tuple[Any, ...]) -> Any:
    for part in path:
        data = data[part]
    return data


TRICKY_STRINGS = [
    "",
    " ",
    "${",
    "${}",
    "${vars}",
    "${nope.x}",
    "${vars.nope}",
    "$${x}",
    "${a +}",
    "${1 +* 2}",
    "${a[}",
    "${a.b.c.d.e}",
    "${vars.seed()}",
    "${__import__}",
    "${vars.seed}${vars.seed}",
    "0x1F",
    "1e3",
    ".inf",
    "yes",
    "~",
    "\x00",
    "\t",
    "é",
    "\U0001f600",
    "a" * 3000,
    "9" * 5000,
]
_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=2**63, max_value=10**400)
    | st.floats()
    | st.text(max_size=16)
    | st.sampled_from(TRICKY_STRINGS)
)
VALUES = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=8,
)


def _nested(n: int) -> Any:
    value: Any = 1
    for _ in range(n):
        value = [value]
    return value


IDS = st.sampled_from(["", "1abc", "a-b", "a.b", "vars", "outputs", "loop", "x" * 200, "é", "id with space"])


def _step_dicts(data: Any) -> Iterator[tuple[Any, ...]]:
    """Paths of the step mappings (with an ``id``), in repeat bodies too."""
    for p in _paths(data):
        node = _get(data, p)
        if isinstance(node, dict) and "id" in node and p[:1] == ("steps",):
            yield p


def _templates(data: Any) -> list[tuple[Any, ...]]:
    return [p for p in _paths(data) if isinstance(_get(data, p), str) and "${" in _get(data, p)]


def _break_reference(draw: st.DrawFn, text: str) -> str:
    how = draw(st.sampled_from(["rename", "unclose", "junk", "empty", "nest", "index"]))
    m = re.search(r"\$\{([^}]*)\}", text)
    if m is None:
        return text + "${"
    inside = m.group(1)
    if how == "rename":
        name = re.match(r"\s*([A-Za-z_]\w*)", inside)
        new = draw(st.sampled_from(["nope", "vars", "outputs", "_", "x" * 50]))
        inside = inside.replace(name.group(1), new, 1) if name else new
    elif how == "unclose":
        return text[: m.start()] + "${" + inside + text[m.end() :]
    elif how == "junk":
        at = draw(st.integers(0, len(inside)))
        inside = (
            inside[:at]
            + draw(st.sampled_from(["+", "*", ")", "(", ".", "[", "]", "'", " and", "!", "$"]))
            + inside[at:]
        )
    elif how == "empty":
        inside = ""
    elif how == "nest":
        inside = "${" + inside + "}"
    else:
        inside = inside + draw(st.sampled_from(["[0]", "[99]", "[-1]", "['a']", ".x", "[1.5]"]))
    return text[: m.start()] + "${" + inside + "}" + text[m.end() :]


CALIBRATION_PATHS = [
    "",
    ".",
    "..",
    "calibration",
    "calibration/missing.yaml",
    "mutant.yaml",
    "/dev/null",
    "calibration/../mutant.yaml",
    "/nonexistent/x.yaml",
    "calibration/paper.yaml\x00",
    "x" * 300,
    ("y" * 200 + "/") * 30,
    "~/calibration/paper.yaml",
    "calibration\\paper.yaml",
]


@st.composite
def data_mutants(draw: st.DrawFn, sources: list[Path], extra_ops: Callable[..., Any] | None = None) -> Mutant:
    """A source file parsed with ``yaml.safe_load``, changed 1-3 times, dumped back.

    ``extra_ops(draw, data, ops)`` may change the data further (the calibration tests add
    numeric mutations) and returns the data."""
    path = draw(st.sampled_from(sources))
    data = copy.deepcopy(_parsed(path))
    ops: list[str] = []
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(data))
        kind = draw(
            st.sampled_from(
                [
                    "replace",
                    "replace",
                    "delete",
                    "add-key",
                    "rename-key",
                    "rename-id",
                    "duplicate-item",
                    "swap-items",
                    "break-reference",
                    "non-string-key",
                    "alias",
                    "deep",
                    "calibration",
                ]
                + (["extra"] * 13 if extra_ops else [])  # as likely as all the others
            )
        )
        p = draw(st.sampled_from(paths))
        node = _get(data, p)
        parent = _get(data, p[:-1]) if p else None
        if kind == "replace":
            value = draw(VALUES)
            if type(value) is type(node):
                value = [value]
            if p:
                parent[p[-1]] = value
            else:
                data = value
            ops.append(f"{_dotted(p)} := {value!r:.80}")
        elif kind == "delete" and p:
            del parent[p[-1]]
            ops.append(f"delete {_dotted(p)}")
        elif kind == "add-key" and isinstance(node, dict):
            near = [k + draw(st.sampled_from(["s", "_", "x"])) for k in node if isinstance(k, str)]
            key = draw(
                st.sampled_from(near) | st.text(min_size=1, max_size=10) if near else st.text(max_size=10)
            )
            node[key] = draw(VALUES)
            ops.append(f"add key {key!r} to {_dotted(p)}")
        elif kind == "rename-key" and isinstance(node, dict) and node:
            old = draw(st.sampled_from(list(node)))
            new = draw(st.text(max_size=10) | st.sampled_from([str(old).upper(), f"{old}_", "use", "id"]))
            if new not in node:
                node[new] = node.pop(old)
                ops.append(f"rename key {_dotted((*p, old))} to {new!r}")
        elif kind == "rename-id":
            steps = list(_step_dicts(data))
            if steps:
                step = _get(data, draw(st.sampled_from(steps)))
                others = [_get(data, q)["id"] for q in steps]
                new = draw(
                    IDS
                    | st.sampled_from(others)
                    | st.text(string.ascii_lowercase + "_", min_size=1, max_size=8)
                )
                ops.append(f"rename step {step['id']!r} to {new!r}")
                step["id"] = new
        elif kind == "duplicate-item" and isinstance(node, list) and node:
            i = draw(st.integers(0, len(node) - 1))
            node.insert(i, copy.deepcopy(node[i]))
            ops.append(f"duplicate {_dotted((*p, i))}")
        elif kind == "swap-items" and isinstance(node, list) and len(node) > 1:
            i, j = draw(st.integers(0, len(node) - 1)), draw(st.integers(0, len(node) - 1))
            node[i], node[j] = node[j], node[i]
            ops.append(f"swap {_dotted((*p, i))} and item {j}")
        elif kind == "break-reference":
            templates = _templates(data)
            if templates:
                q = draw(st.sampled_from(templates))
                _get(data, q[:-1])[q[-1]] = new = _break_reference(draw, _get(data, q))
                ops.append(f"{_dotted(q)} := {new!r}")
        elif kind == "non-string-key" and isinstance(node, dict) and node:
            old = draw(st.sampled_from(list(node)))
            new = draw(st.sampled_from([1, 0, -1, 2.5, True, False, None]))
            if new not in node:
                node[new] = node.pop(old)
                ops.append(f"key {_dotted((*p, old))} := {new!r}")
        elif kind == "alias" and p and isinstance(node, (dict, list)):
            # the same object twice: dumped as an anchor and an alias; into itself: recursive
            target = draw(st.sampled_from(paths))
            holder = _get(data, target)
            if isinstance(holder, list):
                holder.append(node)
                ops.append(f"alias {_dotted(p)} into {_dotted(target)}")
            elif isinstance(holder, dict):
                holder["alias"] = node
                ops.append(f"alias {_dotted(p)} as {_dotted(target)}.alias")
        elif kind == "deep" and p:
            depth = draw(st.sampled_from([63, 64, 65, 100, 500]))
            parent[p[-1]] = _nested(depth)
            ops.append(f"{_dotted(p)} := {depth} nested lists")
        elif kind == "calibration" and isinstance(data, dict):
            data["calibration"] = value = draw(st.sampled_from(CALIBRATION_PATHS) | VALUES)
            ops.append(f"calibration := {value!r:.80}")
        elif kind == "extra" and extra_ops is not None:
            data = extra_ops(draw, data, ops)
    text = _dump(draw, data)
    return Mutant(str(path.relative_to(ROOT)), tuple(ops), text)


def _dump(draw: st.DrawFn, data: Any) -> bytes:
    style = draw(st.sampled_from([False, None, True]))
    text = yaml.safe_dump(
        data,
        sort_keys=False,
        allow_unicode=draw(st.booleans()),
        default_flow_style=style,
        width=draw(st.sampled_from([80, 30, 10**6])),
    )
    return text.encode("utf-8")


def _dotted(path: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in path) or "<root>"


_PARSED: dict[Path, Any] = {}


def _parsed(path: Path) -> Any:
    if path not in _PARSED:
        _PARSED[path] = yaml.safe_load(path.read_text(encoding="utf-8"))
    return _PARSED[path]


# ---------------------------------------------------------------------- the property
_BREAKS = re.compile(r"\r\n|[\n\r\x85\u2028\u2029]")


def line_lengths(data: bytes) -> list[int]:
    """The length of each line of a file as the loader counts lines: YAML's line breaks in
    text (characters), LF in bytes that are not UTF-8 (bytes)."""
    try:
        text = data.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError:
        return [len(line) for line in data.split(b"\n")]
    return [len(line) for line in _BREAKS.split(text)]


def assert_located(exc: RecipeError, files: dict[str, bytes]) -> None:
    """Every problem is in one of ``files`` (name: content), at a line and column inside it,
    with a message."""
    assert exc.problems, "a RecipeError without problems"
    for p in exc.problems:
        assert p.file in files, f"{p}: not in {sorted(files)}"
        lengths = line_lengths(files[p.file])
        where = f"{p} (the file has {len(lengths)} lines)"
        assert 1 <= p.line <= len(lengths), where
        assert 1 <= p.col <= lengths[p.line - 1] + 1, (
            f"{where}; line {p.line} has {lengths[p.line - 1]} characters"
        )
        assert p.message.strip(), where
        assert "Traceback" not in p.message, where


def outcome(tally: Tally, test: str, run: Callable[[], object], files: dict[str, bytes]) -> str:
    """Run a loader; count and return ``accepted`` or ``located error``; let anything else
    through (a bug), counted too. ``files`` are the files errors may point into; ``run`` may
    add to it."""
    try:
        result = run()
    except RecipeError as exc:
        try:
            assert_located(exc, files)
        except AssertionError:
            tally.record(test, "BUG mislocated")
            raise
        kind = "located error"
    except BaseException as exc:
        tally.record(test, f"BUG {type(exc).__name__}")
        raise
    else:
        kind = "accepted"
        assert result is not None
    tally.record(test, kind)
    return kind


def by_size(paths: Iterator[Path] | list[Path]) -> list[Path]:
    """Smallest first: hypothesis shrinks a failing mutant towards the smallest source."""
    return sorted(paths, key=lambda p: (p.stat().st_size, p.name))


SOURCES = by_size([*(ROOT / "recipes").glob("*.yaml"), *(ROOT / "docs" / "examples").glob("*.yaml")])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where mutants are written: beside a copy of recipes/calibration, so that the shipped
    recipes' ``calibration: calibration/paper.yaml`` resolves."""
    where = tmp_path_factory.mktemp("fuzz-recipes")
    shutil.copytree(ROOT / "recipes" / "calibration", where / "calibration")
    return where


class Validator:
    """What ``microalign validate`` does with one file, on mutants written in ``workdir``
    (a short repr: hypothesis prints it with every falsifying example)."""

    def __init__(self, plugins: Any, workdir: Path) -> None:
        self.plugins = plugins
        self.workdir = workdir

    def __repr__(self) -> str:
        return f"Validator({self.workdir})"

    def load(self, path: Path, files: dict[str, bytes]) -> Compiled:
        """Load and compile ``path``, then check its calibration file (whose errors point
        into that file: added to ``files``)."""
        compiled = load_recipe(path, self.plugins.registry)
        assert isinstance(compiled, Compiled)
        if compiled.calibration is not None:
            files[str(compiled.calibration)] = compiled.calibration.read_bytes()
            self.plugins.pm.hook.microalign_check_calibration(path=compiled.calibration)
        return compiled

    def check(self, test: str, mutant: Mutant) -> str:
        path = self.workdir / "mutant.yaml"
        path.write_bytes(mutant.data)
        files = {str(path): mutant.data}
        return outcome(TALLY, test, lambda: self.load(path, files), files)


@pytest.fixture(scope="module")
def validator(workdir: Path, plugins: Any) -> Validator:
    return Validator(plugins, workdir)


def test_the_sources_load() -> None:
    assert len(SOURCES) >= 10
    assert all(p.read_bytes() for p in SOURCES)


@settings(max_examples=2 * EXAMPLES)
@given(mutant=text_mutants(SOURCES))
def test_text_mutants_compile_or_fail_located(mutant: Mutant, validator: Validator) -> None:
    validator.check("test_text_mutants_compile_or_fail_located", mutant)


@settings(max_examples=2 * EXAMPLES)
@given(mutant=data_mutants(SOURCES))
def test_data_mutants_compile_or_fail_located(mutant: Mutant, validator: Validator) -> None:
    validator.check("test_data_mutants_compile_or_fail_located", mutant)


def sample(strategy: st.SearchStrategy[Mutant], n: int) -> list[Mutant]:
    """``n`` examples of ``strategy`` drawn as the profile draws them (the same on every run
    by default)."""
    out: list[Mutant] = []

    @settings(max_examples=n, database=None, phases=[Phase.generate])
    @given(strategy)
    def collect(mutant: Mutant) -> None:
        out.append(mutant)

    collect()
    return out[:n]


def test_validate_cli_on_mutants(tmp_path: Path) -> None:
    """The real entry point on 20 mutants in one process: no traceback, no internal error,
    exit 0 or 2, every file answered; a failure names the mutants at fault."""
    shutil.copytree(ROOT / "recipes" / "calibration", tmp_path / "calibration")
    mutants = sample(text_mutants(SOURCES), 10) + sample(data_mutants(SOURCES), 10)
    paths = []
    for i, mutant in enumerate(mutants):
        path = tmp_path / f"m{i:02d}.yaml"
        path.write_bytes(mutant.data)
        paths.append(path)
    for _ in mutants:
        TALLY.record("test_validate_cli_on_mutants", "inputs given to validate")

    def bad(out: Any) -> bool:
        return "Traceback" in out.stderr or "internal error" in out.stderr or out.returncode not in (0, 2)

    out = run_cli("validate", *map(str, paths), cwd=tmp_path)
    if bad(out):
        culprits = [
            f"{m!r}\n-> exit {o.returncode}: {o.stderr.strip()[-600:]}"
            for m, p in zip(mutants, paths, strict=True)
            if bad(o := run_cli("validate", str(p), cwd=tmp_path))
        ]
        pytest.fail("validate failed on these mutants:\n\n" + "\n\n".join(culprits or [out.stderr]))
    for path in paths:
        assert f"{path}: ok" in out.stdout or f"{path}:" in out.stderr, f"no verdict on {path}"


# ---------------------------------------------------------------------- what fuzzing found
@dataclass(frozen=True)
class Found:
    """A mutant, minimised, that broke the property when fuzzing found it: run again on every
    run, through the same check, whatever the generator happens to draw."""

    id: str
    data: bytes
    was: str
    """What went wrong when it was found."""


_HELLO = b"name: hello\nsteps:\n  - id: greet\n    use: message\n    with: {text: hi}\n"
FOUND = [
    Found("nul", b"name: hello\x00\nsteps: []\n", "yaml.reader.ReaderError escaped load_text"),
    Found(
        "nul-after-cr-line-end",
        b"name: hello\r\x00steps: []\r",
        "located at 1:13, past the end of line 1: lines counted by LF only, PyYAML's marks count CR too",
    ),
    Found(
        "int-of-4301-digits",
        b"name: hello\nvars: {n: " + b"9" * 4301 + b"}\n" + _HELLO.split(b"\n", 1)[1],
        "ValueError (int max str digits) from source._plain_scalar",
    ),
    Found(
        "int-of-4301-digits-in-expression",
        b"name: hello\nsteps:\n  - id: greet\n    use: message\n    with: {text: '${"
        + b"9" * 4301
        + b"}'}\n",
        "ValueError (int max str digits) from expr.atom",
    ),
    Found(
        "hex-int-of-4800-digits",
        b"name: hello\nvars: {n: 0x" + b"F" * 4000 + b"}\n" + _HELLO.split(b"\n", 1)[1],
        "ValueError (int max str digits) from json.dumps in located_errors.validate_strict",
    ),
    Found(
        "calibration-path-nul",
        _HELLO + b'calibration: "paper.yaml\\0"\n',
        "ValueError from Path.resolve in check",
    ),
    Found(
        "calibration-path-too-long",
        _HELLO + b"calibration: " + b"x" * 300 + b"\n",
        "OSError ENAMETOOLONG in check",
    ),
    Found(
        "reference-in-a-multi-line-scalar",
        b'name: a\nsteps:\n  - id: s\n    use: message\n    with:\n      text: "hello\n        ${nope.x}"\n',
        "located at 6:22, past the end of line 6 (18 characters): the reference is at 7:9",
    ),
    Found(
        "direction-vector-overflows",
        b"name: b\ndevices:\n  bench:\n    use: sim.bench\n    with: {tube: {vector: [1e308, 1e308, 1]}}\n"
        + _HELLO.split(b"\n", 1)[1],
        "RuntimeWarning (overflow in np.linalg.norm), then accepted as the zero vector (0, 0, 0)",
    ),
]


@pytest.mark.parametrize("case", FOUND, ids=[c.id for c in FOUND])
def test_what_fuzzing_found(case: Found, validator: Validator) -> None:
    validator.check("test_what_fuzzing_found", Mutant(case.id, (case.was,), case.data))
