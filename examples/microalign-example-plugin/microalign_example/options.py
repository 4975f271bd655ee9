"""``microalign run --sharpness-csv``: an option of the plugin's own for ``run``.

Found through the ``microalign.run_options`` entry point of this package. ``microalign --help``
imports this module to build the parser, so, as ``command.py``, it imports only the standard
library and the engine's facade. The run carries the parsed value as
``run.options["example"]["sharpness_csv"]``, for the plugin's observer (``plugin.py``).
"""

from __future__ import annotations

import argparse

from microalign.engine import RunOptions

__all__ = ["NAME", "RUN_OPTIONS"]

NAME = "example"


def _arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument(
        "--sharpness-csv",
        action="store_true",
        help="also write every example.sharpness result to sharpness.csv in the run's folder",
    )


RUN_OPTIONS = RunOptions(name=NAME, title="the example plugin", add_arguments=_arguments)
