"""The engine's shape (docs/architecture.md): only public modules at the top of engine/, a facade
whose every name resolves, and no private engine module imported where import-linter cannot look
(benchmarks/ and examples/ are scripts and a separate package, not packages of this project)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import microalign.engine as facade

ROOT = Path(__file__).resolve().parent.parent
PUBLIC = {"__init__", "__main__", "hookspecs", "protocols", "testing", "values"}
LAYERS = {"_cli", "_core", "_record", "_recipe", "_run"}


def test_the_top_of_the_engine_holds_only_its_public_modules_and_the_layers() -> None:
    engine = ROOT / "engine"
    modules = {p.stem for p in engine.glob("*.py")}
    packages = {p.name for p in engine.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert modules == PUBLIC
    assert packages == LAYERS


def test_every_name_of_the_facade_resolves_and_nothing_else_does() -> None:
    assert facade.__all__ == sorted(facade._WHERE, key=lambda n: (not n.isupper(), n))  # ruff's order
    for name in facade.__all__:
        value = getattr(facade, name)
        module = facade._WHERE[name]
        assert value is getattr(__import__(f"microalign.engine.{module}", fromlist=[name]), name)
    with pytest.raises(AttributeError, match=r"module 'microalign\.engine' has no attribute 'Runner'"):
        _ = facade.Runner  # the runner is the engine's own: a script uses testing.run_recipe


def _private_imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        found += [
            f"{path.relative_to(ROOT)}:{node.lineno}: {n}"
            for n in names
            if n.startswith("microalign.engine._")
        ]
    return found


@pytest.mark.parametrize("folder", ["benchmarks", "examples", "plugins", "devices"])
def test_scripts_and_plugins_import_no_private_engine_module(folder: str) -> None:
    offending = [hit for path in sorted((ROOT / folder).rglob("*.py")) for hit in _private_imports(path)]
    assert offending == []


def test_the_facade_loads_nothing_heavy() -> None:
    code = (
        "import sys, microalign.engine as e; e.Command; e.UsageError; "
        "print(sorted(m for m in ('pydantic', 'pluggy', 'yaml', 'numpy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
