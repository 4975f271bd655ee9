"""What the command modules share: exit codes, the usage error and two helpers. Standard
library only (``microalign --help`` imports it).

The commands import these from here, never from :mod:`microalign.engine.cli`: run as
``python -m microalign.engine.cli`` that module is ``__main__``, and a second import of it
would make a second ``UsageError`` class that ``main`` does not catch.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

__all__ = ["EXIT_ABORTED", "EXIT_FAILED", "EXIT_OK", "EXIT_USAGE", "UsageError", "logs_dir", "plugins_for"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_ABORTED = 0, 1, 2, 130


class UsageError(Exception):
    """The command line is wrong: the message says how."""


def plugins_for(extra: list[str]) -> Any:
    """The plugins: built-in, entry points, ``-p MODULE`` and ``$MICROALIGN_PLUGINS``."""
    from microalign.engine.plugins import load_plugins

    return load_plugins(extra)


def logs_dir(args: argparse.Namespace) -> Path:
    """Where run records are: ``--logs``, else ``$MICROALIGN_LOGS``, else ``./logs``."""
    return Path(args.logs or os.environ.get("MICROALIGN_LOGS", "logs"))
