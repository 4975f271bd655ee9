"""The recorder's options of ``microalign run``: whether to write ``run.rrd``, how to store its
images, and which viewers to stream to. Standard library and the facade only: ``microalign
--help`` imports this module to build the parser (rerun is imported when a run starts)."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Literal

from microalign.engine import RunOptions

if TYPE_CHECKING:
    from microalign.engine import RunInfo

__all__ = ["NAME", "RUN_OPTIONS", "RecorderOptions"]

NAME = "recorder"
"""The group's name: ``RunInfo.options["recorder"]``."""

CODECS = ("lossless", "jpeg")


class RecorderOptions:
    """What the recorder does in one run: the ``run`` options, or their defaults for those a run
    started from Python does not give (``options={"recorder": {"rrd": False}}``).
    (A plain class: ``dataclasses`` costs ``microalign --help`` 7 ms.)"""

    __slots__ = ("connect", "image_codec", "rrd", "viewer")

    def __init__(self, given: Mapping[str, Any]) -> None:
        self.rrd: bool = bool(given.get("rrd", True))
        """Write ``run.rrd`` at all (``--no-rrd``: no)."""
        self.viewer: bool = bool(given.get("viewer", False))
        """Also spawn a live viewer."""
        self.connect: str | None = given.get("connect")
        """Also stream to a running viewer at this gRPC URL."""
        self.image_codec: Literal["lossless", "jpeg"] = (
            "jpeg" if given.get("image_codec") == "jpeg" else "lossless"
        )
        """Images lossless (default) or JPEG-compressed to save space."""

    @classmethod
    def of(cls, run: RunInfo) -> RecorderOptions:
        """The options ``run`` was started with."""
        return cls(run.options.get(NAME, {}))


def _arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument("--viewer", action="store_true", help="also stream to a live Rerun viewer it spawns")
    group.add_argument(
        "--connect",
        metavar="URL",
        default=None,
        help="also stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    group.add_argument(
        "--image-codec",
        choices=CODECS,
        default="lossless",
        help="how images are stored in run.rrd (default lossless)",
    )
    group.add_argument(
        "--no-rrd", dest="rrd", action="store_false", help="do not write run.rrd (events and summary only)"
    )


RUN_OPTIONS = RunOptions(name=NAME, title="the Rerun recording (run.rrd)", add_arguments=_arguments)
