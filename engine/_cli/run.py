"""``microalign run``, ``validate`` and ``ctl``: checking, running and controlling a recipe's run."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from microalign.engine._cli.common import (
    EXIT_ABORTED,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    logs_dir,
    plugins_for,
)


def cmd_validate(args: argparse.Namespace) -> int:
    from microalign.engine._core.errors import RecipeError
    from microalign.engine._recipe.load import load_recipe
    from microalign.engine._recipe.shipped import resolve_recipe

    plugins = plugins_for(args.plugin)
    bad = 0
    for arg in args.recipes:
        path = arg
        try:
            path = resolve_recipe(arg)
            c = load_recipe(path, plugins.registry, args.sets)
            if c.calibration is not None:
                plugins.pm.hook.microalign_check_calibration(path=c.calibration)
        except RecipeError as exc:
            bad += 1
            print(exc, file=sys.stderr)
            continue
        if args.deep:
            from microalign.engine._run.preflight import preflight

            report = preflight(c, plugins, Path(path).resolve().parent)
            if report.violation or report.problem:
                bad += 1
                what = "a move breaks a limit" if report.violation else "the dry run failed"
                print(f"{arg}: pre-flight: {what}: {report.violation or report.problem}", file=sys.stderr)
                continue
            for note in report.notes:
                print(f"{arg}: pre-flight: note: {note}", file=sys.stderr)
            print(
                f"{arg}: ok ({len(c.ids)} steps, {len(c.recipe.devices)} devices; pre-flight: {len(report.plan)} moves within limits)"
            )
            continue
        print(f"{arg}: ok ({len(c.ids)} steps, {len(c.recipe.devices)} devices)")
    return EXIT_USAGE if bad else EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from microalign.engine._cli.console import Console, print_result
    from microalign.engine._core.errors import MicroalignError
    from microalign.engine._core.events import RecordOptions
    from microalign.engine._core.observers import Observers
    from microalign.engine._recipe.load import load_recipe
    from microalign.engine._recipe.shipped import resolve_recipe
    from microalign.engine._run.control import RunControl, Terminal
    from microalign.engine._run.policy import refuse_unanswerable
    from microalign.engine._run.runner import Runner

    plugins = plugins_for(args.plugin)
    resume = None
    if args.resume is not None:
        compiled, resume, recipe_dir = _resumed(args, plugins)
        args.dry_run, args.emulate = (
            bool(resume.previous.get("dry_run")),
            bool(resume.previous.get("emulated")),
        )
    elif args.recipe is None:
        raise UsageError("run: give a recipe file, or --resume RUN_DIR")
    else:
        args.recipe = resolve_recipe(args.recipe)
        compiled = load_recipe(args.recipe, plugins.registry, args.sets)
        recipe_dir = args.recipe.resolve().parent
    if compiled.calibration is not None:  # a broken file is refused before any device opens
        plugins.pm.hook.microalign_check_calibration(path=compiled.calibration)
    if args.plan and not args.emulate:
        args.dry_run = True
    dry_run = args.dry_run or args.emulate
    control = RunControl(
        pause_on_sigint=True,
        terminal=Terminal() if Terminal.attached() else None,
        assume_yes=args.yes,
        serve=True,
    )
    refuse_unanswerable(compiled, dry_run, control)  # before the pre-flight opens anything
    logs = args.logs or Path(os.environ.get("MICROALIGN_LOGS", "logs"))
    report = _preflight(args, compiled, plugins, recipe_dir, logs) if resume is None else None
    console = None
    if not args.json:
        console = Console()
        plugins.pm.register(console, name="microalign.console")
    options = {
        group: {dest: getattr(args, dest) for dest in dests} for group, dests in args.run_options.items()
    }
    runner = Runner(
        compiled,
        Observers(plugins.pm),
        dry_run=dry_run,
        emulate=args.emulate,
        logs_dir=logs,
        record=RecordOptions(frames=not args.no_frames, shared=args.share),
        options=options,
        recipe_dir=recipe_dir,
        resume=resume,
        limits=report.limits if report is not None else {},
        control=control,
        plan_ahead=(report.plan, report.asked) if report is not None else None,
    )
    try:
        result = runner.run()
    except MicroalignError as exc:  # no record was made (its folder could not be): still one JSON answer
        if args.json:
            print(
                json.dumps(
                    {
                        "run_dir": None,
                        "status": "error",
                        "error": {"kind": type(exc).__name__, "message": str(exc)},
                    }
                )
            )
        raise
    s = result.summary
    if args.json:
        keys = ("run_dir", "status", "outputs", "steps", "truth", "error", "record_error")
        out = {k: s[k] for k in keys if k in s}
        print(json.dumps(out | ({"plan": runner.plan} if args.plan else {})))
    else:
        if args.plan:
            from microalign.engine._run.preflight import format_plan

            print(format_plan(runner.plan))
        print_result(s, sys.stdout)
    if s.get("record_error"):  # the result above is whole; the record on disk is not
        print(f"error: {s['record_error']}", file=sys.stderr)
        return EXIT_FAILED
    return {"succeeded": EXIT_OK, "aborted": EXIT_ABORTED}.get(result.status, EXIT_FAILED)


def _preflight(args: argparse.Namespace, compiled: Any, plugins: Any, recipe_dir: Path, logs: Path) -> Any:
    """A real run's pre-flight (see engine/_run/preflight.py): refuse the run on a violation; return
    the report (None when there is none): the real devices' limits, which the real run checks
    on every move too, and the plan that ``confirm`` steps show."""
    from microalign.engine._core.errors import MicroalignError
    from microalign.engine._run.preflight import needs_preflight, preflight

    if args.dry_run or args.emulate or args.no_preflight or not needs_preflight(compiled):
        return None
    missing = [n for n, s in compiled.recipe.devices.items() if s.use and n not in compiled.devices["fake"]]
    if missing:
        print(
            "warning: pre-flight skipped: device(s) " + ", ".join(map(repr, missing)) + " have no 'fake:'",
            file=sys.stderr,
        )
        return None
    report = preflight(compiled, plugins, recipe_dir, logs)
    if report.violation:
        raise MicroalignError(
            f"pre-flight on the simulated bench: {report.violation}. No device was opened "
            "(--no-preflight skips this check)"
        )
    for note in report.notes:
        print(f"warning: pre-flight: {note}", file=sys.stderr)
    if report.problem:
        print(
            f"warning: pre-flight: the dry run failed ({report.problem}); the moves after it are unchecked",
            file=sys.stderr,
        )
    else:
        print(
            f"pre-flight: {len(report.plan)} moves on the simulated bench within the real devices' limits",
            file=sys.stderr,
        )
    return report


def _resumed(args: argparse.Namespace, plugins: Any) -> tuple[Any, Any, Path]:
    """The run to resume: its recipe as recorded, compiled as the original was (relative paths
    from the original recipe's folder), and where it continues."""
    from microalign.engine._core.errors import MicroalignError
    from microalign.engine._recipe.check import check
    from microalign.engine._recipe.load import apply_override
    from microalign.engine._recipe.source import load_file
    from microalign.engine._record.layout import RESOLVED_RECIPE
    from microalign.engine._record.listing import resolve_run
    from microalign.engine._run.resume import plan_resume, resumable

    if args.recipe is not None or args.dry_run or args.emulate:
        raise UsageError(
            "run --resume: the run's own recipe and mode are used; give no recipe, --dry-run or --emulate"
        )
    run_dir = resolve_run(str(args.resume), logs_dir(args))
    args.resume = run_dir
    resolved = run_dir / RESOLVED_RECIPE
    if not resolved.is_file():
        raise MicroalignError(f"{run_dir}: not a run folder (no {RESOLVED_RECIPE})")
    previous = resumable(run_dir)
    recipe_dir = Path(str(previous.get("recipe_dir") or run_dir))
    if not recipe_dir.is_dir():
        raise MicroalignError(
            f"{run_dir}: the recipe's folder {recipe_dir} is gone: its relative paths (calibration) cannot be found"
        )
    src = load_file(resolved, lenient=True)
    for text in args.sets:
        apply_override(src, text)
    compiled = check(src, plugins.registry, recipe_dir)
    return compiled, plan_resume(run_dir, compiled), recipe_dir


def cmd_ctl(args: argparse.Namespace) -> int:
    from microalign.engine._core.ctl import request
    from microalign.engine._record.listing import resolve_run

    run_dir = resolve_run(args.run, logs_dir(args))
    reply = request(run_dir, args.action)
    if reply.get("ok") and args.action == "pause" and reply.get("state") == "pausing":
        deadline = time.monotonic() + args.wait
        while reply.get("state") == "pausing" and time.monotonic() < deadline:
            time.sleep(0.1)
            reply = request(run_dir, "status")
    if args.json:
        print(json.dumps(reply))
    elif not reply.get("ok"):
        print(f"error: {run_dir}: {reply.get('error')}", file=sys.stderr)
    else:
        print(_ctl_line(args.action, reply))
    if not reply.get("ok"):
        return EXIT_FAILED
    if args.action == "pause" and reply.get("state") != "paused":
        if not args.json:
            print(
                f"error: the run did not reach a safe point within {args.wait:g} s (it will pause there)",
                file=sys.stderr,
            )
        return EXIT_FAILED
    return EXIT_OK


def _ctl_line(action: str, reply: dict[str, Any]) -> str:
    state = reply.get("state")
    where = f" {reply['paused_at']}" if state == "paused" and reply.get("paused_at") else ""
    step = f" (step {reply['step']!r}, seq {reply['seq']})" if reply.get("step") and not where else ""
    control = reply.get("control") or {}
    tallies = (
        f"; {control.get('pauses', 0)} pause(s) {control.get('paused_s', 0):.1f} s, "
        f"{control.get('retries', 0)} retry(ies), {control.get('suspensions', 0)} suspension(s)"
    )
    head = {"pause": "paused", "resume": "resumed", "abort": "aborting"}.get(action, str(state))
    if action == "status":
        head = str(state)
    return f"{reply.get('run_id', '')}: {head}{where}{step}{tallies if action == 'status' else ''}"
