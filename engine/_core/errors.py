"""The one error hierarchy of microalign.

Every error a user can see derives from :class:`MicroalignError`; the CLI prints its message and
never a traceback. Errors in user input (recipes, calibration files) carry a source location:
a :class:`RecipeError` holds every :class:`Problem` found, each ``FILE:LINE:COL: message``, and
:class:`Diagnostics` gathers them while a file is checked.
"""

from __future__ import annotations

import errno
from collections.abc import Iterable
from dataclasses import dataclass


class MicroalignError(Exception):
    """Root of every error microalign raises on purpose."""


class PluginError(MicroalignError):
    """A plugin is malformed: a misspelled hook, a duplicate type name, a bad registration."""


class DeviceError(MicroalignError):
    """A device failed: names the device, the command and what came back."""

    def __init__(self, device: str, command: str, reply: str | bytes | None, reason: str) -> None:
        self.device = device
        self.command = command
        self.reply = reply
        self.reason = reason
        got = "" if reply is None else f" (got {reply!r})"
        super().__init__(f"device {device!r}: {command}: {reason}{got}")


class TransportError(DeviceError):
    """The link to a device failed: port missing or busy, timeout, short or garbled reply."""


class DeviceFault(DeviceError):
    """The device answered and refused: an error reply, a limit, a rejected command."""


class LimitError(DeviceFault):
    """A commanded move lies outside a device's limits; nothing was moved."""


class MeasurementError(MicroalignError):
    """The data cannot give a trustworthy result: degenerate, too few points, out of tolerance."""


class FitError(MeasurementError):
    """A geometric fit failed: too few points, degenerate configuration, no convergence."""


class StepTimeout(MicroalignError):
    """A step ran longer than its ``timeout_s``."""


class RunAborted(MicroalignError):
    """The run was aborted by the operator (SIGINT) or a controller."""


class RecordUnwritable(MicroalignError):
    """The run record (or a file a plugin keeps in it) cannot be written: a full disk, a quota, a
    read-only or vanished file system. The run stops; its devices are stopped all the same."""


NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
"""Write errors that say the disk (or the user's quota) is full."""


def write_failure(exc: OSError) -> str:
    """What a failed write says to a user: the file, the system's reason, and a hint when full."""
    where = f" {exc.filename}" if exc.filename else ""
    reason = exc.strerror or str(exc)
    hint = " (the disk is full: free some space)" if exc.errno in NO_SPACE_ERRNOS else ""
    return f"cannot write{where}: {reason}{hint}"


# Located errors in user input, all reported at once as ``FILE:LINE:COL: message``.


@dataclass(frozen=True, order=True)
class Problem:
    """One located problem; ``line`` and ``col`` count from 1."""

    file: str
    line: int
    col: int
    message: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.col}: {self.message}"


class RecipeError(MicroalignError):
    """One or more problems in a recipe, calibration file or other user input.

    ``RecipeError(path, line, col, message)`` makes one; :meth:`many` gathers several.
    ``str()`` gives one ``FILE:LINE:COL: message`` line per problem, in file order.
    """

    def __init__(self, path: str, line: int, col: int, message: str) -> None:
        self.problems: tuple[Problem, ...] = (Problem(str(path), line, col, message),)
        super().__init__(str(self.problems[0]))

    @classmethod
    def many(cls, problems: Iterable[Problem]) -> RecipeError:
        ordered = tuple(sorted(set(problems)))
        if not ordered:
            raise ValueError("RecipeError.many needs at least one problem")
        err = cls(ordered[0].file, ordered[0].line, ordered[0].col, ordered[0].message)
        err.problems = ordered
        err.args = ("\n".join(str(p) for p in ordered),)
        return err

    def __str__(self) -> str:
        return "\n".join(str(p) for p in self.problems)


class Diagnostics:
    """Collects problems while a file is checked, then raises them together."""

    def __init__(self) -> None:
        self.problems: list[Problem] = []

    def add(self, file: str, line: int, col: int, message: str) -> None:
        self.problems.append(Problem(file, line, col, message))

    def extend(self, err: RecipeError) -> None:
        self.problems.extend(err.problems)

    def __bool__(self) -> bool:
        return bool(self.problems)

    def raise_if_any(self) -> None:
        if self.problems:
            raise RecipeError.many(self.problems)
