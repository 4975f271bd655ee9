"""docs/recipes.md is true: its YAML snippets are real files that validate and dry-run, and the
`microalign validate` transcripts in it are what the command prints.

- Every ```yaml block starts with `# docs/examples/NAME.yaml` (the block is that file, exactly),
  `# recipes/NAME.yaml` (the rest of the block is that file) or `# recipes/NAME.yaml (excerpt)`
  (the rest is a run of consecutive lines of it). Every file in docs/examples/ is shown.
- Every example validates and runs with --dry-run; every shipped recipe shown validates.
- A ```text block starting with `$ microalign validate FILE ...` is a transcript: the rest of the
  block is the command's output. FILE is run from the repository's root when it exists there;
  otherwise it is a deliberately broken recipe, the nearest ```text block above that is not a
  transcript, run in a scratch folder. Transcripts of `microalign run` show timings and run ids
  and are not compared.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest
from support import ROOT, run_cli

GUIDE = ROOT / "docs" / "recipes.md"
EXAMPLES = ROOT / "docs" / "examples"
MARKER = re.compile(r"^# (?P<path>(?:docs/examples|recipes)/[\w.-]+\.yaml)(?P<excerpt> \(excerpt\))?$")
USER_ENV = {"MICROALIGN_PLUGINS": "", "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD": "1"}
"""The built-in plugins only, as on a fresh install (not the tests' toy plugin)."""


@dataclass(frozen=True)
class Block:
    lang: str
    text: str
    line: int  # of the opening fence, 1-based

    @property
    def first(self) -> str:
        return self.text.split("\n", 1)[0]


def blocks() -> list[Block]:
    out: list[Block] = []
    lines = GUIDE.read_text(encoding="utf-8").split("\n")
    i = 0
    while i < len(lines):
        m = re.match(r"^\s*```(\S*)\s*$", lines[i])
        if m is None:
            i += 1
            continue
        indent = len(lines[i]) - len(lines[i].lstrip())
        start, body = i, []
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            body.append(lines[i][indent:])
            i += 1
        assert i < len(lines), f"docs/recipes.md:{start + 1}: unclosed code block"
        out.append(Block(m.group(1), "\n".join(body) + "\n", start + 1))
        i += 1
    return out


BLOCKS = blocks()
YAML = [b for b in BLOCKS if b.lang in ("yaml", "yml")]


def marker(b: Block) -> re.Match[str]:
    m = MARKER.match(b.first)
    assert m, (
        f"docs/recipes.md:{b.line}: a yaml snippet must start with '# docs/examples/NAME.yaml', "
        f"'# recipes/NAME.yaml' or '# recipes/NAME.yaml (excerpt)', not {b.first!r}"
    )
    return m


def referenced(prefix: str) -> list[str]:
    matches = (MARKER.match(b.first) for b in YAML)  # a block without a marker fails its own test
    paths = {m.group("path") for m in matches if m}
    return sorted(p for p in paths if p.startswith(prefix))


def test_the_guide_has_yaml_snippets() -> None:
    assert len(YAML) >= 10
    assert referenced("docs/examples/") and referenced("recipes/")


@pytest.mark.parametrize("b", YAML, ids=lambda b: f"line{b.line}")
def test_snippet_is_its_file(b: Block) -> None:
    m = marker(b)
    path = ROOT / m.group("path")
    assert path.is_file(), f"docs/recipes.md:{b.line}: {m.group('path')} does not exist"
    text = path.read_text(encoding="utf-8")
    where = f"docs/recipes.md:{b.line}: the snippet of {m.group('path')}"
    if m.group("path").startswith("docs/examples/"):
        assert not m.group("excerpt"), f"{where}: examples are shown whole"
        assert b.text == text, f"{where} differs from the file"
        return
    rest = b.text.split("\n", 1)[1]
    if not m.group("excerpt"):
        assert rest == text, f"{where} differs from the file (mark it '(excerpt)' if it is one)"
        return
    shown, lines = rest.rstrip("\n").split("\n"), text.split("\n")
    assert shown != [""], f"{where} is empty"
    starts = [i for i in range(len(lines) - len(shown) + 1) if lines[i : i + len(shown)] == shown]
    assert starts, f"{where} is not a run of consecutive lines of the file"


def test_every_example_is_in_the_guide() -> None:
    files = sorted(f"docs/examples/{p.name}" for p in EXAMPLES.glob("*.y*ml"))
    assert files == referenced("docs/examples/")


@pytest.mark.parametrize("path", referenced("docs/examples/"))
@pytest.mark.slow
def test_example_validates_and_dry_runs(path: str, tmp_path: Path) -> None:
    res = run_cli("validate", path, **USER_ENV)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith(f"{path}: ok")
    res = run_cli(
        "run", path, "--dry-run", "--no-rrd", "--json", "--logs", str(tmp_path / "logs"), **USER_ENV
    )
    assert res.returncode == 0, res.stdout + res.stderr
    out = res.json()
    assert out["status"] == "succeeded", out.get("error")
    run_dir = Path(out["run_dir"])
    assert (run_dir / "summary.json").is_file()
    assert '"event":"run_finished"' in (run_dir / "events.jsonl").read_text().splitlines()[-1]


def test_shipped_recipes_shown_validate() -> None:
    paths = referenced("recipes/")
    res = run_cli("validate", *paths, **USER_ENV)
    assert res.returncode == 0, res.stderr


def transcripts() -> list[tuple[Block, Block | None]]:
    """Each `$ microalign validate` transcript, with the broken recipe shown above it."""
    out: list[tuple[Block, Block | None]] = []
    source: Block | None = None
    for b in BLOCKS:
        if b.lang != "text":
            continue
        if not b.first.startswith("$ "):
            source = b
        elif b.first.startswith("$ microalign validate "):
            out.append((b, source))
    return out


def test_the_guide_has_transcripts() -> None:
    assert len(transcripts()) >= 4


@pytest.mark.parametrize("b,source", transcripts(), ids=lambda x: f"line{x.line}" if x else "")
def test_transcript_is_what_validate_prints(b: Block, source: Block | None, tmp_path: Path) -> None:
    command, expected = b.text.split("\n", 1)
    args = shlex.split(command[2:])[1:]
    recipe = args[1]
    cwd = ROOT
    if not (ROOT / recipe).is_file():
        assert source is not None, f"docs/recipes.md:{b.line}: no recipe shown above for {recipe}"
        assert "/" not in recipe, f"docs/recipes.md:{b.line}: name a broken recipe without a folder"
        (tmp_path / recipe).write_text(source.text, encoding="utf-8")
        cwd = tmp_path
    res = run_cli(*args, cwd=cwd, **USER_ENV)
    assert res.stdout + res.stderr == expected, f"docs/recipes.md:{b.line}: `{command[2:]}` now prints"
    ok = all(re.search(r": ok \(\d+ steps, \d+ devices\)$", line) for line in expected.splitlines())
    assert res.returncode == (0 if ok else 2)


def test_broken_recipes_are_not_examples() -> None:
    for b, _ in transcripts():
        recipe = shlex.split(b.first[2:])[2]
        if not (ROOT / recipe).is_file():
            assert not (EXAMPLES / recipe).exists(), f"{recipe} is broken and must not be in docs/examples/"
