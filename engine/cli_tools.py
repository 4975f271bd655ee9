"""``microalign plugins``, ``schema``, ``emulate``, ``new`` and ``analyze``."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from microalign.engine.cli_common import (
    EXIT_OK,
    EXIT_USAGE,
    plugins_for,
)


def cmd_plugins(args: argparse.Namespace) -> int:
    import shutil

    from microalign.engine.reference import describe_plugins, format_plugins, markdown_reference

    plugins = plugins_for(args.plugin)  # a disabled or hookless plugin has been warned of on stderr
    if args.markdown:
        print(markdown_reference(plugins.registry), end="")
        return EXIT_OK
    info = describe_plugins(plugins.registry, plugins.disabled, plugins.hookless)
    if args.json:
        print(json.dumps(info, indent=2))
    else:  # wrapped to a terminal's width; piped, each description whole on its line
        width = shutil.get_terminal_size().columns - 1 if sys.stdout.isatty() else None
        print(format_plugins(info, width=width))
    return EXIT_OK


def cmd_schema(args: argparse.Namespace) -> int:
    from microalign.engine.reference import recipe_schema

    print(json.dumps(recipe_schema(plugins_for(args.plugin).registry), indent=2))
    return EXIT_OK


def cmd_emulate(args: argparse.Namespace) -> int:
    from microalign.engine.context import EmulatorOptions
    from microalign.engine.errors import MicroalignError

    plugins = plugins_for(args.plugin)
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


def _hung_up(served: Any) -> bool:
    """Whether an emulator has closed its port (a ``hangup`` fault): then there is no more to serve."""
    event = getattr(served, "hung_up", None)
    return bool(event is not None and event.is_set())


def cmd_new(args: argparse.Namespace) -> int:
    import re

    from microalign.engine.cli_common import UsageError
    from microalign.engine.errors import MicroalignError
    from microalign.engine.templates import recipe_template

    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_.-]*", args.name):
        raise UsageError(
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
    from microalign.engine.shipped import NotShipped, is_name, shipped_calibration

    try:
        calibration = shipped_calibration(args.calibration) if is_name(args.calibration) else None
    except NotShipped as exc:
        raise MicroalignError(f"--calibration: {exc}") from None
    if calibration is None:
        calibration = Path(args.calibration).resolve()
        if not calibration.is_file():
            raise MicroalignError(f"--calibration: calibration file {args.calibration} not found")
    outputs, log = run_alone(plugins_for(args.plugin).registry, ANALYZE_STEP, params, calibration)
    if args.json:
        print(json.dumps(outputs))
        return EXIT_OK
    for line in log:
        print(line, file=sys.stderr)
    width = max(len(k) for k in outputs)
    for key, value in outputs.items():
        print(f"{key:{width}}  {value:.4f}" if isinstance(value, float) else f"{key:{width}}  {value}")
    return EXIT_OK
