"""``microalign runs``, ``prune``, ``show`` and ``repair``: the run records."""

from __future__ import annotations

import argparse
import json
import sys

from microalign.engine._cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    logs_dir,
    plugins_for,
)


def cmd_runs(args: argparse.Namespace) -> int:
    import shutil

    from microalign.engine._record.listing import find_runs, format_runs, output_names, runs_json, select_runs

    logs = logs_dir(args)
    entries = select_runs(find_runs(logs), recipe=args.recipe, status=args.status, limit=args.n)
    columns = (
        _columns(args.columns, output_names(entries), bool(entries)) if args.columns is not None else None
    )
    if args.json:
        print(json.dumps(runs_json(entries), indent=2))
    else:
        width = shutil.get_terminal_size().columns if sys.stdout.isatty() else None
        print(
            format_runs(
                entries, width=width, logs_dir=logs, recipe=args.recipe, status=args.status, columns=columns
            )
        )
    return EXIT_OK


def _columns(text: str, known: list[str], listed: bool) -> list[str]:
    """The output names ``--columns a,b`` gives (``''``: none), each an output of a listed run
    (if any run is ``listed``)."""
    from microalign.engine._cli.common import UsageError

    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known] if listed else []
    if unknown and known:
        raise UsageError(
            f"--columns {text!r}: no listed run has an output {', '.join(map(repr, unknown))}; "
            f"their outputs are {', '.join(known)}"
        )
    if unknown:
        raise UsageError(f"--columns {text!r}: the listed runs have no outputs")
    return names


def cmd_prune(args: argparse.Namespace) -> int:
    from microalign.engine._cli.common import UsageError
    from microalign.engine._core.errors import MicroalignError
    from microalign.engine._record.listing import check_status
    from microalign.engine._record.prune import format_prune, parse_before, prune, prune_json

    if args.keep is None and args.before is None:
        raise UsageError("prune: give --keep N, --before DATE or both (see microalign prune --help)")
    if args.keep is not None and args.keep < 0:
        raise UsageError(f"--keep {args.keep}: give a count of runs to keep, 0 or more")
    try:
        before = parse_before(args.before) if args.before is not None else None
        if args.status is not None:
            check_status(args.status)
    except MicroalignError as exc:
        raise UsageError(str(exc)) from None
    report = prune(
        logs_dir(args),
        keep=args.keep,
        before=before,
        recipe=args.recipe,
        status=args.status,
        dry_run=args.dry_run,
    )
    print(json.dumps(prune_json(report), indent=2) if args.json else format_prune(report))
    return EXIT_FAILED if report.failed else EXIT_OK


def cmd_show(args: argparse.Namespace) -> int:
    from microalign.engine._record.listing import resolve_run
    from microalign.engine._record.show import show_json, show_run

    run_dir = resolve_run(args.run, logs_dir(args))
    print(json.dumps(show_json(run_dir), indent=2) if args.json else show_run(run_dir))
    return EXIT_OK


def cmd_repair(args: argparse.Namespace) -> int:
    from microalign.engine._record.listing import resolve_run
    from microalign.engine._record.repair import repair_run

    run_dir = resolve_run(args.run_dir, logs_dir(args))
    report = repair_run(run_dir, plugins_for(args.plugin).pm.hook, force=args.force)
    if args.json:
        print(json.dumps(report.as_json()))
        return EXIT_OK
    if report.summary_kept:
        print(f"{run_dir}: the run had ended ({report.status}); its files repaired where they needed it")
    elif report.status == "killed":
        print(f"{run_dir}: marked killed")
    else:
        print(f"{run_dir}: its summary rebuilt; the run had finished ({report.status})")
    running = f"; it was running step {report.running!r}" if report.running else ""
    print(f"  {report.events} events kept, {report.steps_finished} step executions finished{running}")
    print(f"  {report.frames} frames kept; recording: {report.recording}")
    for action in report.actions:
        print(f"  {action}")
    return EXIT_OK
