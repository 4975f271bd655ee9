"""Options a plugin adds to ``microalign run`` (the ``microalign.run_options`` entry-point
group): a group of their own in ``run --help``, their values in ``RunInfo.options`` for the
plugin's observers; a broken, clashing or doubly named group is left out whole with a warning
and the run goes on; microalign's recorder adds its options the same way."""

from __future__ import annotations

import json
import os
import textwrap
from pathlib import Path

from support import TESTS, run_cli

MODULE = """
import json

from microalign.engine import RunOptions, hookimpl


def _arguments(group):
    group.add_argument("--ring-light", type=float, default=None, metavar="PERCENT", help="set the ring light")


def _clash(group):
    group.add_argument("--zoom", type=float, help="never added: the next option is run's own")
    group.add_argument("--dry-run", action="store_true", help="a second --dry-run")


RUN_OPTIONS = RunOptions(name="light", title="the ring light", add_arguments=_arguments)
NOT_OPTIONS = object()
TAKEN = RunOptions(name="light", title="a second light", add_arguments=_arguments)
CLASH = RunOptions(name="zoom", title="the zoom", add_arguments=_clash)
BROKEN = RunOptions(name="broken", title="broken", add_arguments=lambda group: 1 / 0)


@hookimpl
def microalign_run_started(run):
    (run.run_dir / "options.json").write_text(json.dumps(dict(run.options)))
"""

RECIPE = """
    name: lit
    devices:
      stage: {use: toy.stage}
    steps:
      - {id: m, use: toy.move, with: {stage: stage, position_um: 3}}
"""


def installed(tmp_path: Path, entries: dict[str, str]) -> dict[str, str]:
    """The environment of a ``microalign`` process that sees a distribution declaring
    ``entries`` as run options, and its module as a plugin."""
    site = tmp_path / "site"
    info = site / "lightopts-1.0.dist-info"
    info.mkdir(parents=True)
    lines = "\n".join(f"{name} = {value}" for name, value in entries.items())
    (info / "entry_points.txt").write_text(
        f"[microalign]\nlight = lightopts\n\n[microalign.run_options]\n{lines}\n"
    )
    (site / "lightopts.py").write_text(textwrap.dedent(MODULE))
    (tmp_path / "lit.yaml").write_text(textwrap.dedent(RECIPE))
    path = os.pathsep.join([str(site), str(TESTS / "plugins")])  # and the toy plugin the suite loads
    return {"PYTHONPATH": path, "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD": ""}


def run_lit(tmp_path: Path, env: dict[str, str], *args: str) -> tuple[dict, str]:
    logs = tmp_path / "logs"
    out = run_cli("run", str(tmp_path / "lit.yaml"), "--dry-run", "--json", "--logs", str(logs), *args, **env)
    assert out.returncode == 0, out.stderr
    run_dir = Path(out.json()["run_dir"])
    return json.loads((run_dir / "options.json").read_text()), out.stderr


def test_a_plugins_options_are_listed_and_reach_its_observers(tmp_path: Path) -> None:
    env = installed(tmp_path, {"light": "lightopts:RUN_OPTIONS"})
    helped = run_cli("run", "--help", **env)
    assert helped.returncode == 0 and helped.stderr == ""
    assert "the ring light:\n  --ring-light PERCENT  set the ring light\n" in helped.stdout
    options, stderr = run_lit(tmp_path, env, "--ring-light", "40", "--no-rrd", "--image-codec", "jpeg")
    assert stderr == ""
    assert options == {
        "recorder": {"viewer": False, "connect": None, "image_codec": "jpeg", "rrd": False},
        "light": {"ring_light": 40.0},
    }
    defaults, _ = run_lit(tmp_path, env)
    assert defaults["light"] == {"ring_light": None} and defaults["recorder"]["rrd"] is True
    bad = run_cli("run", str(tmp_path / "lit.yaml"), "--ring-light", "bright", **env)
    assert bad.returncode == 2 and "argument --ring-light: invalid float value: 'bright'" in bad.stderr
    off = run_cli("run", "--help", **{**env, "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD": "1"})
    assert "--ring-light" not in off.stdout and "--no-rrd" in off.stdout  # microalign's own stay


def test_broken_clashing_and_doubly_named_groups_are_left_out_whole(tmp_path: Path) -> None:
    env = installed(
        tmp_path,
        {
            "light": "lightopts:RUN_OPTIONS",
            "gone": "no_such_module:RUN_OPTIONS",
            "odd": "lightopts:NOT_OPTIONS",
            "taken": "lightopts:TAKEN",
            "clash": "lightopts:CLASH",
            "broken": "lightopts:BROKEN",
        },
    )
    options, stderr = run_lit(tmp_path, env, "--ring-light", "5")
    origin = "entry point {!r} of lightopts-1.0.dist-info"
    assert stderr.splitlines() == [
        f"warning: run options no_such_module:RUN_OPTIONS ({origin.format('gone')}) not loaded: "
        "ModuleNotFoundError: No module named 'no_such_module'",
        f"warning: run options lightopts:NOT_OPTIONS ({origin.format('odd')}) not loaded: "
        "not a microalign RunOptions",
        f"warning: run options 'light' from lightopts:TAKEN ({origin.format('taken')}) left out: the name is taken",
        f"warning: run options 'zoom' from lightopts:CLASH ({origin.format('clash')}) left out: "
        "ArgumentError: argument --dry-run: conflicting option string: --dry-run",
        f"warning: run options 'broken' from lightopts:BROKEN ({origin.format('broken')}) left out: "
        "ZeroDivisionError: division by zero",
    ]
    assert options["light"] == {"ring_light": 5.0} and set(options) == {"recorder", "light"}
    zoom = run_cli("run", str(tmp_path / "lit.yaml"), "--dry-run", "--zoom", "2", **env)
    assert zoom.returncode == 2 and "unrecognized arguments: --zoom 2" in zoom.stderr  # no half group


def test_a_run_from_python_gives_only_the_groups_it_names(tmp_path: Path) -> None:
    """``RunInfo.options`` holds what the caller gave; the recorder's defaults fill the rest."""
    from microalign.engine.testing import run_recipe
    from microalign.plugins.recorder.options import RecorderOptions

    (tmp_path / "lit.yaml").write_text(textwrap.dedent(RECIPE))
    seen = []

    class Spy:
        from microalign.engine import hookimpl

        @hookimpl
        def microalign_run_started(self, run):
            seen.append((dict(run.options), RecorderOptions.of(run)))

    from microalign.engine import load_plugins

    plugins = load_plugins(["toy_plugin"])
    plugins.pm.register(Spy(), name="spy")
    given = {"recorder": {"image_codec": "jpeg"}}
    result = run_recipe(tmp_path / "lit.yaml", plugins=plugins, logs_dir=tmp_path / "logs", options=given)
    assert result.status == "succeeded"
    options, recorder = seen[0]
    assert options == given
    assert (recorder.rrd, recorder.viewer, recorder.connect, recorder.image_codec) == (
        True,
        False,
        None,
        "jpeg",
    )
    assert (result.run_dir / "run.rrd").is_file()
    run_recipe(tmp_path / "lit.yaml", plugins=plugins, logs_dir=tmp_path / "logs")  # testing's default
    assert seen[1][0] == {"recorder": {"rrd": False}} and not seen[1][1].rrd
