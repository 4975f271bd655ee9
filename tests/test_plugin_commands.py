"""Commands a plugin adds (the ``microalign.commands`` entry-point group): listed by ``--help``,
run with their own arguments and exit codes; a broken or clashing one is left out with a warning
and every other command goes on; microalign's own replay, analyze and emulate come the same way."""

from __future__ import annotations

import os
import textwrap
from pathlib import Path

from support import TESTS, run_cli

from microalign.engine._cli.common import entry_points

MODULE = """
import argparse

from microalign.engine import EXIT_OK, Command, MicroalignError, UsageError


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("percent", type=float, help="the intensity to set")


def _run(args: argparse.Namespace) -> int:
    if args.percent < 0:
        raise UsageError(f"percent {args.percent} is below 0")
    if args.percent > 100:
        raise MicroalignError("the light cannot go beyond 100 %")
    print(f"light at {args.percent:g} %, plugins {args.plugin}")
    return EXIT_OK


COMMAND = Command(name="light", help="set the ring light", add_arguments=_arguments, run=_run)
NOT_A_COMMAND = object()
CLASH = Command(name="run", help="a second run", add_arguments=_arguments, run=_run)
"""


def installed(tmp_path: Path, entries: dict[str, str], module: str = MODULE) -> Path:
    """A folder laid out as an installed distribution declaring ``entries`` in the group."""
    site = tmp_path / "site"
    (site / "lightcmd-1.0.dist-info").mkdir(parents=True)
    lines = "\n".join(f"{name} = {value}" for name, value in entries.items())
    (site / "lightcmd-1.0.dist-info" / "entry_points.txt").write_text(f"[microalign.commands]\n{lines}\n")
    (site / "lightcmd.py").write_text(textwrap.dedent(module))
    return site


def path_with(site: Path) -> str:
    return os.pathsep.join([str(site), str(TESTS / "plugins")])  # the toy plugin the suite loads


def test_an_installed_command_is_listed_and_runs(tmp_path) -> None:
    site = installed(tmp_path, {"light": "lightcmd:COMMAND"})
    env = {"PYTHONPATH": path_with(site), "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD": ""}
    listed = run_cli("--help", **env)
    assert listed.returncode == 0 and "set the ring light" in listed.stdout, listed.stderr
    assert listed.stderr == ""
    ran = run_cli("-p", "x", "light", "40", **env)
    assert (ran.returncode, ran.stdout, ran.stderr) == (0, "light at 40 %, plugins ['x']\n", "")
    usage = run_cli("light", "-5", **env)
    assert (usage.returncode, usage.stderr) == (2, "error: percent -5.0 is below 0\n")
    failed = run_cli("light", "150", **env)
    assert (failed.returncode, failed.stderr) == (1, "error: the light cannot go beyond 100 %\n")
    off = run_cli("light", "40", **{**env, "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD": "1"})
    assert off.returncode == 2 and "invalid choice: 'light'" in off.stderr


def test_broken_and_clashing_commands_are_left_out_with_a_warning(tmp_path) -> None:
    site = installed(
        tmp_path,
        {
            "light": "lightcmd:COMMAND",
            "gone": "no_such_module:COMMAND",
            "odd": "lightcmd:NOT_A_COMMAND",
            "clash": "lightcmd:CLASH",
        },
    )
    out = run_cli("light", "40", PYTHONPATH=path_with(site), MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="")
    assert out.returncode == 0 and out.stdout == "light at 40 %, plugins []\n"
    warnings = out.stderr.splitlines()
    assert warnings == [
        "warning: command no_such_module:COMMAND (entry point 'gone' of lightcmd-1.0.dist-info) not loaded: "
        "ModuleNotFoundError: No module named 'no_such_module'",
        "warning: command lightcmd:NOT_A_COMMAND (entry point 'odd' of lightcmd-1.0.dist-info) not loaded: "
        "not a microalign Command",
        "warning: command 'run' from lightcmd:CLASH (entry point 'clash' of lightcmd-1.0.dist-info) left out: "
        "the name is taken",
    ]
    (tmp_path / "logs").mkdir()
    assert run_cli("runs", "--logs", str(tmp_path / "logs"), PYTHONPATH=path_with(site)).returncode == 0


def test_microaligns_own_commands_come_from_its_plugins() -> None:
    listed = run_cli("--help", MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="1")
    for name in ("replay", "analyze", "emulate"):
        assert f"    {name} " in listed.stdout
    assert run_cli("analyze", "--help").stdout.startswith("usage: microalign analyze")


def test_entry_points_are_found_as_importlib_metadata_finds_them() -> None:
    import importlib.metadata

    ours = sorted((n, v) for n, v, _ in entry_points("console_scripts"))
    theirs = sorted((ep.name, ep.value) for ep in importlib.metadata.entry_points(group="console_scripts"))
    assert ours == theirs
