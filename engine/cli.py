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

from microalign.engine.cli_common import EXIT_ABORTED, EXIT_FAILED, EXIT_OK, EXIT_USAGE, UsageError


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


def _parser() -> argparse.ArgumentParser:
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
    r.add_argument("--viewer", action="store_true", help="also stream to a live Rerun viewer it spawns")
    r.add_argument(
        "--connect",
        metavar="URL",
        default=None,
        help="also stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    r.add_argument(
        "--image-codec",
        choices=("lossless", "jpeg"),
        default="lossless",
        help="how images are stored in run.rrd (default lossless)",
    )
    r.add_argument("--no-rrd", action="store_true", help="do not write run.rrd (events and summary only)")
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

    rp = sub.add_parser("replay", help="open a run's recording in the Rerun viewer")
    rp.add_argument(
        "run_dir",
        type=Path,
        help="a run folder, a run id (or a prefix of one) under --logs, or a .rrd file; "
        "with --reexecute also a frame set made elsewhere (a folder with frames/frames.jsonl)",
    )
    rp.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    rp.add_argument("--web-port", type=int, default=None, help="web viewer port (default: a free one)")
    rp.add_argument("--data-port", type=int, default=None, help="port serving the .rrd (default: a free one)")
    rp.add_argument(
        "--reexecute",
        action="store_true",
        help="run the recipe again on the run's recorded frames and compare the outputs with the old ones",
    )
    rp.add_argument(
        "--recipe",
        type=Path,
        default=None,
        help="with --reexecute: this recipe (a file or a shipped recipe's name) instead of the run's own; "
        "needed for a frame set made elsewhere",
    )
    _sets(rp, "with --reexecute: override a recipe field (repeatable)")
    _logs(rp, "where run records are, to look the run id up in; with --reexecute also where the new run goes")
    rp.add_argument("--json", action="store_true", help="with --reexecute: print the comparison as JSON")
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
    rpr.add_argument("--force", action="store_true", help="repair even a run whose summary.json exists")
    rpr.add_argument("--json", action="store_true", help="print what was found and done as JSON")
    em = sub.add_parser(
        "emulate",
        help="serve device protocols on pseudo-terminals (MP-285, Zaber) and print the ports",
        description="Serve each named protocol on a pseudo-terminal backed by one simulated bench and "
        "print its port; a driver opens the port as it would open /dev/ttyUSB0. Runs until Ctrl-C or "
        "SIGTERM. Faults are KIND[@COMMAND][*TIMES] for one emulator: NAME:KIND..., e.g. mp285:silent@m.",
    )
    em.add_argument("protocols", nargs="+", metavar="NAME", help="what to emulate (mp285, zaber, ...)")
    em.add_argument("--seed", type=int, default=1, help="the simulated bench's seed (default 1)")
    em.add_argument(
        "--fault", action="append", default=[], metavar="NAME:FAULT", help="inject a fault (repeatable)"
    )
    em.add_argument(
        "--not-homed", action="store_true", help="Zaber axes start without a reference (flag WR) until homed"
    )
    em.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="multiply the time emulated moves take (default 1; 0: moves end at once)",
    )
    em.add_argument("--json", action="store_true", help="print the ports as one JSON object")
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
    an = sub.add_parser(
        "analyze",
        help="error budget of a pose measurement: worst case of +-e px and Monte-Carlo",
        description="The error of a direction measured from two cameras' image vectors: with +e px on "
        "all four components, the worst case over their 16 sign combinations, and a Monte-Carlo estimate "
        "for points of sigma px with the calibration's own uncertainty. Without --vector, the paper's "
        "tube example: (16, -623) px in L and (-12, -660) px in R.",
    )
    an.add_argument(
        "--calibration",
        default="paper",
        metavar="NAME|FILE",
        help="a shipped calibration by name, or a calibration file (default: %(default)s, the paper's)",
    )
    an.add_argument(
        "--vector",
        action="append",
        default=[],
        metavar="CAM=DU,DV",
        help="a camera's image vector in px, by its name in the calibration file (give two)",
    )
    an.add_argument(
        "--e-px", type=float, default=4.0, help="error per component for the worst case (default 4)"
    )
    an.add_argument(
        "--sigma-px", type=float, default=0.1, help="point sigma for the Monte-Carlo (default 0.1)"
    )
    an.add_argument(
        "--axis-sigma-deg", type=float, default=None, help="camera axis sigma (default: the file's)"
    )
    an.add_argument("--scale-sigma-pct", type=float, default=None, help="scale sigma (default: the file's)")
    an.add_argument("--samples", type=int, default=4000, help="Monte-Carlo samples (default 4000)")
    an.add_argument(
        "--as-written",
        action="store_true",
        help="use the file's rotations as written, not their nearest rotations (as the paper's figures were)",
    )
    an.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    return p


COMMANDS = {
    "validate": "microalign.engine.cli_run",
    "run": "microalign.engine.cli_run",
    "ctl": "microalign.engine.cli_run",
    "replay": "microalign.engine.cli_records",
    "runs": "microalign.engine.cli_records",
    "prune": "microalign.engine.cli_records",
    "show": "microalign.engine.cli_records",
    "repair": "microalign.engine.cli_records",
    "recipes": "microalign.engine.cli_recipes",
    "plugins": "microalign.engine.cli_tools",
    "schema": "microalign.engine.cli_tools",
    "emulate": "microalign.engine.cli_tools",
    "new": "microalign.engine.cli_tools",
    "analyze": "microalign.engine.cli_tools",
}
"""Each command's module (imported when the command runs: ``--help`` imports none of them)."""


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # plugins report through logging (the recorder: "no display", "viewer unreachable")
    logging.basicConfig(level=logging.WARNING, format="warning: %(message)s", stream=sys.stderr)
    try:
        import importlib

        module = importlib.import_module(COMMANDS[args.command])
        return int(getattr(module, "cmd_" + args.command)(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_ABORTED
    except BrokenPipeError:  # `microalign schema | head`: the reader left; not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except Exception as exc:
        from microalign.engine.console import printable
        from microalign.engine.diagnostics import RecipeError
        from microalign.engine.errors import MicroalignError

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
