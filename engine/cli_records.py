"""``microalign replay``, ``runs``, ``show`` and ``repair``: the run records."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from typing import Any

from microalign.engine.cli_common import (
    EXIT_FAILED,
    EXIT_OK,
    logs_dir,
    plugins_for,
)


def cmd_replay(args: argparse.Namespace) -> int:
    from microalign.engine.errors import MicroalignError
    from microalign.engine.viewer import open_viewer, serve_web

    if args.reexecute:
        return _reexecute(args)
    rrd = args.run_dir / "run.rrd" if args.run_dir.is_dir() else args.run_dir
    if not rrd.is_file():
        raise MicroalignError(f"{args.run_dir}: no recording (run.rrd) found")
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


def _reexecute(args: argparse.Namespace) -> int:
    from microalign.engine.console import Console
    from microalign.engine.errors import MicroalignError
    from microalign.engine.reexecute import reexecute

    if not (args.run_dir / "summary.json").is_file() and not (args.run_dir / "events.jsonl").is_file():
        raise MicroalignError(f"{args.run_dir}: not a run folder (no summary.json, no events.jsonl)")
    plugins = plugins_for(args.plugin)
    if not args.json:
        plugins.pm.register(Console(), name="microalign.console")
    outcome = reexecute(args.run_dir, plugins, recipe=args.recipe, sets=args.sets, logs_dir=args.logs)
    if args.json:
        print(json.dumps(outcome.as_json(), default=str))
    else:
        print(f"re-executed {args.run_dir} on its frames: {outcome.status}; new record: {outcome.run_dir}")
        print(
            f"  {outcome.frames} frames served; largest distance to a recorded state: "
            f"{outcome.max_distance:.6g} (um or deg)"
        )
        if outcome.error:
            print(f"  error: {outcome.error}")
        if outcome.differences:
            print(f"  {len(outcome.differences)} of {outcome.compared} values differ:")
            for path, old, new in outcome.differences:
                print(f"    {path}: {old!r} -> {new!r}")
        elif outcome.status == "succeeded":
            print(f"  outputs identical ({outcome.compared} values compared)")
    return EXIT_OK if outcome.status == "succeeded" else EXIT_FAILED


def cmd_runs(args: argparse.Namespace) -> int:
    import shutil

    from microalign.engine.runs import find_runs, format_runs, runs_json, select_runs

    logs = logs_dir(args)
    entries = select_runs(find_runs(logs), recipe=args.recipe, status=args.status, limit=args.n)
    if args.json:
        print(json.dumps(runs_json(entries), indent=2))
    else:
        width = shutil.get_terminal_size().columns if sys.stdout.isatty() else None
        print(format_runs(entries, width=width, logs_dir=logs, recipe=args.recipe, status=args.status))
    return EXIT_OK


def cmd_show(args: argparse.Namespace) -> int:
    from microalign.engine.runs import resolve_run
    from microalign.engine.show import show_json, show_run

    run_dir = resolve_run(args.run, logs_dir(args))
    print(json.dumps(show_json(run_dir), indent=2) if args.json else show_run(run_dir))
    return EXIT_OK


def cmd_repair(args: argparse.Namespace) -> int:
    from microalign.engine.repair import repair_run

    report = repair_run(args.run_dir, force=args.force)
    if args.json:
        print(json.dumps(report.as_json()))
        return EXIT_OK
    print(f"{args.run_dir}: marked killed")
    running = f"; it was running step {report.running!r}" if report.running else ""
    print(f"  {report.events} events kept, {report.steps_finished} step executions finished{running}")
    print(f"  {report.frames} frames kept; recording: {report.recording}")
    for action in report.actions:
        print(f"  {action}")
    return EXIT_OK
