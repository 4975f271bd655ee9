"""The ``microalign`` command line.

Start-up is kept light: this module imports only argparse and the standard library at the top;
each command imports what it needs (pydantic for recipes, numpy and OpenCV inside plugins,
rerun only inside the recorder). ``microalign --help`` imports none of them.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_ABORTED = 0, 1, 2, 130


def _sets(parser: argparse.ArgumentParser, help: str) -> None:
    parser.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="sets", help=help)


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
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    r = sub.add_parser("run", help="run a recipe", description="Run a recipe and record it.")
    r.add_argument("recipe", type=Path, nargs="?", help="the recipe file (YAML)")
    r.add_argument(
        "--resume",
        type=Path,
        default=None,
        metavar="RUN_DIR",
        help="continue a failed, aborted or killed run from the step that did not finish, into its record",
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
    r.add_argument(
        "--logs",
        type=Path,
        default=None,
        metavar="DIR",
        help="where run records go (default: $MICROALIGN_LOGS or ./logs)",
    )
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
        "-y",
        "--yes",
        action="store_true",
        help="answer yes to every confirm step (needed without a terminal)",
    )

    v = sub.add_parser("validate", help="check recipes without opening any device")
    v.add_argument("recipes", type=Path, nargs="+", help="recipe files")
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

    rp = sub.add_parser("replay", help="open a run's recording in the Rerun viewer")
    rp.add_argument("run_dir", type=Path, help="a run folder (logs/...) or a .rrd file")
    rp.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    rp.add_argument("--web-port", type=int, default=None, help="web viewer port (default: a free one)")
    rp.add_argument("--data-port", type=int, default=None, help="port serving the .rrd (default: a free one)")
    rp.add_argument(
        "--reexecute",
        action="store_true",
        help="run the recipe again on the run's recorded frames and compare the outputs with the old ones",
    )
    rp.add_argument(
        "--recipe", type=Path, default=None, help="with --reexecute: this recipe instead of the run's own"
    )
    _sets(rp, "with --reexecute: override a recipe field (repeatable)")
    rp.add_argument(
        "--logs", type=Path, default=None, metavar="DIR", help="with --reexecute: where the new run goes"
    )
    rp.add_argument("--json", action="store_true", help="with --reexecute: print the comparison as JSON")
    rs = sub.add_parser("runs", help="list the run records (newest first)")
    rs.add_argument(
        "--logs",
        type=Path,
        default=None,
        metavar="DIR",
        help="where run records are (default: $MICROALIGN_LOGS or ./logs)",
    )
    rs.add_argument(
        "--recipe", default=None, metavar="TEXT", help="only runs of recipes whose name contains TEXT"
    )
    rs.add_argument(
        "--status", default=None, help="only runs that ended so (succeeded, failed, aborted, ...)"
    )
    rs.add_argument("-n", type=int, default=None, metavar="N", help="only the newest N")
    rs.add_argument("--json", action="store_true", help="print a JSON list")
    sh = sub.add_parser("show", help="print one run's summary")
    sh.add_argument("run", help="a run folder, or a run id (or a prefix of one) under --logs")
    sh.add_argument(
        "--logs",
        type=Path,
        default=None,
        metavar="DIR",
        help="where run records are (default: $MICROALIGN_LOGS or ./logs)",
    )
    sh.add_argument("--json", action="store_true", help="print the summary as JSON")
    rpr = sub.add_parser(
        "repair",
        help="make a killed run's record whole and mark it killed",
        description="After a run's process was killed: keep every whole event, rebuild summary.json from "
        "them, repair run.rrd (the original kept as run.rrd.killed), end frames.jsonl at its last whole "
        "line, and mark the run killed. Nothing is deleted.",
    )
    rpr.add_argument("run_dir", type=Path, help="the killed run's folder")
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
    ct.add_argument(
        "--logs",
        type=Path,
        default=None,
        metavar="DIR",
        help="where run records are (default: $MICROALIGN_LOGS or ./logs)",
    )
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
        type=Path,
        default=Path("recipes/calibration/paper.yaml"),
        help="calibration file (default: %(default)s, the paper's)",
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


def _plugins(extra: list[str]) -> Any:
    from microalign.engine.plugins import load_plugins

    return load_plugins(extra)


def cmd_validate(args: argparse.Namespace) -> int:
    from microalign.engine.diagnostics import RecipeError
    from microalign.engine.load import load_recipe

    plugins = _plugins(args.plugin)
    bad = 0
    for path in args.recipes:
        try:
            c = load_recipe(path, plugins.registry, args.sets)
            if c.calibration is not None:
                plugins.pm.hook.microalign_check_calibration(path=c.calibration)
        except RecipeError as exc:
            bad += 1
            print(exc, file=sys.stderr)
            continue
        if args.deep:
            from microalign.engine.preflight import preflight

            report = preflight(c, plugins, Path(path).resolve().parent)
            if report.violation or report.problem:
                bad += 1
                what = "a move breaks a limit" if report.violation else "the dry run failed"
                print(f"{path}: pre-flight: {what}: {report.violation or report.problem}", file=sys.stderr)
                continue
            for note in report.notes:
                print(f"{path}: pre-flight: note: {note}", file=sys.stderr)
            print(
                f"{path}: ok ({len(c.ids)} steps, {len(c.recipe.devices)} devices; pre-flight: {len(report.plan)} moves within limits)"
            )
            continue
        print(f"{path}: ok ({len(c.ids)} steps, {len(c.recipe.devices)} devices)")
    return EXIT_USAGE if bad else EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from microalign.engine.console import Console, print_result
    from microalign.engine.control import RunControl, Terminal
    from microalign.engine.load import load_recipe
    from microalign.engine.observe import Observers
    from microalign.engine.run import RecordingOptions
    from microalign.engine.run_policy import refuse_unanswerable
    from microalign.engine.runner import Runner

    plugins = _plugins(args.plugin)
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
    report = _preflight(args, compiled, plugins, recipe_dir) if resume is None else None
    logs = args.logs or Path(os.environ.get("MICROALIGN_LOGS", "logs"))
    console = None
    if not args.json:
        console = Console()
        plugins.pm.register(console, name="microalign.console")
    recording = RecordingOptions(
        not args.no_rrd, args.viewer, args.connect, args.image_codec, not args.no_frames
    )
    runner = Runner(
        compiled,
        Observers(plugins.pm),
        dry_run=dry_run,
        emulate=args.emulate,
        logs_dir=logs,
        recording=recording,
        recipe_dir=recipe_dir,
        resume=resume,
        limits=report.limits if report is not None else {},
        control=control,
        plan_ahead=(report.plan, report.asked) if report is not None else None,
    )
    result = runner.run()
    s = result.summary
    if args.json:
        keys = ("run_dir", "status", "outputs", "steps", "truth", "error")
        out = {k: s[k] for k in keys if k in s}
        print(json.dumps(out | ({"plan": runner.plan} if args.plan else {})))
    else:
        if args.plan:
            from microalign.engine.preflight import format_plan

            print(format_plan(runner.plan))
        print_result(s, sys.stdout)
    return {"succeeded": EXIT_OK, "aborted": EXIT_ABORTED}.get(result.status, EXIT_FAILED)


def _preflight(args: argparse.Namespace, compiled: Any, plugins: Any, recipe_dir: Path) -> Any:
    """A real run's pre-flight (see engine/preflight.py): refuse the run on a violation; return
    the report (None when there is none): the real devices' limits, which the real run checks
    on every move too, and the plan that ``confirm`` steps show."""
    from microalign.engine.errors import MicroalignError
    from microalign.engine.preflight import needs_preflight, preflight

    if args.dry_run or args.emulate or args.no_preflight or not needs_preflight(compiled):
        return None
    missing = [n for n, s in compiled.recipe.devices.items() if s.use and n not in compiled.devices["fake"]]
    if missing:
        print(
            "warning: pre-flight skipped: device(s) " + ", ".join(map(repr, missing)) + " have no 'fake:'",
            file=sys.stderr,
        )
        return None
    report = preflight(compiled, plugins, recipe_dir)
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


class UsageError(Exception):
    """The command line is wrong: the message says how."""


def _resumed(args: argparse.Namespace, plugins: Any) -> tuple[Any, Any, Path]:
    """The run to resume: its recipe as recorded, compiled as the original was (relative paths
    from the original recipe's folder), and where it continues."""
    from microalign.engine.check import check
    from microalign.engine.errors import MicroalignError
    from microalign.engine.load import apply_override
    from microalign.engine.resume import plan_resume, resumable
    from microalign.engine.source import load_file

    run_dir: Path = args.resume
    if args.recipe is not None or args.dry_run or args.emulate:
        raise UsageError(
            "run --resume: the run's own recipe and mode are used; give no recipe, --dry-run or --emulate"
        )
    resolved = run_dir / "recipe.resolved.yaml"
    if not resolved.is_file():
        raise MicroalignError(f"{run_dir}: not a run folder (no recipe.resolved.yaml)")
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


def cmd_plugins(args: argparse.Namespace) -> int:
    from microalign.engine.reference import describe_plugins, format_plugins, markdown_reference

    if args.markdown:
        print(markdown_reference(_plugins(args.plugin).registry), end="")
        return EXIT_OK
    info = describe_plugins(_plugins(args.plugin).registry)
    print(json.dumps(info, indent=2) if args.json else format_plugins(info))
    return EXIT_OK


def cmd_schema(args: argparse.Namespace) -> int:
    from microalign.engine.reference import recipe_schema

    print(json.dumps(recipe_schema(_plugins(args.plugin).registry), indent=2))
    return EXIT_OK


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
    plugins = _plugins(args.plugin)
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


def _logs(args: argparse.Namespace) -> Path:
    return Path(args.logs or os.environ.get("MICROALIGN_LOGS", "logs"))


def cmd_runs(args: argparse.Namespace) -> int:
    import shutil

    from microalign.engine.runs import find_runs, format_runs, runs_json, select_runs

    logs = _logs(args)
    entries = select_runs(find_runs(logs), recipe=args.recipe, status=args.status, limit=args.n)
    if args.json:
        print(json.dumps(runs_json(entries), indent=2))
    else:
        width = shutil.get_terminal_size().columns if sys.stdout.isatty() else None
        print(format_runs(entries, width=width, logs_dir=logs, recipe=args.recipe, status=args.status))
    return EXIT_OK


def cmd_show(args: argparse.Namespace) -> int:
    from microalign.engine.runs import resolve_run, show_json, show_run

    run_dir = resolve_run(args.run, _logs(args))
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


def cmd_emulate(args: argparse.Namespace) -> int:
    from microalign.engine.context import EmulatorOptions
    from microalign.engine.errors import MicroalignError

    plugins = _plugins(args.plugin)
    known: dict[str, tuple[str, Any]] = {}
    plugins.pm.hook.microalign_register_emulators(
        register=lambda name, description, start: known.setdefault(name, (description, start))
    )
    unknown = [n for n in args.protocols if n not in known]
    if unknown:
        print(f"error: no emulator {unknown[0]!r}; known: {', '.join(sorted(known))}", file=sys.stderr)
        return EXIT_USAGE
    faults: dict[str, list[str]] = {}
    for text in args.fault:
        name, sep, fault = text.partition(":")
        if not sep or name not in args.protocols:
            print(
                f"error: --fault {text!r}: write NAME:FAULT with NAME one of {args.protocols}",
                file=sys.stderr,
            )
            return EXIT_USAGE
        faults.setdefault(name, []).append(fault)
    shared: dict[str, Any] = {}
    served: dict[str, Any] = {}
    stop = {"now": False}

    def request_stop(signum: int, frame: object) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, request_stop)
    try:
        for name in dict.fromkeys(args.protocols):
            options = EmulatorOptions(
                tuple(faults.get(name, ())), args.seed, not args.not_homed, args.time_scale, shared
            )
            try:
                served[name] = known[name][1](options)
            except (ValueError, MicroalignError) as exc:
                print(f"error: {name}: {exc}", file=sys.stderr)
                return EXIT_USAGE
        ports = {name: s.path for name, s in served.items()}
        if args.json:
            print(json.dumps(ports), flush=True)
        else:
            for name, path in ports.items():
                print(f"{name}: {path}", flush=True)
            print("serving until Ctrl-C", file=sys.stderr, flush=True)
        while not stop["now"] and not all(_hung_up(s) for s in served.values()):
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        for s in served.values():
            s.close()
    return EXIT_OK


def cmd_ctl(args: argparse.Namespace) -> int:
    from microalign.engine.ctl import request
    from microalign.engine.runs import resolve_run

    run_dir = resolve_run(args.run, _logs(args))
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


def _hung_up(served: Any) -> bool:
    """Whether an emulator has closed its port (a ``hangup`` fault): then there is no more to serve."""
    event = getattr(served, "hung_up", None)
    return bool(event is not None and event.is_set())


def cmd_new(args: argparse.Namespace) -> int:
    import re

    from microalign.engine.errors import MicroalignError
    from microalign.engine.templates import recipe_template

    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_.-]*", args.name):
        raise MicroalignError(
            f"{args.name!r} is not a usable recipe name: start with a letter; letters, digits, _ . - only"
        )
    path = args.dir / f"{args.name}.yaml"
    if path.exists():
        raise MicroalignError(f"{path} exists already; not overwritten (choose another name or delete it)")
    args.dir.mkdir(parents=True, exist_ok=True)
    path.write_text(recipe_template(args.name), encoding="utf-8")
    print(f"wrote {path}: try `microalign validate {path}` and `microalign run {path} --dry-run`")
    return EXIT_OK


ANALYZE_STEP = "error_budget"
"""The step type `analyze` runs on its own: the engine knows it only by this name."""


def cmd_analyze(args: argparse.Namespace) -> int:
    from microalign.engine.errors import MicroalignError
    from microalign.engine.standalone import run_alone

    cameras: dict[str, dict[str, list[float]]] = {}
    for text in args.vector:
        name, _, rest = text.partition("=")
        try:
            du, dv = (float(x) for x in rest.split(","))
        except ValueError:
            raise MicroalignError(f"--vector {text!r}: expected CAM=DU,DV, such as L=16,-623") from None
        cameras[name.strip()] = {"image_vector_px": [du, dv]}
    params: dict[str, Any] = {"e_px": args.e_px, "sigma_px": args.sigma_px, "samples": args.samples}
    params["as_written"] = args.as_written
    if cameras:
        params["cameras"] = cameras
    if args.axis_sigma_deg is not None:
        params["axis_sigma_deg"] = args.axis_sigma_deg
    if args.scale_sigma_pct is not None:
        params["scale_sigma_pct"] = args.scale_sigma_pct
    calibration = args.calibration.resolve()
    if not calibration.is_file():
        raise MicroalignError(f"calibration file {args.calibration} not found (give --calibration FILE)")
    outputs, log = run_alone(_plugins(args.plugin).registry, ANALYZE_STEP, params, calibration)
    if args.json:
        print(json.dumps(outputs))
        return EXIT_OK
    for line in log:
        print(line, file=sys.stderr)
    width = max(len(k) for k in outputs)
    for key, value in outputs.items():
        print(f"{key:{width}}  {value:.4f}" if isinstance(value, float) else f"{key:{width}}  {value}")
    return EXIT_OK


COMMANDS = {
    "runs": cmd_runs,
    "repair": cmd_repair,
    "show": cmd_show,
    "emulate": cmd_emulate,
    "run": cmd_run,
    "validate": cmd_validate,
    "plugins": cmd_plugins,
    "schema": cmd_schema,
    "replay": cmd_replay,
    "ctl": cmd_ctl,
    "analyze": cmd_analyze,
    "new": cmd_new,
}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # plugins report through logging (the recorder: "no display", "viewer unreachable")
    logging.basicConfig(level=logging.WARNING, format="warning: %(message)s", stream=sys.stderr)
    try:
        return int(COMMANDS[args.command](args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_ABORTED
    except BrokenPipeError:  # `microalign schema | head`: the reader left; not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except Exception as exc:
        from microalign.engine.diagnostics import RecipeError
        from microalign.engine.errors import MicroalignError

        if isinstance(exc, RecipeError):
            print(exc, file=sys.stderr)
            return EXIT_USAGE
        if isinstance(exc, UsageError):
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        if isinstance(exc, MicroalignError):
            print(f"error: {exc}", file=sys.stderr)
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
