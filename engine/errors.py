"""The one error hierarchy of microalign.

Every error a user can see derives from :class:`MicroalignError`; the CLI prints its message and
never a traceback. Recipe errors carry a source location and live in
:mod:`microalign.engine.diagnostics`.
"""

from __future__ import annotations

import errno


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
