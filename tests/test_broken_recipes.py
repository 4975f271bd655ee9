"""The corpus of broken recipes (tests/fixtures/broken/): every problem is reported as
``FILE:LINE:COL: message`` at the key or value at fault, all of them at once, exit code 2, no
traceback.

Each corpus file starts with ``# expect: LINE:COL: message`` lines, in output order. The whole
corpus goes to ONE ``microalign validate`` process (with a valid recipe and a few files made here
that cannot carry a header); each file's expected lines are compared with the stderr lines that
carry its name. ``{step_types}``, ``{device_types}`` and ``{fixtures}`` in an expectation stand for
the registered step types, device types and the corpus folder, which change as plugins are added.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import pytest
from support import ROOT, Cli, run_cli

from microalign.engine._recipe.source import MAX_BYTES, MAX_EXPANDED_BYTES

BROKEN = ROOT / "tests" / "fixtures" / "broken"
FILES = sorted(BROKEN.glob("*.yaml"), key=lambda p: (int(p.name.split("-", 1)[0]), p.name))

VALID = """\
name: demo
vars: {target: 5.0}
devices:
  stage: {use: toy.stage}
  cam: {use: toy.camera, with: {stage: stage}}
steps:
  - id: add1
    use: toy.add
    with: {a: "${vars.target}", b: 2}
  - id: loop
    repeat:
      max: 3
      until: ${mv.position_um > 6}
      steps:
        - id: mv
          use: toy.move
          with: {stage: stage, position_um: "${add1.sum}"}
outputs:
  final: ${mv.position_um}
"""

_EMPTY = "1:1: the recipe is empty: it needs at least 'name' and 'steps'"
_BIG = b"name: big\nsteps: [{id: a, use: message, with: {text: hi}}]\n" + b"#" * MAX_BYTES
GENERATED: dict[str, tuple[bytes, list[str]]] = {
    # Files that cannot start with an '# expect:' header, written at test time.
    "empty-file": (b"", [_EMPTY]),
    "blank-lines": (b"\n   \n\n", [_EMPTY]),
    "oversized": (_BIG, [f"1:1: file is {len(_BIG)} bytes, over the {MAX_BYTES} byte limit"]),
    # one 100 kB string aliased 100 times: few nodes, 10 MB of text (a MemoryError at 900 kB x 9000)
    "string-alias-bomb": (
        b"name: bomb\nvars:\n  s: &s " + b"x" * 100_000 + b"\n  many: [" + b", ".join([b"*s"] * 100) + b"]\n"
        b"steps: [{id: a, use: message, with: {text: hi}}]\n",
        [
            f"2:1: the file expands to more than {MAX_EXPANDED_BYTES >> 20} MiB of text through aliases (alias bomb)"
        ],
    ),
}

# Where the tool is wrong today: the expectation in the file says what it SHOULD report.
XFAIL: dict[str, str] = {}


@dataclass(frozen=True)
class Case:
    name: str
    expected: tuple[str, ...]
    """``LINE:COL: message`` lines, placeholders not yet filled."""
    xfail: str | None = None


def expectations(path: Path) -> tuple[str, ...]:
    """The ``# expect:`` lines of a corpus file's leading comment block."""
    out: list[str] = []
    for line in path.read_bytes().decode("utf-8", "replace").splitlines():
        if not line.startswith("#"):
            break
        if line.startswith("# expect: "):
            out.append(line.removeprefix("# expect: "))
    return tuple(out)


def _cases() -> list[Case]:
    cases = [Case(p.stem, expectations(p), XFAIL.get(p.stem)) for p in FILES]
    cases += [Case(f"generated/{name}", tuple(lines)) for name, (_, lines) in GENERATED.items()]
    return cases


CASES = _cases()


def _param(case: Case):  # a pytest ParameterSet
    marks = [pytest.mark.xfail(strict=True, reason=case.xfail)] if case.xfail else []
    return pytest.param(case, id=case.name, marks=marks)


@dataclass(frozen=True)
class Batch:
    """One ``validate`` run over the whole corpus."""

    cli: Cli
    paths: dict[str, str]
    """Case name -> the path as given on the command line (the prefix of its lines)."""
    lines: dict[str, list[str]]
    """Case name -> its stderr lines without the ``FILE:`` prefix."""
    stray: list[str]
    """Stderr lines that carry no corpus file's name."""
    alone: dict[str, Cli]
    """Files the batch never reached (it crashed before them), each validated on its own."""
    valid: str
    fill: dict[str, str]


@pytest.fixture(scope="module")
def batch(plugins, tmp_path_factory) -> Batch:
    tmp = tmp_path_factory.mktemp("generated")
    paths = {p.stem: str(p.relative_to(ROOT)) for p in FILES}
    for name, (data, _) in GENERATED.items():
        (tmp / f"{name}.yaml").write_bytes(data)
        paths[f"generated/{name}"] = str(tmp / f"{name}.yaml")
    valid = tmp / "valid.yaml"
    valid.write_text(VALID, encoding="utf-8")
    cli = run_cli("validate", *paths.values(), str(valid))
    lines: dict[str, list[str]] = {name: [] for name in paths}
    by_prefix = {f"{p}:": name for name, p in paths.items()}
    stray: list[str] = []
    for line in cli.stderr.splitlines():
        name = next((n for prefix, n in by_prefix.items() if line.startswith(prefix)), None)
        if name is None:
            stray.append(line)
        else:
            lines[name].append(line.removeprefix(paths[name] + ":"))
    said_ok = {ln.split(": ok (", 1)[0] for ln in cli.stdout.splitlines()}
    alone: dict[str, Cli] = {}
    for name, path in paths.items():
        if not lines[name] and path not in said_ok:  # the batch stopped before it (a crash)
            alone[name] = run_cli("validate", path)
            lines[name] = [ln.removeprefix(path + ":") for ln in alone[name].stderr.splitlines()]
    fill = {
        "{step_types}": ", ".join(sorted(plugins.registry.steps)),
        "{device_types}": ", ".join(sorted(plugins.registry.devices)),
        "{fixtures}": str(BROKEN.resolve()),
    }
    return Batch(cli, paths, lines, stray, alone, str(valid), fill)


def _expected(case: Case, fill: dict[str, str]) -> list[str]:
    out = []
    for line in case.expected:
        for key, value in fill.items():
            line = line.replace(key, value)
        out.append(line)
    return out


def test_corpus_is_well_formed():
    assert len(FILES) >= 30
    for path in FILES:
        assert re.fullmatch(r"\d{2,3}-[a-z0-9-]+\.yaml", path.name), path.name
        expected = expectations(path)
        assert expected, f"{path.name} has no '# expect:' line"
        for line in expected:
            assert re.fullmatch(r"\d+:\d+: \S.*", line), f"{path.name}: {line!r}"
    assert set(XFAIL) <= {p.stem for p in FILES}, "XFAIL names a file that does not exist"


@pytest.mark.parametrize("case", [_param(c) for c in CASES])
def test_broken_recipe(case: Case, batch: Batch):
    path = batch.paths[case.name]
    lines = batch.lines[case.name]
    own = batch.alone.get(case.name)
    if own is not None:
        assert (own.returncode, own.stdout) == (2, "")
    assert not [ln for ln in lines if "Traceback" in ln or "internal error" in ln]
    assert not [ln for ln in batch.cli.stdout.splitlines() if ln.startswith(path + ":")], "reported as ok"
    assert lines == _expected(case, batch.fill)


def test_all_files_at_once(batch: Batch):
    """One invocation over every file: each file's problems appear, the valid recipe among them
    passes, exit code 2, nothing else on either stream."""
    assert batch.cli.returncode == 2
    assert "Traceback" not in batch.cli.stdout + batch.cli.stderr
    assert batch.stray == []
    assert batch.alone == {}, "the batch stopped early"
    known = {c.name for c in CASES if c.xfail}  # some of these miss their only fault today
    known_paths = {batch.paths[name] for name in known}
    ok = [ln for ln in batch.cli.stdout.splitlines() if ln.split(": ok (", 1)[0] not in known_paths]
    assert ok == [f"{batch.valid}: ok (3 steps, 2 devices)"]
    silent = [name for name, lines in batch.lines.items() if not lines and name not in known]
    assert silent == [], "files with no problem reported"
    wrong = [c.name for c in CASES if not c.xfail and batch.lines[c.name] != _expected(c, batch.fill)]
    assert wrong == []


@pytest.mark.parametrize("special", ["/dev/zero", "/dev/urandom", "fifo", "/dev/null"])
def test_a_special_file_is_refused_not_read(tmp_path, special: str) -> None:
    """``/dev/zero`` never ends, ``/dev/urandom`` is endless noise and a FIFO waits for a writer:
    each is refused at once (a MemoryError, and hangs, before)."""
    path = tmp_path / "recipe.yaml" if special == "fifo" else Path(special)
    kind = "a FIFO (named pipe)" if special == "fifo" else "a character device"
    if special == "fifo":
        os.mkfifo(path)
    result = run_cli("validate", str(path), timeout=60)
    assert (result.returncode, result.stdout) == (2, "")
    assert result.stderr == f"{path}:1:1: is {kind}, not a regular file\n"


def test_valid_example_validates(tmp_path):
    path = tmp_path / "demo.yaml"
    path.write_text(VALID, encoding="utf-8")
    result = run_cli("validate", str(path))
    assert (result.returncode, result.stderr) == (0, "")
    assert result.stdout.splitlines() == [f"{path}: ok (3 steps, 2 devices)"]
