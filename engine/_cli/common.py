"""What the command modules share: exit codes, the usage error, the form of a command a plugin
adds, and two helpers. Standard library only (``microalign --help`` imports it).

The commands import these from here, never from :mod:`microalign.engine._cli.main`: run as
``python -m microalign.engine._cli.main`` that module would be ``__main__``, and a second import of it
would make a second ``UsageError`` class that ``main`` does not catch.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "EXIT_ABORTED",
    "EXIT_FAILED",
    "EXIT_OK",
    "EXIT_USAGE",
    "Command",
    "RunOptions",
    "UsageError",
    "entry_points",
    "logs_dir",
    "plugins_for",
]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_ABORTED = 0, 1, 2, 130


class UsageError(Exception):
    """The command line is wrong: the message says how."""


class Command:
    """A ``microalign`` sub-command, added by a plugin (or by microalign's own plugins).

    A distribution declares it in the ``microalign.commands`` entry-point group, as
    ``NAME = "module:ATTRIBUTE"`` naming a :class:`Command`. ``microalign --help`` imports that
    module to build the parser, so it must import only the standard library and the engine's
    facade at its top; ``run`` imports the rest (numpy, OpenCV, rerun) when the command runs.

    ``help`` is the line in ``microalign --help``; ``run(args)`` is the command itself and
    returns the exit status (a :class:`UsageError` exits 2 and a ``MicroalignError`` 1, each
    with its message; the global options are in ``args`` too: ``args.plugin`` lists the ``-p``
    modules); ``description`` is the command's own ``--help`` text (default: ``help``).
    (A plain class, not a dataclass: ``dataclasses`` costs ``--help`` 7 ms.)
    """

    __slots__ = ("add_arguments", "description", "help", "name", "run")

    def __init__(
        self,
        *,
        name: str,
        help: str,
        add_arguments: Callable[[argparse.ArgumentParser], None],
        run: Callable[[argparse.Namespace], int],
        description: str | None = None,
    ) -> None:
        self.name = name
        self.help = help
        self.add_arguments = add_arguments
        self.run = run
        self.description = description or help

    def __repr__(self) -> str:
        return f"Command({self.name!r})"


class RunOptions:
    """Options a plugin adds to ``microalign run``, for its own observers.

    A distribution declares them in the ``microalign.run_options`` entry-point group, as
    ``NAME = "module:ATTRIBUTE"`` naming a :class:`RunOptions`; the module is imported to build
    the parser, so, as for a :class:`Command`, it imports only the standard library and the
    facade at its top. ``add_arguments(group)`` adds the options to a group of ``run --help``
    titled ``title``. The run carries what they parsed to as ``RunInfo.options[name]``: a dict
    from each option's ``dest`` to its value (JSON values, so that a record can hold them). A run
    started from Python has only the groups its caller gives, so a plugin reads its options with
    its own defaults for the missing ones.
    (A plain class, as :class:`Command`.)
    """

    __slots__ = ("add_arguments", "name", "title")

    def __init__(
        self, *, name: str, title: str, add_arguments: Callable[[argparse._ArgumentGroup], None]
    ) -> None:
        self.name = name
        self.title = title
        self.add_arguments = add_arguments

    def __repr__(self) -> str:
        return f"RunOptions({self.name!r})"


def entry_points(group: str) -> list[tuple[str, str, str]]:
    """``(name, value, distribution folder)`` of every entry point in ``group`` of the
    distributions on ``sys.path``, the first distribution of a name winning, as
    :func:`importlib.metadata.entry_points` finds them. Read from the ``entry_points.txt`` files
    directly: ``importlib.metadata`` costs ``microalign --help`` 30 ms, a third of its time."""
    import sys

    seen: set[str] = set()
    found: list[tuple[str, str, str]] = []
    for entry in sys.path:
        try:
            names = os.listdir(entry or ".")
        except OSError:  # a zip file, a folder gone: nothing installed there for us
            continue
        for folder in sorted(names):
            if not folder.endswith((".dist-info", ".egg-info")):
                continue
            dist = folder.rpartition(".")[0].split("-")[0].lower().replace("_", "-").replace(".", "-")
            if dist in seen:
                continue
            seen.add(dist)
            try:
                with open(os.path.join(entry or ".", folder, "entry_points.txt"), encoding="utf-8") as f:
                    text = f.read()
            except OSError:
                continue
            section = None
            for line in text.splitlines():
                line = line.strip()
                if line.startswith("[") and line.endswith("]"):
                    section = line[1:-1].strip()
                elif section == group and "=" in line and not line.startswith(("#", ";")):
                    name, _, value = line.partition("=")
                    found.append((name.strip(), value.strip(), folder))
    return found


def plugins_for(extra: list[str]) -> Any:
    """The plugins: built-in, entry points, ``-p MODULE`` and ``$MICROALIGN_PLUGINS``."""
    from microalign.engine._core.manager import load_plugins

    return load_plugins(extra)


def logs_dir(args: argparse.Namespace) -> Path:
    """Where run records are: ``--logs``, else ``$MICROALIGN_LOGS``, else ``./logs``."""
    return Path(args.logs or os.environ.get("MICROALIGN_LOGS", "logs"))
