"""Plugin loading: built-ins as ordinary plugins, entry points, autoload switch, bad plugins."""

from __future__ import annotations

import json
import os

import pytest
from support import TESTS, run_cli

from microalign.engine._core.errors import PluginError
from microalign.engine._core.manager import BUILTIN_PLUGINS, load_plugins
from microalign.engine._core.registry import Registry


@pytest.fixture
def entry_point_dir(tmp_path):
    """A real installed distribution (a .dist-info on the path) declaring the test plugin in the
    'microalign' entry-point group, as `pip install` of a third-party package would."""
    dist = tmp_path / "microalign_toy-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: microalign-toy\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[microalign]\ntoy = toy_plugin\n")
    return tmp_path


def step_names(res) -> set[str]:
    return {s["name"] for s in json.loads(res.stdout)["steps"]}


@pytest.mark.slow
def test_entry_point_plugins_load_unless_autoload_is_off(entry_point_dir) -> None:
    path = os.pathsep.join([str(entry_point_dir), str(TESTS / "plugins")])
    on = run_cli("plugins", "--json", MICROALIGN_PLUGINS="", PYTHONPATH=path)
    assert "toy.add" in step_names(on)
    off = run_cli(
        "plugins", "--json", MICROALIGN_PLUGINS="", PYTHONPATH=path, MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="1"
    )
    assert "toy.add" not in step_names(off) and "message" in step_names(off)
    recipe = entry_point_dir / "r.yaml"
    recipe.write_text(
        "name: ep\nsteps:\n  - {id: s, use: toy.add, with: {a: 2, b: 3}}\noutputs: {sum: '${s.sum}'}\n"
    )
    args = ("run", str(recipe), "--dry-run", "--json", "--no-rrd", "--logs", str(entry_point_dir / "logs"))
    used = run_cli(*args, MICROALIGN_PLUGINS="", PYTHONPATH=path)
    assert used.returncode == 0 and used.json()["outputs"] == {"sum": 5.0}
    refused = run_cli(*args, MICROALIGN_PLUGINS="", PYTHONPATH=path, MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="1")
    assert refused.returncode == 2 and "unknown step type 'toy.add'" in refused.stderr


def test_builtins_are_ordinary_plugins() -> None:
    plugins = load_plugins()
    names = {plugins.pm.get_name(p) for p in plugins.pm.get_plugins()}
    assert set(BUILTIN_PLUGINS) <= names
    assert plugins.registry.steps["message"].plugin == "microalign.plugins.steps.core"


def test_misspelled_hooks_are_refused() -> None:
    with pytest.raises(
        PluginError, match=r"plugin 'misspelled_plugin': unknown hook 'microalign_register_step'"
    ):
        load_plugins(["misspelled_plugin"])


def test_duplicate_and_malformed_registrations() -> None:
    from toy_plugin import add

    reg = Registry()
    reg.register_step(add, "first")
    with pytest.raises(
        PluginError, match=r"step type 'toy.add' is registered twice: by 'toy_plugin' and 'toy_plugin'"
    ):
        reg.register_step(add, "second")
    with pytest.raises(
        PluginError, match=r"plugin 'bad' registered <function .*> as a step: expected a StepType"
    ):
        reg.register_step(lambda ctx, p: None, "bad")  # type: ignore[arg-type]
    with pytest.raises(PluginError, match=r"plugin 'bad' registered <class 'int'> as a device"):
        reg.register_device(int, "bad")


def test_public_names_resolve_lazily() -> None:
    import microalign.engine as engine

    assert sorted(engine.__all__) == sorted(engine._WHERE)
    for name in engine.__all__:
        assert getattr(engine, name) is not None
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        _ = engine.nope


def test_an_optional_device_field_is_checked_whichever_way_it_is_written(tmp_path) -> None:
    """``Annotated[str, DeviceRef(Camera)] | None`` (fit's camera) names a device like the rest."""
    from support import run_cli

    recipe = tmp_path / "r.yaml"
    recipe.write_text(
        "name: r\ndevices:\n  bench: {use: sim.bench}\nsteps:\n"
        "  - {id: f, use: fit, with: {points: [[0, 0], [1, 0], [0, 1]], model: circle, camera: nowhere}}\n"
    )
    res = run_cli("validate", str(recipe))
    assert res.returncode == 2
    assert f"{recipe}:5:87: step 'f': no device named 'nowhere'" in res.stderr


def test_a_plugin_named_with_p_that_its_entry_point_loaded_already_is_not_loaded_twice(monkeypatch) -> None:
    """An installed plugin is registered under its entry-point name; naming its module with
    ``-p`` as well (a developer's habit) must not fail with "already registered"."""
    from importlib.metadata import EntryPoint

    from microalign.engine._core import manager as loading
    from microalign.engine._core.manager import load_plugins

    # what an installed package's entry point is
    installed = [EntryPoint(name="toy-entry-point", value="toy_plugin", group="microalign")]
    monkeypatch.delenv("MICROALIGN_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    monkeypatch.setattr(loading, "_entry_points", lambda: installed)
    plugins = load_plugins(["toy_plugin"])
    assert "toy.add" in plugins.registry.steps
    assert plugins.pm.get_plugin("toy_plugin") is None  # not registered a second time
