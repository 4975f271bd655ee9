"""``microalign analyze``: the error budget of a pose measurement, the ``error_budget`` step run on
its own (no recipe, no devices, no run record).

Standard library and the engine's facade only at the top: ``microalign --help`` imports this
module to build its parser.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from microalign.engine import EXIT_OK, Command

__all__ = ["COMMAND", "STEP"]

STEP = "error_budget"
"""The step type the command runs (:mod:`microalign.plugins.steps.budget`)."""


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--calibration",
        default="paper",
        metavar="NAME|FILE",
        help="a shipped calibration by name, or a calibration file (default: %(default)s, the paper's)",
    )
    parser.add_argument(
        "--vector",
        action="append",
        default=[],
        metavar="CAM=DU,DV",
        help="a camera's image vector in px, by its name in the calibration file (give two)",
    )
    parser.add_argument(
        "--e-px", type=float, default=4.0, help="error per component for the worst case (default 4)"
    )
    parser.add_argument(
        "--sigma-px", type=float, default=0.1, help="point sigma for the Monte-Carlo (default 0.1)"
    )
    parser.add_argument(
        "--axis-sigma-deg", type=float, default=None, help="camera axis sigma (default: the file's)"
    )
    parser.add_argument(
        "--scale-sigma-pct", type=float, default=None, help="scale sigma (default: the file's)"
    )
    parser.add_argument("--samples", type=int, default=4000, help="Monte-Carlo samples (default 4000)")
    parser.add_argument(
        "--as-written",
        action="store_true",
        help="use the file's rotations as written, not their nearest rotations (as the paper's figures were)",
    )
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")


def _analyze(args: argparse.Namespace) -> int:
    from microalign.engine import MicroalignError, find_calibration, load_plugins, run_alone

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
    try:
        calibration: Path = find_calibration(args.calibration)
    except MicroalignError as exc:
        raise MicroalignError(f"--calibration: {exc}") from None
    outputs, log = run_alone(load_plugins(args.plugin).registry, STEP, params, calibration)
    if args.json:
        import json  # here: `microalign --help` imports this module

        print(json.dumps(outputs))
        return EXIT_OK
    for line in log:
        print(line, file=sys.stderr)
    width = max(len(k) for k in outputs)
    for key, value in outputs.items():
        print(f"{key:{width}}  {value:.4f}" if isinstance(value, float) else f"{key:{width}}  {value}")
    return EXIT_OK


COMMAND = Command(
    name="analyze",
    help="error budget of a pose measurement: worst case of +-e px and Monte-Carlo",
    description="The error of a direction measured from two cameras' image vectors: with +e px on "
    "all four components, the worst case over their 16 sign combinations, and a Monte-Carlo estimate "
    "for points of sigma px with the calibration's own uncertainty. Without --vector, the paper's "
    "tube example: (16, -623) px in L and (-12, -660) px in R.",
    add_arguments=_arguments,
    run=_analyze,
)
