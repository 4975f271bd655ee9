"""The repository stands on its own: nothing in it points at files a clone does not have.

Every text file of the repository's own areas (README.md, docs/, recipes/, examples/, engine/,
plugins/, devices/, tests/, benchmarks/, Makefile, pyproject.toml, .ci/; the files git tracks
plus new ones it does not ignore) is read line by line, and these are refused:

- the names of notes kept outside the repository (built below from pieces, so that this file
  does not name them itself), a path into the folder beside the checkout that holds them, and
  references to internal issue text;
- in Markdown, a link (inline, image or reference-style) that leaves the repository, or that
  points at a repository file that does not exist; fenced code blocks and inline code are not
  links;
- in Markdown, an inline-code path with a ``..`` segment that leaves the repository: read
  relative to the file, or, as the docs write paths (``plugins/geometry/pose.py``), relative to
  the repository's root when it names nothing relative to the file.

Each failure lists ``FILE:LINE: text`` with what is wrong. docs/method.md, which replaces those
outside notes, must also define every term of its glossary.
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest
from support import ROOT

ROOT_DIR = Path(os.path.normpath(ROOT))
AREAS = (
    "README.md",
    "Makefile",
    "pyproject.toml",
    "docs/",
    "recipes/",
    "examples/",
    "microalign/",
    "engine/",
    "plugins/",
    "devices/",
    "tests/",
    "benchmarks/",
    ".ci/",
)
SKIP_PARTS = {".git", ".venv", "__pycache__", "logs", ".mypy_cache", ".pytest_cache", ".ruff_cache"}

_NOTES = ("MET" + "HOD", "PROTO" + "COLS", "DES" + "IGN", "STY" + "LE", "RE" + "RUN")
FORBIDDEN = (
    ".." + "/shared",
    "/work/" + "shared",
    *(name + ".md" for name in _NOTES),
)
"""Matched exactly (case matters: docs/method.md is the repository's own)."""
FORBIDDEN_PHRASES = ("the calibration " + "issue",)
"""Matched ignoring case."""
BARE_NOTE = re.compile(r"\b(?:" + "|".join(_NOTES[:2]) + r")\b")
"""The two notes' names on their own (``... (NAME)``, ``NAME's``), in capitals."""

GLOSSARY = (
    "frame M",
    "[n o a]",
    "A1 / B",
    "O1",
    "DOF",
    "Tenengrad",
    "Hyper fit",
    "Halir-Flusser fit",
    "RANSAC",
    "Rx.Ry stacking",
    "safe point",
    "fake",
    "truth",
)

FENCE = re.compile(r"^\s*(```|~~~)")
CODE_SPAN = re.compile(r"(`+)(.+?)\1")
INLINE_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+[\"'(][^)]*)?\)")
REFERENCE_LINK = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def _wanted(name: str) -> bool:
    if any(part in SKIP_PARTS or part.endswith(".egg-info") for part in Path(name).parts):
        return False
    return any(name == a if not a.endswith("/") else name.startswith(a) for a in AREAS)


def repository_files() -> list[str]:
    """The repository's files in the checked areas, as paths relative to the root (``/``)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
            cwd=ROOT_DIR,
            capture_output=True,
            check=True,
            timeout=60,
        )
        names = [n for n in out.stdout.decode("utf-8", "surrogateescape").split("\0") if n]
    except (OSError, subprocess.SubprocessError):  # not a git checkout: walk the areas instead
        names = []
        for area in AREAS:
            path = ROOT_DIR / area
            if path.is_file():
                names.append(area)
            elif path.is_dir():
                names += [p.relative_to(ROOT_DIR).as_posix() for p in path.rglob("*") if p.is_file()]
    return sorted({n for n in names if _wanted(n) and (ROOT_DIR / n).is_file()})


def read_text(rel: str) -> str | None:
    """The file's text, or None for a binary file."""
    data = (ROOT_DIR / rel).read_bytes()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _inside(path: Path) -> bool:
    return path == ROOT_DIR or ROOT_DIR in path.parents


def _resolve(base: Path, target: str) -> Path:
    if target.startswith("/"):  # a site-absolute link: the repository's root
        return Path(os.path.normpath(ROOT_DIR / target.lstrip("/")))
    return Path(os.path.normpath(base / target))


def _link_problem(rel: str, target: str) -> str | None:
    if SCHEME.match(target) or target.startswith("#"):
        return None
    path_part = re.split(r"[#?]", target, maxsplit=1)[0]
    if not path_part:
        return None
    resolved = _resolve((ROOT_DIR / rel).parent, path_part)
    if not _inside(resolved):
        return f"links outside the repository ({target})"
    if not resolved.exists():
        return f"links to a file that does not exist ({target})"
    return None


def _code_path_problem(rel: str, token: str) -> str | None:
    token = token.lstrip("\"'([{").rstrip("\"')]},;:.")
    if "/" not in token or ".." not in token.split("/") or SCHEME.match(token):
        return None
    relative_to_file = _resolve((ROOT_DIR / rel).parent, token)
    if not _inside(relative_to_file):
        return f"names a path outside the repository ({token})"
    if not relative_to_file.exists() and not _inside(_resolve(ROOT_DIR, token)):
        return f"names a path outside the repository ({token})"
    return None


def problems(rel: str, text: str) -> list[str]:
    """Every ``FILE:LINE: text  <- what is wrong`` of one file (``rel``: its path in the repo)."""
    out: list[str] = []
    markdown = rel.endswith(".md")
    in_fence = False

    def add(n: int, line: str, why: str) -> None:
        out.append(f"{rel}:{n}: {line.strip()[:200]}  <- {why}")

    for n, line in enumerate(text.splitlines(), start=1):
        for s in FORBIDDEN:
            if s in line:
                add(n, line, f"names {s!r}, which is not in the repository")
        for s in FORBIDDEN_PHRASES:
            if s in line.lower():
                add(n, line, f"refers to {s!r}: say what the project does instead")
        for m in BARE_NOTE.finditer(line):
            add(n, line, f"names {m.group(0)!r}, notes that are not in the repository")
        if not markdown:
            continue
        if FENCE.match(line):
            in_fence = not in_fence
            continue
        if in_fence:
            continue
        for span in CODE_SPAN.finditer(line):
            for token in span.group(2).split():
                why = _code_path_problem(rel, token)
                if why:
                    add(n, line, why)
        prose = CODE_SPAN.sub("", line)
        targets = [m.group(1) for m in INLINE_LINK.finditer(prose)]
        ref = REFERENCE_LINK.match(prose)
        if ref:
            targets.append(ref.group(1))
        for target in targets:
            why = _link_problem(rel, target)
            if why:
                add(n, line, why)
    return out


FILES = repository_files()


def test_the_checked_areas_are_found() -> None:
    assert "README.md" in FILES and "docs/method.md" in FILES and "tests/test_docs_standalone.py" in FILES
    assert any(f.startswith("plugins/") for f in FILES) and any(f.startswith("recipes/") for f in FILES)


def test_nothing_points_outside_the_repository() -> None:
    found: list[str] = []
    for rel in FILES:
        text = read_text(rel)
        if text is not None:
            found += problems(rel, text)
    assert not found, "references to files a clone does not have:\n" + "\n".join(found)


def test_method_md_defines_every_glossary_term() -> None:
    text = (ROOT_DIR / "docs" / "method.md").read_text(encoding="utf-8")
    m = re.search(r"^## Glossary\s*$(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert m, "docs/method.md: no '## Glossary' section"
    missing = [t for t in GLOSSARY if f"**{t}**" not in m.group(1)]
    assert not missing, f"docs/method.md: the glossary does not define {missing} (as **term**)"


@pytest.mark.parametrize(
    ("rel", "line", "why"),
    [
        ("README.md", "see `" + FORBIDDEN[0] + "/" + _NOTES[0] + ".md`", "not in the repository"),
        ("docs/x.md", "as " + _NOTES[1] + ".md asks", "not in the repository"),
        ("engine/x.py", "# (" + _NOTES[0] + ") says so", "notes that are not in the repository"),
        ("docs/x.md", "The Calibration " + "Issue addresses it.", "say what the project does instead"),
        ("docs/x.md", "[notes](../../elsewhere/notes.md)", "links outside the repository"),
        ("docs/x.md", "[gone](no_such_page.md)", "links to a file that does not exist"),
        ("README.md", "[gone](docs/no_such_page.md#top)", "links to a file that does not exist"),
        ("docs/x.md", "read `../../elsewhere/notes.md` first", "names a path outside the repository"),
        ("README.md", "read `../elsewhere/notes.md` first", "names a path outside the repository"),
        ("docs/x.md", "[ref]: ../../elsewhere/notes.md", "links outside the repository"),
    ],
)
def test_the_check_catches(rel: str, line: str, why: str) -> None:
    found = problems(rel, f"first line\n{line}\n")
    assert found and all(f.startswith(f"{rel}:2: ") for f in found), found
    assert any(why in f for f in found), found


@pytest.mark.parametrize(
    ("rel", "line"),
    [
        ("docs/x.md", "[method](method.md), [the README](../README.md), [tests](../tests/)"),
        ("docs/x.md", "see [docs](https://doi.org/10.1007/s12541-014-0618-0) and [below](#glossary)"),
        ("docs/x.md", "`plugins/geometry/pose.py` and `../README.md` and `/dev/ttyUSB0`"),
        ("docs/x.md", "`[n o a]` is not a link, nor is `[x](nowhere.md)` in code"),
        ("README.md", "[docs/method.md](docs/method.md)"),
    ],
)
def test_the_check_passes(rel: str, line: str) -> None:
    assert problems(rel, f"{line}\n```\n[x](nowhere.md)\n```\n") == []
