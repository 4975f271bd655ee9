"""Installed plugins that fail: each is disabled on its own, with a warning naming it, its
module, its distribution and the error, and every command goes on with the others. A plugin
named with ``-p`` or ``MICROALIGN_PLUGINS`` that fails stays an error; a plugin that registers
no hooks is reported.

The installed plugins are real distributions: a ``.dist-info`` with an ``entry_points.txt`` in
a temporary folder on PYTHONPATH, as ``pip install`` of a third-party package would leave.
"""

from __future__ import annotations

import json
import os
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
from support import TESTS, run_cli

from microalign.engine._core import manager as loading
from microalign.engine._core.errors import PluginError
from microalign.engine._core.manager import load_plugins

IMPORT_ERROR = "libfoo.so.1: cannot open shared object file"
BROKEN = (
    "plugin 'broken' (module broken_plugin, from distribution microalign-broken 1.2) disabled: "
    f"ImportError: {IMPORT_ERROR}"
)


def hookless(name: str) -> str:
    return (
        f"plugin {name!r} (module forgot_plugin) registers no hooks: did you forget @hookimpl? "
        "(microalign_register_steps: not marked)"
    )


DUPLICATE = """\
from pydantic import BaseModel

from microalign.engine import hookimpl, step


class P(BaseModel):
    pass


@step("dup.fine", params=P, outputs=P)
def fine(ctx, params):
    '''A step that would be fine on its own.'''
    return P()


@step("message", params=P, outputs=P)
def message(ctx, params):
    '''Shadows the built-in message step.'''
    return P()


@hookimpl
def microalign_register_steps(register):
    register(fine)
    register(message)
"""
GOOD_RECIPE = (
    "name: good\nsteps:\n  - {id: s, use: toy.add, with: {a: 2, b: 3}}\n"
    "  - {id: m, use: message, with: {text: hi}}\noutputs: {sum: '${s.sum}'}\n"
)


def dist(site: Path, name: str, version: str, entry_points: dict[str, str]) -> None:
    """An installed distribution declaring ``entry_points`` in the 'microalign' group."""
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    lines = "".join(f"{k} = {v}\n" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[microalign]\n{lines}")


@pytest.fixture
def site(tmp_path: Path) -> Path:
    """A site folder: the toy plugin installed, and a plugin whose import fails."""
    site = tmp_path / "site"
    site.mkdir()
    dist(site, "microalign-toy", "0.1", {"toy": "toy_plugin"})
    dist(site, "microalign-broken", "1.2", {"broken": "broken_plugin"})
    (site / "broken_plugin.py").write_text(f"raise ImportError({IMPORT_ERROR!r})\n")
    return site


def cli(site: Path, *args: str, **env: str):
    """``microalign ARGS`` with ``site`` (and the test plugins' folder) on the path, autoload on
    unless ``env`` says otherwise."""
    path = os.pathsep.join([str(site), str(TESTS / "plugins")])
    base = {"PYTHONPATH": path, "MICROALIGN_PLUGINS": "", "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD": ""}
    return run_cli(*args, **{**base, **env})


def test_a_plugin_that_fails_to_import_is_disabled_and_validate_goes_on(site: Path) -> None:
    recipe = site / "good.yaml"
    recipe.write_text(GOOD_RECIPE)
    res = cli(site, "validate", str(recipe))
    assert res.returncode == 0, res.stderr
    assert res.stdout == f"{recipe}: ok (2 steps, 0 devices)\n"
    assert res.stderr == f"warning: {BROKEN}\n"  # the warning, once, and nothing else
    ran = cli(site, "run", str(recipe), "--json", "--no-rrd", "--logs", str(site / "logs"))
    assert ran.returncode == 0, ran.stderr
    assert ran.json()["outputs"] == {"sum": 5.0}
    assert f"warning: {BROKEN}\n" in ran.stderr


def test_plugins_lists_the_disabled_plugin_and_why(site: Path) -> None:
    as_json = cli(site, "plugins", "--json")
    assert as_json.returncode == 0, as_json.stderr
    info = json.loads(as_json.stdout)
    assert "toy.add" in {s["name"] for s in info["steps"]}
    assert info["disabled"] == [
        {
            "name": "broken",
            "module": "broken_plugin",
            "distribution": "microalign-broken",
            "version": "1.2",
            "error": f"ImportError: {IMPORT_ERROR}",
            "message": BROKEN,
        }
    ]
    assert info["no_hooks"] == []
    text = cli(site, "plugins")
    assert text.returncode == 0
    tail = text.stdout.rstrip("\n").split("\n")[-2:]
    assert tail == ["Disabled plugins (they failed to load; their types are missing above):", f"  {BROKEN}"]
    assert text.stderr == f"warning: {BROKEN}\n"


def test_a_step_type_of_a_disabled_plugin_is_unknown_after_the_warning(site: Path) -> None:
    recipe = site / "uses_broken.yaml"
    recipe.write_text("name: b\nsteps:\n  - {id: s, use: broken.thing, with: {}}\n")
    res = cli(site, "validate", str(recipe))
    assert res.returncode == 2
    warning, error = res.stderr.splitlines()[:2]
    assert warning == f"warning: {BROKEN}"
    assert error.startswith(f"{recipe}:3:18: unknown step type 'broken.thing'")


@pytest.mark.parametrize("how", ["-p", "env"])
def test_a_plugin_asked_for_by_name_that_fails_is_an_error(site: Path, how: str) -> None:
    recipe = site / "good.yaml"
    recipe.write_text(GOOD_RECIPE)
    error = (
        "error: cannot import plugin module 'broken_plugin' (from MICROALIGN_PLUGINS or -p): "
        f"ImportError: {IMPORT_ERROR}\n"
    )
    if how == "-p":  # autoload off: only the error
        res = cli(
            site, "-p", "broken_plugin", "validate", str(recipe), MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="1"
        )
        assert (res.returncode, res.stderr) == (1, error)
    else:  # autoload on: its entry point was disabled first, then the named module is an error
        res = cli(site, "validate", str(recipe), MICROALIGN_PLUGINS="toy_plugin,broken_plugin")
        assert (res.returncode, res.stderr) == (1, f"warning: {BROKEN}\n{error}")
    assert res.stdout == ""


def test_an_installed_plugin_with_a_misspelled_hook_is_disabled_alone(site: Path) -> None:
    dist(site, "microalign-typo", "3.0", {"typo": "misspelled_plugin"})
    res = cli(site, "plugins", "--json")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    typo = next(d for d in info["disabled"] if d["name"] == "typo")
    assert (typo["module"], typo["distribution"], typo["version"]) == (
        "misspelled_plugin",
        "microalign-typo",
        "3.0",
    )
    assert typo["error"].startswith(
        "PluginValidationError: unknown hook 'microalign_register_step' in plugin"
    )
    assert typo["error"].endswith("(hook names start with microalign_ and must match engine/hookspecs.py)")
    assert "toy.add" in {s["name"] for s in info["steps"]}
    assert (
        "warning: plugin 'typo' (module misspelled_plugin, from distribution microalign-typo 3.0) disabled: "
        "PluginValidationError: unknown hook 'microalign_register_step'" in res.stderr
    )


def test_an_installed_plugin_whose_types_clash_is_disabled_with_all_its_types(site: Path) -> None:
    (site / "dup_plugin.py").write_text(DUPLICATE)
    dist(site, "microalign-dup", "0.3", {"dup": "dup_plugin"})
    res = cli(site, "plugins", "--json")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    steps = {s["name"]: s for s in info["steps"]}
    assert steps["message"]["plugin"] == "microalign.plugins.steps.core"  # the built-in is kept
    assert "dup.fine" not in steps  # all or nothing
    expected = (
        "plugin 'dup' (module dup_plugin, from distribution microalign-dup 0.3) disabled: PluginError: "
        "step type 'message' is registered twice: by 'microalign.plugins.steps.core' and 'dup_plugin'"
    )
    assert [d["message"] for d in info["disabled"]] == [BROKEN, expected]
    assert f"warning: {expected}\n" in res.stderr


def test_a_plugin_that_registers_no_hooks_is_reported(site: Path) -> None:
    (site / "forgot_plugin.py").write_text(
        '"""A plugin whose author forgot @hookimpl."""\n\n\ndef microalign_register_steps(register):\n'
        "    pass\n"
    )
    named = hookless("forgot_plugin")
    res = cli(site, "-p", "forgot_plugin", "plugins", MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="1")
    assert res.returncode == 0, res.stderr
    assert res.stderr == f"warning: {named}\n"
    assert res.stdout.rstrip("\n").split("\n")[-2:] == ["Plugins that register nothing:", f"  {named}"]
    as_json = cli(site, "-p", "forgot_plugin", "plugins", "--json", MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="1")
    assert json.loads(as_json.stdout)["no_hooks"] == [
        {
            "name": "forgot_plugin",
            "module": "forgot_plugin",
            "unmarked": ["microalign_register_steps"],
            "message": named,
        }
    ]
    dist(site, "microalign-forgot", "0.9", {"forgot": "forgot_plugin"})  # installed: the same warning
    installed = cli(site, "plugins")
    assert installed.returncode == 0
    assert installed.stderr == f"warning: {BROKEN}\nwarning: {hookless('forgot')}\n"


# ------------------------------------------------------------------ in process


def test_load_plugins_keeps_the_failed_entry_point_out_of_the_manager(monkeypatch, caplog) -> None:
    installed = [
        EntryPoint(name="toy", value="toy_plugin", group="microalign"),
        EntryPoint(name="gone", value="no_such_module_here", group="microalign"),
        EntryPoint(name="typo", value="misspelled_plugin", group="microalign"),
    ]
    monkeypatch.delenv("MICROALIGN_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    monkeypatch.delenv("MICROALIGN_PLUGINS", raising=False)
    monkeypatch.setattr(loading, "_entry_points", lambda: installed)
    with caplog.at_level("WARNING", logger="microalign.engine._core.manager"):
        plugins = load_plugins()
    assert "toy.add" in plugins.registry.steps
    assert [d.name for d in plugins.disabled] == ["gone", "typo"]
    assert plugins.disabled[0].message == (
        "plugin 'gone' (module no_such_module_here) disabled: "
        "ModuleNotFoundError: No module named 'no_such_module_here'"
    )
    assert plugins.pm.get_plugin("typo") is None and plugins.pm.get_plugin("toy") is not None
    assert [r.getMessage() for r in caplog.records] == [d.message for d in plugins.disabled]
    # named with -p as well: it was asked for, so its failure is an error, as without the entry point
    with pytest.raises(PluginError, match=r"^plugin 'typo': unknown hook 'microalign_register_step'"):
        load_plugins(["misspelled_plugin"])
