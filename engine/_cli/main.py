"""The ``microalign`` command line.

Start-up is kept light: this module imports only argparse and the standard library at the top;
each command imports what it needs (pydantic for recipes, numpy and OpenCV inside plugins,
rerun only inside the recorder). ``microalign --help`` imports none of them.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path
from typing import Any, TypeVar

from microalign.engine._cli.common import (
    EXIT_ABORTED,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    Command,
    RunOptions,
    UsageError,
    entry_points,
)

_T = TypeVar("_T")

BUILTIN_COMMANDS: tuple[str, ...] = (
    "microalign.plugins.recorder.replay:COMMAND",
    "microalign.devices.serial.emulate_command:COMMAND",
    "microalign.plugins.steps.analyze:COMMAND",
)
"""The commands microalign's own plugins add, loaded like a third party's."""
COMMAND_GROUP = "microalign.commands"
"""The entry-point group of commands: ``NAME = "module:ATTRIBUTE"``, naming a :class:`Command`."""
BUILTIN_RUN_OPTIONS: tuple[str, ...] = ("microalign.plugins.recorder.options:RUN_OPTIONS",)
"""The groups of ``run`` options microalign's own plugins add, loaded like a third party's."""
RUN_OPTIONS_GROUP = "microalign.run_options"
"""The entry-point group of ``run`` options: ``NAME = "module:ATTRIBUTE"``, naming a
:class:`RunOptions`."""
_AUTOLOAD_OFF_ENV = "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD"  # as for plugins: no entry points at all


def _sets(parser: argparse.ArgumentParser, help: str) -> None:
    parser.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="sets", help=help)


def _logs(parser: argparse.ArgumentParser, help: str) -> None:
    parser.add_argument("--logs", type=Path, default=None, metavar="DIR", help=help)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        ours = version("microalign")
    except PackageNotFoundError:  # run from a source tree that was never installed
        ours = "unknown (not installed)"
    return f"microalign {ours} (Python {sys.version.split()[0]})"


class _Version(argparse.Action):
    """``--version``, looked up only when asked for (importlib.metadata costs ``--help`` ~20 ms)."""

    def __init__(self, option_strings: list[str], dest: str, help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser: argparse.ArgumentParser, *args: object, **kwargs: object) -> None:
        print(_version())
        parser.exit()


def _load(ref: str, origin: str, kind: type[_T], what: str, default: str) -> _T | None:
    """The ``kind`` (a :class:`Command` or :class:`RunOptions`) that ``module:ATTRIBUTE`` names,
    or None (and a warning) if it cannot be had: a broken plugin must not take the whole command
    line down."""
    import importlib

    module_name, _, attribute = ref.partition(":")
    try:
        found = getattr(importlib.import_module(module_name), attribute or default)
    except Exception as exc:  # an installed plugin's bug: reported, and the others go on
        print(f"warning: {what} {ref} ({origin}) not loaded: {type(exc).__name__}: {exc}", file=sys.stderr)
        return None
    if not isinstance(found, kind):
        print(
            f"warning: {what} {ref} ({origin}) not loaded: not a microalign {kind.__name__}", file=sys.stderr
        )
        return None
    return found


def _plugin_commands() -> dict[str, Command]:
    """The commands plugins add: microalign's own, then the ``microalign.commands`` entry points.
    One that takes the name of a command already there is left out, with a warning."""
    refs = [(ref, "built in") for ref in BUILTIN_COMMANDS]
    if not os.environ.get(_AUTOLOAD_OFF_ENV):
        refs += [
            (value, f"entry point {name!r} of {dist}") for name, value, dist in entry_points(COMMAND_GROUP)
        ]
    found: dict[str, Command] = {}
    for ref, origin in refs:
        command = _load(ref, origin, Command, "command", "COMMAND")
        if command is None:
            continue
        if command.name in COMMANDS or command.name in found:
            print(
                f"warning: command {command.name!r} from {ref} ({origin}) left out: the name is taken",
                file=sys.stderr,
            )
            continue
        found[command.name] = command
    return found


def _add_command(sub: Any, command: Command | None) -> None:
    if command is None:
        return
    parser = sub.add_parser(command.name, help=command.help, description=command.description or command.help)
    command.add_arguments(parser)
    parser.set_defaults(plugin_command=command)


def _run_arguments(r: argparse.ArgumentParser) -> None:
    """The options of ``run`` that are the engine's own (plugins add theirs: :func:`_run_options`)."""
    r.add_argument(
        "recipe", type=Path, nargs="?", help="a recipe file (YAML), or the name of a shipped recipe"
    )
    r.add_argument(
        "--resume",
        default=None,
        metavar="RUN",
        help="continue a failed, aborted or killed run from the step that did not finish, into its record "
        "(its folder, or its run id or a prefix of one under --logs)",
    )
    r.add_argument(
        "--dry-run",
        action="store_true",
        help="use each device's fake (the simulated bench): no hardware moves",
    )
    r.add_argument(
        "--emulate",
        action="store_true",
        help="a dry run whose serial devices use their real drivers, talking to protocol emulators"
        " on pseudo-terminals that move the simulated bench",
    )
    _sets(r, "override a recipe field, e.g. vars.seed=3 (value parsed as YAML; repeatable)")
    r.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object (run_dir, status, outputs, steps, truth) and nothing else",
    )
    _logs(r, "where run records go (default: $MICROALIGN_LOGS or ./logs)")
    r.add_argument(
        "--plan",
        action="store_true",
        help="a dry run (unless --emulate) that also prints every move the steps commanded",
    )
    r.add_argument(
        "--no-preflight",
        action="store_true",
        help="skip the pre-flight dry run that checks a real run's moves against the real devices' limits",
    )
    r.add_argument(
        "--no-frames", action="store_true", help="do not keep the grabbed frames in frames/ (PNG, lossless)"
    )
    r.add_argument(
        "--share",
        action="store_true",
        help="let other users read the run's record (its folder 0755; by default 0700, the owner's only)",
    )
    r.add_argument(
        "-y",
        "--yes",
        action="store_true",
        help="answer yes to every confirm step (needed without a terminal)",
    )


def _run_options(r: argparse.ArgumentParser) -> None:
    """The plugins' groups of ``run`` options: microalign's own, then the
    ``microalign.run_options`` entry points. A group whose ``add_arguments`` fails, or takes an
    option ``run`` has already, is left out whole, with a warning: each is first tried on a
    scratch parser, so that a failure cannot leave half a group behind in ``r``."""
    refs = [(ref, "built in") for ref in BUILTIN_RUN_OPTIONS]
    if not os.environ.get(_AUTOLOAD_OFF_ENV):
        refs += [
            (value, f"entry point {name!r} of {dist}")
            for name, value, dist in entry_points(RUN_OPTIONS_GROUP)
        ]
    added: list[RunOptions] = []
    dests: dict[str, list[str]] = {}
    for ref, origin in refs:
        options = _load(ref, origin, RunOptions, "run options", "RUN_OPTIONS")
        if options is None:
            continue
        problem = "the name is taken" if options.name in dests else _tried(options, added)
        if problem:
            print(
                f"warning: run options {options.name!r} from {ref} ({origin}) left out: {problem}",
                file=sys.stderr,
            )
            continue
        group = r.add_argument_group(options.title)
        options.add_arguments(group)
        dests[options.name] = [action.dest for action in group._group_actions]  # argparse's own list
        added.append(options)
    r.set_defaults(run_options=dests)


def _tried(options: RunOptions, added: list[RunOptions]) -> str | None:
    """Why ``options`` cannot join ``run`` after the groups ``added``, or None if it can."""
    scratch = argparse.ArgumentParser()
    _run_arguments(scratch)
    for other in added:
        other.add_arguments(scratch.add_argument_group(other.title))
    try:
        options.add_arguments(scratch.add_argument_group(options.title))
    except Exception as exc:  # an option `run` has already, or the plugin's own bug
        return f"{type(exc).__name__}: {exc}"
    return None


def _parser() -> argparse.ArgumentParser:
    plugin_commands = _plugin_commands()
    p = argparse.ArgumentParser(
        prog="microalign",
        description="Vision-guided microassembly: run, check and replay YAML recipes.",
    )
    p.add_argument(
        "-p",
        "--plugin",
        action="append",
        default=[],
        metavar="MODULE",
        help="load a plugin module by name (repeatable)",
    )
    p.add_argument("-V", "--version", action=_Version, help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    r = sub.add_parser("run", help="run a recipe", description="Run a recipe and record it.")
    _run_arguments(r)
    _run_options(r)

    v = sub.add_parser("validate", help="check recipes without opening any device")
    v.add_argument("recipes", type=Path, nargs="+", help="recipe files, or names of shipped recipes")
    _sets(v, "check with these overrides applied")
    v.add_argument(
        "--deep",
        action="store_true",
        help="also dry-run each recipe on the simulated bench, checking every commanded move against the "
        "real devices' limits (the pre-flight of a real run)",
    )

    pl = sub.add_parser("plugins", help="list step and device types with their parameters")
    pl.add_argument("--json", action="store_true", help="machine-readable output")
    pl.add_argument("--markdown", action="store_true", help="the reference as Markdown (docs/reference.md)")

    sub.add_parser("schema", help="print the JSON Schema of recipes (for editors)")

    rc = sub.add_parser(
        "recipes",
        help="list the recipes shipped with microalign, show one, or copy one to start from",
        description="The recipes and calibration files installed with microalign. `microalign run NAME` "
        "runs a shipped recipe by name; a recipe's `calibration: NAME` names a shipped calibration.",
    )
    rc.add_argument(
        "action",
        nargs="?",
        choices=("list", "show", "copy"),
        default="list",
        help="what to do (default list)",
    )
    rc.add_argument("name", nargs="?", help="show, copy: the recipe's name")
    rc.add_argument("dir", nargs="?", type=Path, default=Path("."), help="copy: where to (default: here)")
    rc.add_argument("--force", action="store_true", help="copy: overwrite a file of that name")
    rc.add_argument("--json", action="store_true", help="list: print a JSON object")

    _add_command(sub, plugin_commands.pop("replay", None))
    rs = sub.add_parser("runs", help="list the run records (newest first)")
    _logs(rs, "where run records are (default: $MICROALIGN_LOGS or ./logs)")
    rs.add_argument(
        "--recipe", default=None, metavar="TEXT", help="only runs of recipes whose name contains TEXT"
    )
    rs.add_argument(
        "--status", default=None, help="only runs that ended so (succeeded, failed, aborted, ...)"
    )
    rs.add_argument("-n", type=int, default=None, metavar="N", help="only the newest N")
    rs.add_argument("--json", action="store_true", help="print a JSON list")
    rs.add_argument(
        "--columns",
        default=None,
        metavar="A,B",
        help="the output columns to show (default: the recipes' scalar outputs, at most 6)",
    )
    pr = sub.add_parser(
        "prune",
        help="delete old run records",
        description="Delete old run records under --logs: with --keep N all but the newest N, with "
        "--before DATE those started before DATE; given both, a record goes only if both hold (it is "
        "not among the newest N and it started before DATE). --recipe and --status choose the "
        "records first (--keep counts among those). A running or paused run (its control socket "
        "answers) is never deleted, nor a symbolic link, nor anything that is not a run folder. No "
        "confirmation is asked: --dry-run lists what would go.",
    )
    _logs(pr, "where run records are (default: $MICROALIGN_LOGS or ./logs)")
    pr.add_argument("--keep", type=int, default=None, metavar="N", help="keep the newest N")
    pr.add_argument(
        "--before",
        default=None,
        metavar="DATE",
        help="delete those started before DATE: an ISO date or date and time, e.g. 2026-12-01 or "
        "2026-12-01T12:00 (local time)",
    )
    pr.add_argument(
        "--recipe", default=None, metavar="TEXT", help="only runs of recipes whose name contains TEXT"
    )
    pr.add_argument("--status", default=None, help="only runs that ended so (succeeded, failed, ...)")
    pr.add_argument("--dry-run", action="store_true", help="delete nothing: list what would go, with sizes")
    pr.add_argument("--json", action="store_true", help="print what was chosen and done as JSON")
    sh = sub.add_parser("show", help="print one run's summary")
    sh.add_argument("run", help="a run folder, or a run id (or a prefix of one) under --logs")
    _logs(sh, "where run records are (default: $MICROALIGN_LOGS or ./logs)")
    sh.add_argument("--json", action="store_true", help="print the summary as JSON")
    rpr = sub.add_parser(
        "repair",
        help="make a killed run's record whole and mark it killed",
        description="After a run's process was killed: keep every whole event, rebuild summary.json from "
        "them, repair run.rrd (the original kept as run.rrd.killed), end frames.jsonl at its last whole "
        "line, and mark the run killed. Nothing is deleted.",
    )
    rpr.add_argument(
        "run_dir", help="the killed run's folder, or its run id (or a prefix of one) under --logs"
    )
    _logs(rpr, "where run records are (default: $MICROALIGN_LOGS or ./logs)")
    rpr.add_argument(
        "--force",
        action="store_true",
        help="also a run that ended: repair its files (the recording), its events and summary kept as they are",
    )
    rpr.add_argument("--json", action="store_true", help="print what was found and done as JSON")
    _add_command(sub, plugin_commands.pop("emulate", None))
    ct = sub.add_parser(
        "ctl",
        help="pause, resume, abort or ask the status of a running run",
        description="Control a running run from another terminal, through its control socket "
        "(RUN_DIR/control.sock, owner only). pause holds the run at its next safe point (between "
        "steps, or at the next frame of a long step) and waits until it holds.",
    )
    ct.add_argument("run", help="the run's folder, or its run id (or a prefix of one) under --logs")
    ct.add_argument("action", choices=("pause", "resume", "abort", "status"), help="what to do")
    _logs(ct, "where run records are (default: $MICROALIGN_LOGS or ./logs)")
    ct.add_argument(
        "--wait",
        type=float,
        default=60.0,
        metavar="S",
        help="pause: how long to wait for the run to hold (default 60 s)",
    )
    ct.add_argument("--json", action="store_true", help="print the run's answer as JSON")
    nw = sub.add_parser(
        "new", help="write a commented starting file", description="Write a commented file to start from."
    )
    nw.add_argument("kind", choices=["recipe"], help="what to write")
    nw.add_argument("name", help="its name: the recipe's name and file name (NAME.yaml)")
    nw.add_argument("--dir", type=Path, default=Path("."), help="where to write it (default: here)")
    _add_command(sub, plugin_commands.pop("analyze", None))
    for command in plugin_commands.values():  # a third party's, after microalign's own
        _add_command(sub, command)
    return p


COMMANDS = {
    "validate": "microalign.engine._cli.run",
    "run": "microalign.engine._cli.run",
    "ctl": "microalign.engine._cli.run",
    "runs": "microalign.engine._cli.records",
    "prune": "microalign.engine._cli.records",
    "show": "microalign.engine._cli.records",
    "repair": "microalign.engine._cli.records",
    "recipes": "microalign.engine._cli.recipes",
    "plugins": "microalign.engine._cli.tools",
    "schema": "microalign.engine._cli.tools",
    "new": "microalign.engine._cli.tools",
}
"""Each command's module (imported when the command runs: ``--help`` imports none of them)."""


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # plugins report through logging (the recorder: "no display", "viewer unreachable")
    logging.basicConfig(level=logging.WARNING, format="warning: %(message)s", stream=sys.stderr)
    try:
        import importlib

        command: Command | None = getattr(args, "plugin_command", None)
        if command is not None:
            return int(command.run(args))
        module = importlib.import_module(COMMANDS[args.command])
        return int(getattr(module, "cmd_" + args.command)(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_ABORTED
    except BrokenPipeError:  # `microalign schema | head`: the reader left; not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except Exception as exc:
        from microalign.engine._core.errors import MicroalignError, RecipeError
        from microalign.engine._core.text import printable

        if isinstance(exc, RecipeError):
            print(printable(str(exc)), file=sys.stderr)
            return EXIT_USAGE
        if isinstance(exc, UsageError):
            print(printable(f"error: {exc}"), file=sys.stderr)
            return EXIT_USAGE
        if isinstance(exc, MicroalignError):
            print(printable(f"error: {exc}"), file=sys.stderr)
            return EXIT_FAILED
        if os.environ.get("MICROALIGN_DEBUG"):
            raise
        print(
            f"internal error: {type(exc).__name__}: {exc} (set MICROALIGN_DEBUG=1 for the traceback; "
            "please report it)",
            file=sys.stderr,
        )
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
