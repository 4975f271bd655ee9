"""``microalign ring-light PERCENT``: what a ring light really gives for a requested intensity.

A command of the plugin's own, found through the ``microalign.commands`` entry point of this
package. ``microalign --help`` imports this module to list the command, so its top imports only
the standard library and the engine's facade; the device is imported when the command runs.
"""

from __future__ import annotations

import argparse

from microalign.engine import EXIT_OK, Command, UsageError

__all__ = ["COMMAND"]


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("percent", type=float, help="the intensity asked for, percent of full power")
    parser.add_argument("--levels", type=int, default=256, help="the light's DAC steps (default 256)")


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from microalign.engine import DeviceContext, RealClock

    from microalign_example.light import LightParams, RingLight

    if not 2 <= args.levels <= 65536:
        raise UsageError(f"--levels {args.levels}: a DAC has 2 to 65536 steps")
    light = RingLight(LightParams(levels=args.levels), DeviceContext("ring", {}, RealClock(), Path()))
    light.open()
    try:
        light.set_intensity_pct(args.percent)  # a LimitError is printed as "error: ..." (exit 1)
        print(f"{args.percent:g} % asked, {light.intensity_pct():.3f} % given ({args.levels} steps)")
    finally:
        light.stop()
        light.close()
    return EXIT_OK


COMMAND = Command(
    name="ring-light", help="the intensity a ring light gives", add_arguments=_arguments, run=_run
)
