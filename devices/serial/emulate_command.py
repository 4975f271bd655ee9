"""``microalign emulate mp285 zaber``: serve device protocols on pseudo-terminals, standalone.

Standard library and the engine's facade only at the top: ``microalign --help`` imports this
module to build its parser. The emulators themselves are registered by
:mod:`microalign.devices.serial.emulate` (``microalign_register_emulators``), a third party's
beside them.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from typing import Any

from microalign.engine import EXIT_OK, EXIT_USAGE, Command

__all__ = ["COMMAND"]


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("protocols", nargs="+", metavar="NAME", help="what to emulate (mp285, zaber, ...)")
    parser.add_argument("--seed", type=int, default=1, help="the simulated bench's seed (default 1)")
    parser.add_argument(
        "--fault", action="append", default=[], metavar="NAME:FAULT", help="inject a fault (repeatable)"
    )
    parser.add_argument(
        "--not-homed", action="store_true", help="Zaber axes start without a reference (flag WR) until homed"
    )
    parser.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="multiply the time emulated moves take (default 1; 0: moves end at once)",
    )
    parser.add_argument("--json", action="store_true", help="print the ports as one JSON object")


def _emulate(args: argparse.Namespace) -> int:
    from microalign.devices.serial.emulate import EmulatorOptions
    from microalign.engine import MicroalignError, load_plugins

    plugins = load_plugins(args.plugin)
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
            import json  # here: `microalign --help` imports this module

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


COMMAND = Command(
    name="emulate",
    help="serve device protocols on pseudo-terminals (MP-285, Zaber) and print the ports",
    description="Serve each named protocol on a pseudo-terminal backed by one simulated bench and "
    "print its port; a driver opens the port as it would open /dev/ttyUSB0. Runs until Ctrl-C or "
    "SIGTERM. Faults are KIND[@COMMAND][*TIMES] for one emulator: NAME:KIND..., e.g. mp285:silent@m.",
    add_arguments=_arguments,
    run=_emulate,
)
