"""A byte-protocol server on a pseudo-terminal, with fault injection.

:class:`PtyEmulator` opens a pty pair, puts the slave side in raw mode and serves the master side
from a thread. ``path`` is the slave's device file: a driver opens it exactly as it would open
``/dev/ttyUSB0``. The emulator keeps its own slave descriptor open, so a driver closing and
reopening the port does not hang the pty up. Subclasses implement :meth:`PtyEmulator.feed` (bytes
arrived) and may implement :meth:`PtyEmulator.tick` (called every few milliseconds, for moves
that take time).
"""

from __future__ import annotations

import fcntl
import logging
import os
import select
import struct
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["FAULT_KINDS", "Fault", "PtyEmulator", "parse_fault"]

log = logging.getLogger("microalign.devices.serial.emulators")

FAULT_KINDS: dict[str, str] = {
    "silent": "never answer the command",
    "short": "send only the first half of the reply",
    "garbled": "replace the reply by junk bytes of the same length",
    "stale": "answer, then send a stray copy of the reply that waits in the driver's buffer",
    "late": "send a stray byte just before the reply (after the driver flushed its input)",
    "error": "answer with the protocol's error reply (MP-285: '4' CR; Zaber: RJ)",
    "interrupt": "end a move early as if interrupted (MP-285: '=' CR; Zaber: flag NI)",
    "stall": "end a move early with a fault (Zaber: flag FS; MP-285: no reply)",
    "hangup": "close the port in the middle of the command",
}


@dataclass
class Fault:
    """One injected fault: ``kind`` (see :data:`FAULT_KINDS`) on the next ``times`` commands
    named ``on`` (the protocol's command name, e.g. ``m`` or ``move``; None: any command)."""

    kind: str
    on: str | None = None
    times: int = 1

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {self.kind!r}; known: {', '.join(FAULT_KINDS)}")
        if self.times < 1:
            raise ValueError(f"fault {self.kind!r}: times must be >= 1, not {self.times}")


def parse_fault(text: str) -> Fault:
    """``KIND``, ``KIND@COMMAND`` or ``KIND@COMMAND*TIMES`` (the form ``--fault`` takes)."""
    kind, _, rest = text.partition("@")
    on, _, times = rest.partition("*")
    try:
        n = int(times) if times else 1
    except ValueError:
        raise ValueError(f"fault {text!r}: the count after '*' must be a whole number") from None
    return Fault(kind.strip(), on.strip() or None, n)


class PtyEmulator:
    """Serve a wire protocol on a pseudo-terminal from a background thread."""

    name = "emulator"
    tick_s = 0.002

    def __init__(self, faults: list[Fault] | None = None) -> None:
        self.faults: list[Fault] = list(faults or [])
        self.received: list[bytes] = []
        """Every chunk of bytes that arrived, in order (tests read it)."""
        self._master = -1
        self._slave = -1
        self.path = ""
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._lock = threading.RLock()
        self.hung_up = threading.Event()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> PtyEmulator:
        """Open the pty and start serving; returns ``self`` (``path`` is set)."""
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self._running.set()
        self._thread = threading.Thread(target=self._serve, name=f"{self.name} on {self.path}", daemon=True)
        self._thread.start()
        log.info("%s serving on %s", self.name, self.path)
        return self

    def close(self) -> None:
        """Stop serving and close both sides of the pty."""
        self._running.clear()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2)
        self._thread = None
        self._close_fds()

    def __enter__(self) -> PtyEmulator:
        return self.start() if not self.path else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def hang_up(self) -> None:
        """Close the port now, as a controller unplugged mid-command: the driver's next read
        fails. Called from the serving thread by a ``hangup`` fault."""
        self._running.clear()
        self._close_fds()
        self.hung_up.set()

    def _close_fds(self) -> None:
        with self._lock:
            for fd in (self._master, self._slave):
                if fd >= 0:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
            self._master = self._slave = -1

    # ------------------------------------------------------------------ serving
    def _serve(self) -> None:
        while self._running.is_set():
            fd = self._master
            if fd < 0:
                break
            try:
                ready, _, _ = select.select([fd], [], [], self.tick_s)
                data = os.read(fd, 4096) if ready else b""
            except OSError:
                break
            with self._lock:
                if data:
                    self.received.append(data)
                    log.debug("%s <- %r", self.name, data)
                    self.feed(data)
                if self._running.is_set():
                    self.tick(time.monotonic())

    def send(self, data: bytes) -> None:
        """Write ``data`` to the driver."""
        if not data or self._master < 0:
            return
        log.debug("%s -> %r", self.name, data)
        try:
            os.write(self._master, data)
        except OSError:  # the pty went away under us
            pass

    def unread(self) -> int:
        """How many bytes sent to the driver wait unread on its side of the pty: the
        emulator's own slave descriptor shares the driver's input queue (tests wait on this
        rather than sleeping)."""
        with self._lock:
            if self._slave < 0:
                return 0
            (n,) = struct.unpack("i", fcntl.ioctl(self._slave, termios.FIONREAD, b"\0" * 4))
            return int(n)

    def take_fault(self, command: str, applies: Callable[[Fault], bool] | None = None) -> Fault | None:
        """The first pending fault for ``command`` (and for which ``applies`` holds, if given),
        counted down; None if there is none."""
        for fault in self.faults:
            if applies is not None and not applies(fault):
                continue
            if fault.on is None or fault.on == command:
                fault.times -= 1
                if fault.times <= 0:
                    self.faults.remove(fault)
                log.info("%s: injecting fault %r on %r", self.name, fault.kind, command)
                return fault
        return None

    def reply(self, command: str, data: bytes, fault: Fault | None, error: bytes = b"") -> None:
        """Send ``data`` as the reply to ``command``, altered by ``fault`` if one applies."""
        kind = fault.kind if fault is not None else ""
        if kind in ("silent", "stall"):
            return
        if kind == "hangup":
            self.hang_up()
            return
        if kind == "short":
            data = data[: max(1, len(data) // 2)]
        elif kind == "garbled":
            data = bytes((0xA5 ^ i) & 0xFF or 0x7E for i in range(len(data)))
        elif kind == "error" and error:
            data = error
        elif kind == "late":
            data = b"\xff" + data
        self.send(data)
        if kind == "stale":
            self.send(data)

    # ------------------------------------------------------------------ protocol
    def feed(self, data: bytes) -> None:
        """Bytes arrived from the driver (called under the emulator's lock)."""
        raise NotImplementedError

    def tick(self, now: float) -> None:
        """Called every ``tick_s`` seconds: finish moves whose time has come."""
