"""``microalign replay``: a run's recording in the Rerun viewer (native, or the web viewer on
127.0.0.1), or with ``--reexecute`` the run's recipe again on its recorded frames.

Standard library and the engine's facade only at the top: ``microalign --help`` imports this
module to build its parser.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

from microalign.engine import EXIT_FAILED, EXIT_OK, Command, UsageError, logs_dir

__all__ = ["COMMAND"]


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "run_dir",
        type=Path,
        help="a run folder, a run id (or a prefix of one) under --logs, or a .rrd file; "
        "with --reexecute also a frame set made elsewhere (a folder with frames/frames.jsonl)",
    )
    parser.add_argument(
        "--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL"
    )
    parser.add_argument("--web-port", type=int, default=None, help="web viewer port (default: a free one)")
    parser.add_argument(
        "--data-port", type=int, default=None, help="port serving the .rrd (default: a free one)"
    )
    parser.add_argument(
        "--reexecute",
        action="store_true",
        help="run the recipe again on the run's recorded frames and compare the outputs with the old ones",
    )
    parser.add_argument(
        "--recipe",
        type=Path,
        default=None,
        help="with --reexecute: this recipe (a file or a shipped recipe's name) instead of the run's own; "
        "needed for a frame set made elsewhere",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        dest="sets",
        help="with --reexecute: override a recipe field (repeatable)",
    )
    parser.add_argument(
        "--logs",
        type=Path,
        default=None,
        metavar="DIR",
        help="where run records are, to look the run id up in; with --reexecute also where the new run goes",
    )
    parser.add_argument("--json", action="store_true", help="with --reexecute: print the comparison as JSON")


def _replay(args: argparse.Namespace) -> int:
    from microalign.engine import MicroalignError, resolve_run
    from microalign.plugins.recorder.observer import RRD_NAME
    from microalign.plugins.recorder.viewer import open_viewer, serve_web

    given: Path = args.run_dir
    if given.is_file() and given.name not in ("summary.json", "events.jsonl") and not args.reexecute:
        rrd = given  # a recording of its own (a .rrd file)
    elif args.reexecute and given.is_dir():  # a run folder or a frame set: reexecute tells which
        return _reexecute(args, given)
    else:  # a run folder, or a run id (or the start of one) under --logs, found as `show` finds it
        try:
            run_dir = resolve_run(str(given), logs_dir(args))
        except MicroalignError as exc:  # the argument names no run: a usage error
            raise UsageError(str(exc)) from None
        if args.reexecute:
            return _reexecute(args, run_dir)
        rrd = run_dir / RRD_NAME
        if not rrd.is_file():
            raise MicroalignError(
                f"{run_dir}: no recording ({RRD_NAME}) in the run's folder (run with --no-rrd?)"
            )
    if not args.web:
        return open_viewer(rrd)

    def terminate(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt  # leave the with-block: the viewer and the file server stop

    signal.signal(signal.SIGTERM, terminate)
    with serve_web(rrd, args.web_port, args.data_port) as server:
        server.wait_ready(30.0)
        print(server.url, flush=True)
        print("serving; press Ctrl-C to stop", file=sys.stderr, flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    return EXIT_OK


def _reexecute(args: argparse.Namespace, run_dir: Path) -> int:
    from microalign.engine import Console, load_plugins, reexecute

    plugins = load_plugins(args.plugin)
    if not args.json:
        plugins.pm.register(Console(), name="microalign.console")
    outcome = reexecute(run_dir, plugins, recipe=args.recipe, sets=args.sets, logs_dir=args.logs)
    if args.json:
        import json  # here: `microalign --help` imports this module and json costs it 7 ms

        print(json.dumps(outcome.as_json(), default=str))
    else:
        print("\n".join(outcome.lines(run_dir)))
    return EXIT_OK if outcome.status == "succeeded" else EXIT_FAILED


COMMAND = Command(
    name="replay",
    help="open a run's recording in the Rerun viewer",
    add_arguments=_arguments,
    run=_replay,
)
