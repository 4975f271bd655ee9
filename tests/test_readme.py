"""The README's snippets are real: the plugin example loads and runs, the recipe validates."""

from __future__ import annotations

import os
import re

from support import ROOT, run_cli

README = (ROOT / "README.md").read_text()


def block(lang: str, index: int = 0) -> str:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)[index]


def test_readme_starts_with_the_two_commands() -> None:
    head = README.splitlines()[:6]
    assert any(line.startswith("make demo") for line in head)
    assert any(line.startswith("make test") for line in head)


def test_plugin_example_runs(tmp_path) -> None:
    (tmp_path / "my_plugin.py").write_text(block("python"))
    recipe = tmp_path / "r.yaml"
    recipe.write_text(
        "name: doubled\nsteps:\n  - {id: d, use: double, with: {factor: 3}}\noutputs: {v: '${d.value}'}\n"
    )
    path = os.pathsep.join([str(tmp_path), str(ROOT / "tests" / "plugins")])
    res = run_cli(
        "-p",
        "my_plugin",
        "run",
        str(recipe),
        "--json",
        "--no-rrd",
        "--logs",
        str(tmp_path / "logs"),
        PYTHONPATH=path,
    )
    assert res.returncode == 0, res.stderr
    assert res.json()["outputs"] == {"v": 63.0}


def test_tour_recipe_validates(tmp_path) -> None:
    recipe = tmp_path / "tour.yaml"
    recipe.write_text(block("yaml"))
    res = run_cli("validate", str(recipe))
    assert res.returncode == 0, res.stderr
