"""The one module that imports pyserial: a serial link with bounded reads and every byte logged.

:class:`SerialLink` is what every driver talks through. It opens the port with
``exclusive=True`` (a second program, or a second driver in this one, gets "in use"), holds a
lock so one command is in flight at a time, flushes stale input before each command, bounds
every read by a deadline, and turns every failure into a :class:`TransportError` that names the
device, the command and the bytes that came back. Several devices on one port (a Zaber daisy
chain) share one link through :func:`shared_link`.
"""

from __future__ import annotations

import logging
import os
import termios
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import serial

from microalign.engine import TransportError

__all__ = ["ReplyTimeout", "SerialLink", "incomplete", "release_link", "shared_link"]

log = logging.getLogger("microalign.devices.serial")


_PORT_ERRORS = (OSError, serial.SerialException, termios.error)
"""What a port that went away raises: pyserial lets termios' own error through in places."""


class ReplyTimeout(TransportError):
    """The deadline of a read passed; ``reply`` holds what had arrived (None: nothing)."""


def incomplete(wait_s: float, got: str) -> str:
    """The reason given when a reply began but stopped short of its end: the bytes that came
    were not wrong, so it is reported as the timeout it is, with how far the reply had come."""
    return f"no complete reply within {wait_s:g} s: got {got} (controller slow or disconnected?)"


class SerialLink:
    """One serial port, opened exclusively, read with deadlines, logged byte for byte.

    ``device`` is the name errors and logs give (the recipe's device name, or several joined
    when a chain shares the port).
    """

    def __init__(
        self,
        device: str,
        port: str,
        *,
        baudrate: int,
        timeout_s: float,
        rtscts: bool = False,
    ) -> None:
        self.device = device
        self.port = port
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.rtscts = rtscts
        self.lock = threading.RLock()
        self._serial: serial.Serial | None = None

    # ------------------------------------------------------------------ lifecycle
    @property
    def is_open(self) -> bool:
        """Whether the port is open."""
        return self._serial is not None

    def open(self) -> None:
        """Open the port exclusively; :class:`TransportError` says why it cannot be."""
        if self._serial is not None:
            return
        if not os.path.exists(self.port):
            raise TransportError(self.device, f"open {self.port}", None, "no such serial port")
        try:
            self._serial = serial.Serial(
                self.port,
                baudrate=self.baudrate,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                rtscts=self.rtscts,
                timeout=self.timeout_s,
                write_timeout=self.timeout_s,
                exclusive=True,
            )
        except serial.SerialException as exc:
            text = str(exc)
            if "exclusively lock" in text or "Resource temporarily unavailable" in text:
                reason = "the port is in use by another program (or another device of this run)"
            elif "Permission denied" in text:
                reason = "permission denied (is the user in the 'dialout' group?)"
            else:
                reason = text
            raise TransportError(self.device, f"open {self.port}", None, reason) from None
        log.debug("%s: opened %s at %d baud", self.device, self.port, self.baudrate)

    def close(self) -> None:
        """Close the port; never raises."""
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except _PORT_ERRORS as exc:  # closing must not fail a stop
                log.debug("%s: closing %s: %s", self.device, self.port, exc)

    def _port(self, command: str) -> serial.Serial:
        if self._serial is None:
            raise TransportError(self.device, command, None, "the port is not open")
        return self._serial

    def _closed(self, command: str, got: bytes, exc: BaseException) -> TransportError:
        self.close()
        return TransportError(
            self.device, command, got or None, f"the port closed ({exc}); is the device still connected?"
        )

    # ------------------------------------------------------------------ bytes
    def discard_input(self, command: str) -> bytes:
        """Throw away whatever waits in the input buffer (stale replies, line noise) and return
        it; logged at warning level because it means an earlier exchange went wrong."""
        port = self._port(command)
        try:
            stale = b""
            while waiting := port.in_waiting:
                stale += port.read(waiting)
        except _PORT_ERRORS as exc:
            raise self._closed(command, b"", exc) from None
        if stale:
            log.warning("%s: %s: discarded %d stale byte(s) %r", self.device, command, len(stale), stale)
        return stale

    def write(self, data: bytes, command: str) -> None:
        """Send ``data`` and wait until it has left."""
        port = self._port(command)
        log.debug("%s: %s -> %r", self.device, command, data)
        try:
            port.write(data)
            port.flush()
        except serial.SerialTimeoutException:
            raise TransportError(self.device, command, None, "the write timed out") from None
        except _PORT_ERRORS as exc:
            raise self._closed(command, b"", exc) from None

    def read_exact(self, n: int, command: str, timeout_s: float | None = None) -> bytes:
        """Exactly ``n`` bytes (never more: what follows stays for the next read), or
        :class:`ReplyTimeout` when the deadline passes first."""
        return self._read(
            command, timeout_s, lambda buf: n - len(buf), lambda buf: f"{len(buf)} of {n} bytes"
        )

    def read_until(
        self, terminator: bytes, command: str, timeout_s: float | None = None, max_bytes: int = 4096
    ) -> bytes:
        """Bytes up to and including ``terminator`` (read one at a time, so that nothing after
        it is consumed); at most ``max_bytes``."""

        def wanted(buf: bytes) -> int:
            if buf.endswith(terminator):
                return 0
            if len(buf) >= max_bytes:
                raise TransportError(
                    self.device, command, buf, f"no {terminator!r} within {max_bytes} bytes (garbled reply?)"
                )
            return 1

        return self._read(command, timeout_s, wanted, lambda buf: f"{len(buf)} byte(s) and no {terminator!r}")

    def _read(
        self,
        command: str,
        timeout_s: float | None,
        wanted: Callable[[bytes], int],
        got: Callable[[bytes], str],
    ) -> bytes:
        """Read while ``wanted(buf)`` asks for more bytes (how many, at most), until a deadline;
        ``got(buf)`` says how far a reply that stopped short had come."""
        port = self._port(command)
        wait = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + wait
        buf = b""
        while (n := wanted(buf)) > 0:
            left = deadline - time.monotonic()
            if left <= 0:
                log.debug("%s: %s <- %r (timed out)", self.device, command, buf)
                reason = f"no reply within {wait:g} s" if not buf else incomplete(wait, got(buf))
                raise ReplyTimeout(self.device, command, buf or None, reason)
            try:
                port.timeout = min(left, 0.25)  # pyserial reconfigures the port: it fails on a hang-up too
                buf += port.read(n)
            except _PORT_ERRORS as exc:
                raise self._closed(command, buf, exc) from None
        log.debug("%s: %s <- %r", self.device, command, buf)
        return buf

    def read_for(self, seconds: float, command: str) -> bytes:
        """Everything that arrives within ``seconds`` (for draining after a reset)."""
        port = self._port(command)
        deadline = time.monotonic() + seconds
        buf = b""
        try:
            while (left := deadline - time.monotonic()) > 0:
                port.timeout = left
                buf += port.read(max(1, port.in_waiting))
        except _PORT_ERRORS as exc:
            raise self._closed(command, buf, exc) from None
        log.debug("%s: %s <- %r (drained)", self.device, command, buf)
        return buf


# ---------------------------------------------------------------------- shared ports
@dataclass
class _Shared:
    link: SerialLink
    users: set[str] = field(default_factory=set)


_SHARED: dict[str, _Shared] = {}
_SHARED_LOCK = threading.Lock()


def shared_link(user: str, port: str, make: Callable[[], SerialLink]) -> SerialLink:
    """The link on ``port`` shared by every device of this process on it (a daisy chain),
    made and opened by ``make`` for the first; release each user with :func:`release_link`."""
    key = os.path.realpath(port)
    with _SHARED_LOCK:
        entry = _SHARED.get(key)
        if entry is None or not entry.link.is_open:
            link = make()
            link.open()
            entry = _SHARED[key] = _Shared(link)
        entry.users.add(user)
        return entry.link


def release_link(user: str, link: SerialLink) -> None:
    """Drop ``user`` from a shared link; the last user closes the port. Never raises."""
    key = os.path.realpath(link.port)
    with _SHARED_LOCK:
        entry = _SHARED.get(key)
        if entry is None or entry.link is not link:
            link.close()
            return
        entry.users.discard(user)
        if not entry.users:
            del _SHARED[key]
            link.close()
