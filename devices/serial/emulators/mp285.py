"""An MP-285 controller on a pseudo-terminal, moving a :class:`Manipulator` (the simulated one).

It answers the commands of the MP-285's serial interface byte for byte: ``c`` (13 bytes), ``s`` (33),
``m`` with its 12 binary bytes (CR when the move has finished, after ``distance / speed`` times
``time_scale``), ``V``, ``a``/``b``, ``n``, ``o``, ``r`` and the interrupt byte 0x03. Any byte
arriving during a move interrupts it, as on the real controller: the move stops where it is and
its CR becomes ``=`` CR. A command it does not know gets ``4`` CR. Faults are injected per
command letter (``m``, ``c``, ``s``...) with :class:`~.pty.Fault`.
"""

from __future__ import annotations

import logging
import struct
import time
from dataclasses import dataclass

from microalign.devices.serial.emulators.pty import Fault, PtyEmulator
from microalign.engine import MicroalignError
from microalign.engine.protocols import Manipulator

__all__ = ["MP285Emulator"]

log = logging.getLogger("microalign.devices.serial.emulators")

CR = b"\r"
STEP_UM = 0.04
_LENGTHS = {b"c": 2, b"s": 2, b"a": 2, b"b": 2, b"n": 2, b"o": 2, b"r": 2, b"m": 14, b"V": 4}
"""Bytes in each command, CR included (the emulator reads fixed lengths, as the controller does)."""


@dataclass
class _Move:
    start: tuple[int, int, int]
    target: tuple[int, int, int]
    t0: float
    t1: float
    fault: Fault | None

    def at(self, now: float) -> tuple[int, int, int]:
        f = 1.0 if self.t1 <= self.t0 else min(1.0, max(0.0, (now - self.t0) / (self.t1 - self.t0)))
        x, y, z = (round(a + (b - a) * f) for a, b in zip(self.start, self.target, strict=True))
        return x, y, z


class MP285Emulator(PtyEmulator):
    """Serve the MP-285 protocol on a pty; ``backend`` is moved when a move completes (or is
    interrupted, to where it had got).

    ``time_scale`` multiplies every move's duration (0: moves finish at once);
    ``interrupt_reply`` is what an interrupted move answers (the manuals give ``=`` CR).
    """

    name = "MP-285 emulator"

    def __init__(
        self,
        backend: Manipulator,
        *,
        faults: list[Fault] | None = None,
        time_scale: float = 0.05,
        interrupt_reply: bytes = b"=\r",
        reset_reply: bytes = b"",
    ) -> None:
        super().__init__(faults)
        self.backend = backend
        self.time_scale = time_scale
        self.interrupt_reply = interrupt_reply
        self.reset_reply = reset_reply
        self.speed_um_per_s = 1000
        self.fine = False
        self.absolute = True
        self.buffer = b""
        self.move: _Move | None = None
        self.interrupts = 0
        """How many moves were interrupted (tests read it)."""

    # ------------------------------------------------------------------ state
    def position_steps(self) -> tuple[int, int, int]:
        """Where the controller is, in microsteps (mid-move: where it has got)."""
        move = self.move  # read once: tests ask from their own thread while the move may end
        if move is not None:
            return move.at(time.monotonic())
        x, y, z = (round(v / STEP_UM) for v in self.backend.position_um())
        return x, y, z

    def _place(self, steps: tuple[int, int, int]) -> bool:
        x, y, z = (s * STEP_UM for s in steps)
        try:
            self.backend.move_to((x, y, z))
        except MicroalignError as exc:  # a real stage stops at its end of travel: the driver reads back
            log.info("%s: the backend refused %s: %s", self.name, steps, exc)
            return False
        return True

    # ------------------------------------------------------------------ protocol
    def feed(self, data: bytes) -> None:
        if self.move is not None:  # any byte during a move interrupts it
            self._interrupt(time.monotonic())
            if data[:1] == b"\x03":
                data = data[1:]
        self.buffer += data
        while self.buffer:
            if self.buffer[:1] == b"\x03":  # interrupt while idle: a lone CR
                self.buffer = self.buffer[1:]
                self.send(CR)
                continue
            letter = self.buffer[:1]
            n = _LENGTHS.get(letter)
            if n is None:  # unknown: wait for its CR, then '4' (bad command)
                end = self.buffer.find(CR)
                if end < 0:
                    return
                self.buffer = self.buffer[end + 1 :]
                self.send(b"4\r")
                continue
            if len(self.buffer) < n:
                return
            command, self.buffer = self.buffer[:n], self.buffer[n:]
            if not command.endswith(CR):
                end = self.buffer.find(CR)  # lost framing: resynchronise on the next CR
                self.buffer = b"" if end < 0 else self.buffer[end + 1 :]
                self.send(b"4\r")
                continue
            self._execute(letter.decode(), command[1:-1])
            if self.move is not None:
                return

    def _execute(self, letter: str, body: bytes) -> None:
        fault = self.take_fault(letter)
        if letter == "c":
            x, y, z = self.position_steps()
            self.reply(letter, struct.pack("<3i", x, y, z) + CR, fault, b"4\r")
        elif letter == "s":
            self.reply(letter, self._status_block(), fault, b"4\r")
        elif letter == "m":
            self._start_move(struct.unpack("<3i", body), fault)
        elif letter == "V":
            (word,) = struct.unpack("<H", body)
            self.speed_um_per_s = max(1, word & 0x7FFF)
            self.fine = bool(word & 0x8000)
            self.reply(letter, CR, fault, b"4\r")
        elif letter in ("a", "b"):
            self.absolute = letter == "a"
            self.reply(letter, CR, fault, b"4\r")
        elif letter in ("n", "o"):
            if letter == "o":
                log.warning("%s: 'o' (set origin) is not emulated: the origin stays", self.name)
            self.reply(letter, CR, fault, b"4\r")
        elif letter == "r":
            self.speed_um_per_s, self.fine, self.absolute = 1000, False, True
            self.reply(letter, self.reset_reply, fault)

    def _status_block(self) -> bytes:
        block = bytearray(32)
        xspeed = self.speed_um_per_s | (0x8000 if self.fine else 0)
        struct.pack_into("<4H", block, 24, 25, 1, xspeed, 0x0200)
        block[0] = 0 if self.absolute else 1
        return bytes(block) + CR

    def _start_move(self, raw: tuple[int, ...], fault: Fault | None) -> None:
        start = self.position_steps()
        x, y, z = (int(v) for v in raw)
        target = (x, y, z) if self.absolute else (start[0] + x, start[1] + y, start[2] + z)
        if fault is not None and fault.kind in ("error", "silent", "short", "garbled", "late", "stale"):
            self.reply("m", CR, fault, b"4\r")  # the move is refused, or its reply altered, unmoved
            return
        distance_um = sum((a - b) ** 2 for a, b in zip(target, start, strict=True)) ** 0.5 * STEP_UM
        now = time.monotonic()
        duration = distance_um / self.speed_um_per_s * self.time_scale
        if fault is not None and fault.kind in ("interrupt", "hangup"):
            duration = max(duration, 0.05)  # long enough to happen "mid-move"
        self.move = _Move(start, target, now, now + duration, fault)

    def _interrupt(self, now: float) -> None:
        move, self.move = self.move, None
        if move is None:
            return
        self.interrupts += 1
        self._place(move.at(now))
        self.send(self.interrupt_reply)

    def tick(self, now: float) -> None:
        move = self.move
        if move is None:
            return
        kind = move.fault.kind if move.fault is not None else ""
        halfway = now >= (move.t0 + move.t1) / 2
        if kind == "hangup" and halfway:
            self._place(move.at(now))
            self.move = None
            self.hang_up()
        elif kind == "interrupt" and halfway:
            self._interrupt(now)
        elif now >= move.t1 and kind != "stall":
            self.move = None
            self._place(move.target)
            self.send(CR)
            if self.buffer:
                self.feed(b"")
