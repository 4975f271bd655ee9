"""The Sutter MP-285 manipulator (``sutter.mp285``): wire encoding, reply parsing, the driver.

The wire facts are those of Sutter's MP-285 manual: 9600 baud 8N1, binary little-endian, every
command ends in CR, positions in microsteps of 0.04 um. The pure functions here (``encode_*``,
``parse_*``, :func:`reply_error`) know nothing of ports; :class:`MP285` sends them through a
:class:`~microalign.devices.serial.transport.SerialLink`, one command at a time, input flushed
before each, every wait bounded, and a move's end read back::

    devices:
      manipulator:
        use: sutter.mp285
        with: {port: /dev/ttyUSB0, speed_um_per_s: 500}
        fake: {use: sim.manipulator}
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from microalign.devices.serial.transport import ReplyTimeout, SerialLink, incomplete
from microalign.engine import (
    DeviceContext,
    DeviceError,
    DeviceFault,
    EmulationContext,
    LimitError,
    TransportError,
    device,
)
from microalign.engine.hookspecs import hookimpl
from microalign.engine.protocols import Manipulator

__all__ = [
    "MP285",
    "STEP_UM",
    "MP285Params",
    "Status",
    "encode_move",
    "encode_velocity",
    "parse_position",
    "parse_status",
    "reply_error",
    "steps_to_um",
    "um_to_steps",
]

log = logging.getLogger("microalign.devices.serial.mp285")

STEP_UM = 0.04
"""One microstep, in micrometres, in both resolution modes."""
CR = b"\r"
INTERRUPT = b"\x03"
BAUD = 9600
POSITION_REPLY = 13
STATUS_REPLY = 33

ERRORS: dict[str, str] = {
    "0": "serial over-run",
    "1": "frame error",
    "2": "buffer over-run",
    "4": "bad command",
    "8": "move interrupted",
    "=": "move interrupted",
    "*": "move interrupted",
}
"""The one-character error replies the manuals and drivers document."""
INTERRUPTED = (b"8\r", b"=\r", b"*\r")
"""What an interrupted move answers in place of its CR (the manuals give '=', others '8', '*')."""

Vec3 = tuple[float, float, float]
Range = tuple[float, float]
Steps = tuple[int, int, int]


# ---------------------------------------------------------------------- the wire
def um_to_steps(position_um: Vec3) -> Steps:
    """Micrometres to the controller's microsteps (rounded to the nearest)."""
    x, y, z = (round(v / STEP_UM) for v in position_um)
    return x, y, z


def steps_to_um(steps: Steps) -> Vec3:
    """Microsteps to micrometres."""
    x, y, z = (s * STEP_UM for s in steps)
    return x, y, z


def encode_move(steps: Steps) -> bytes:
    """``m`` + three little-endian int32 microstep counts + CR (14 bytes)."""
    return b"m" + struct.pack("<3i", *steps) + CR


def encode_velocity(speed_um_per_s: int, fine: bool) -> bytes:
    """``V`` + uint16 LE (bits 0-14 the speed in um/s, bit 15 set for fine resolution) + CR."""
    if not 0 < speed_um_per_s < 0x8000:
        raise ValueError(f"speed {speed_um_per_s} um/s is outside 1..32767")
    return b"V" + struct.pack("<H", speed_um_per_s | (0x8000 if fine else 0)) + CR


def reply_error(reply: bytes) -> str | None:
    """The meaning of an error reply (one character 0x30-0x3F, or '*', then CR), else None."""
    if len(reply) == 2 and reply.endswith(CR) and (0x30 <= reply[0] <= 0x3F or reply[:1] == b"*"):
        char = chr(reply[0])
        return f"the controller replied error {char!r} ({ERRORS.get(char, 'undocumented error')})"
    return None


def parse_position(reply: bytes) -> Steps:
    """The reply to ``c``: exactly 12 payload bytes (x, y, z int32 LE) and CR."""
    if len(reply) != POSITION_REPLY:
        raise ValueError(f"expected {POSITION_REPLY} bytes, got {len(reply)}")
    if not reply.endswith(CR):
        raise ValueError("the reply does not end in CR")
    x, y, z = struct.unpack("<3i", reply[:12])
    return x, y, z


@dataclass(frozen=True)
class Status:
    """What the status block says that the driver uses."""

    step_div: int
    step_mul: int
    speed_um_per_s: int
    fine: bool
    version: int


def parse_status(reply: bytes) -> Status:
    """The reply to ``s``: exactly 32 bytes and CR; offsets 24 STEP_DIV, 26 STEP_MUL, 28 XSPEED
    (bit 15 the resolution), 30 VERSION, each uint16 LE."""
    if len(reply) != STATUS_REPLY:
        raise ValueError(f"expected {STATUS_REPLY} bytes, got {len(reply)}")
    if not reply.endswith(CR):
        raise ValueError("the reply does not end in CR")
    step_div, step_mul, xspeed, version = struct.unpack("<4H", reply[24:32])
    return Status(step_div, step_mul, xspeed & 0x7FFF, bool(xspeed & 0x8000), version)


# ---------------------------------------------------------------------- the device
_TRAVEL = (-12_500.0, 12_500.0)


class MP285Params(BaseModel):
    """Parameters of sutter.mp285."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    port: str = Field(description="Serial port of the controller, e.g. /dev/ttyUSB0.")
    speed_um_per_s: int = Field(
        1000, gt=0, lt=0x8000, description="Move speed sent with V at start-up (um/s, 1-32767)."
    )
    fine: bool = Field(False, description="Fine resolution (50 microsteps per step) instead of coarse.")
    limits_um: tuple[Range, Range, Range] = Field(
        (_TRAVEL, _TRAVEL, _TRAVEL),
        description="(low, high) of x, y and z (um) that moves must stay within; checked before moving.",
    )
    timeout_s: float = Field(
        1.0, gt=0, description="Longest wait for a reply to a command that is not a move."
    )
    move_margin_s: float = Field(
        2.0, ge=0, description="Added to distance / speed for the longest wait for a move to finish."
    )
    tolerance_um: float = Field(
        0.1, ge=0, description="How far the position read back after a move may be from the target (um)."
    )
    rtscts: bool = Field(False, description="RTS/CTS flow control (the MP-285A's serial port wants it).")

    @model_validator(mode="after")
    def _ordered_limits(self) -> MP285Params:
        for axis, (lo, hi) in zip("xyz", self.limits_um, strict=True):
            if lo >= hi:
                raise ValueError(f"limits_um: {axis} low {lo} must be below high {hi}")
        return self


def _emulate(params: MP285Params, fake: Any, ctx: EmulationContext) -> MP285Params:
    """``run --emulate``: serve the MP-285 protocol on a pty, moving ``fake``."""
    from microalign.devices.serial.emulators.mp285 import MP285Emulator

    if not isinstance(fake, Manipulator):
        raise DeviceError(ctx.name, "emulate", None, "its fake is not a manipulator")
    emulator = MP285Emulator(fake).start()
    ctx.on_close(emulator.close)
    return params.model_copy(update={"port": emulator.path})


@device("sutter.mp285", params=MP285Params, emulator=_emulate)
class MP285:
    """Sutter MP-285 three-axis manipulator over its serial port (absolute moves, 0.04 um steps)."""

    def __init__(self, params: MP285Params, ctx: DeviceContext) -> None:
        self.params = params
        self._name = ctx.name
        self._link = SerialLink(
            ctx.name, params.port, baudrate=BAUD, timeout_s=params.timeout_s, rtscts=params.rtscts
        )
        self.status: Status | None = None
        self._last: Steps | None = None
        self._stops = 0
        """How many times stop() was called: a move is never sent again once it has been."""

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Open the port, select absolute mode, read the status block and set the speed."""
        self._link.open()
        try:
            self._command(b"a" + CR, "a (absolute mode)", self._ack)
            self.status = self._command(b"s" + CR, "s (status)", self._status)
            if self.status.step_div != 25:
                log.warning(
                    "%s: the status block gives STEP_DIV %d, not 25: positions assume 0.04 um per microstep",
                    self._name,
                    self.status.step_div,
                )
            velocity = encode_velocity(self.params.speed_um_per_s, self.params.fine)
            self._command(velocity, f"V {self.params.speed_um_per_s} um/s", self._ack)
            self._last = self._read_position("c (get position)")
        except BaseException:
            self._link.close()
            raise

    def stop(self) -> None:
        """Send the interrupt byte (a move in progress halts) and drain the reply; never raises.

        The byte goes out at once, even while a move holds the lock (it is the one byte that may
        be sent during a move); the reply is drained only once the move's wait has let go.
        """
        if not self._link.is_open:
            return
        self._stops += 1
        try:
            self._link.write(INTERRUPT, "interrupt")
            if self._link.lock.acquire(timeout=1.0):
                try:
                    got = self._link.read_for(0.2, "interrupt") if self._link.is_open else b""
                finally:
                    self._link.lock.release()
                if got:
                    log.info("%s: interrupt answered %r", self._name, got)
        except Exception as exc:  # stop() must never raise: the engine is ending the run
            log.warning("%s: stop: %s", self._name, exc)

    def close(self) -> None:
        """Close the port."""
        self._link.close()

    def reset(self, settle_s: float = 0.5) -> None:
        """Reset the controller (``r``; no reply, or CR on the MP-285A), drain what it sends
        for ``settle_s``, then set it up again as :meth:`open` does."""
        with self._link.lock:
            self._link.discard_input("r (reset)")
            self._link.write(b"r" + CR, "r (reset)")
            drained = self._link.read_for(settle_s, "r (reset)")
        if drained not in (b"", CR):
            log.info("%s: after the reset the controller sent %r", self._name, drained)
        self._link.close()
        self.open()

    # ------------------------------------------------------------------ Manipulator
    def position_um(self) -> Vec3:
        """The position read from the controller (um)."""
        self._last = self._read_position("c (get position)")
        return steps_to_um(self._last)

    def limits_um(self) -> tuple[Range, Range, Range]:
        """``(low, high)`` of x, y and z (um), from the parameters."""
        return self.params.limits_um

    def move_by(self, delta_um: Vec3) -> None:
        """Move by ``delta_um``: the position is read, then an absolute move is made."""
        x, y, z = self.position_um()
        dx, dy, dz = (float(d) for d in delta_um)
        self.move_to((x + dx, y + dy, z + dz))

    def move_to(self, position_um: Vec3) -> None:
        """Move to ``position_um`` and wait for the controller's CR; then read the position
        back and check it. :class:`LimitError` outside the limits, before anything is sent."""
        target = tuple(float(v) for v in position_um)
        command = "m (move to " + ", ".join(f"{v:.2f}" for v in target) + " um)"
        if len(target) != 3 or not all(math.isfinite(v) for v in target):
            raise DeviceFault(self._name, command, None, "a position is three finite numbers")
        for axis, v, (lo, hi) in zip("xyz", target, self.params.limits_um, strict=True):
            if not lo <= v <= hi:
                raise LimitError(self._name, command, None, f"{axis} = {v:g} um is outside [{lo:g}, {hi:g}]")
        steps = um_to_steps((target[0], target[1], target[2]))
        start = self._last if self._last is not None else self._read_position("c (get position)")
        distance_um = math.dist(start, steps) * STEP_UM
        # a position read with a corrupted byte cannot be detected: never wait for more than
        # the longest move the limits allow
        longest_um = math.dist(*zip(*self.params.limits_um, strict=True))
        wait = min(distance_um, longest_um) / self.params.speed_um_per_s + self.params.move_margin_s
        t0 = time.monotonic()
        reached = self._move(steps, command, t0 + wait, wait)
        log.debug("%s: moved %.2f um in %.3f s", self._name, distance_um, time.monotonic() - t0)
        off = math.dist(reached, steps) * STEP_UM
        if off > self.params.tolerance_um:
            got = ", ".join(f"{v:.2f}" for v in steps_to_um(reached))
            raise DeviceFault(
                self._name, command, None, f"the move ended at ({got}) um, {off:.2f} um from the target"
            )

    # ------------------------------------------------------------------ exchanges
    def _move(self, steps: Steps, command: str, deadline: float, wait: float) -> Steps:
        """Send the move, wait for its CR by ``deadline`` and read back where it ended.

        A CR is no proof that the move has ended: line noise can be a CR too. The read-back
        tells: had the move not ended, its ``c`` interrupts it (any byte does) and the
        controller answers the interruption first. The move is then sent again from where it
        stopped, within the same deadline, unless stop() was called meanwhile.
        """
        stops = self._stops
        while True:
            self._command(encode_move(steps), command, lambda c: self._moved(c, deadline, wait))
            reached, interrupted = self._read_back(command + ", read back")
            self._last = reached
            if not interrupted or math.dist(reached, steps) * STEP_UM <= self.params.tolerance_um:
                return reached
            if self._stops != stops:  # the run is ending: never move on
                raise DeviceFault(self._name, command, None, "the move was stopped before it ended")
            if time.monotonic() >= deadline:
                raise self._unfinished(command, wait)
            log.warning(
                "%s: %s: a CR came before the move had ended (line noise?); moving on from (%s) um",
                self._name,
                command,
                ", ".join(f"{v:.2f}" for v in steps_to_um(reached)),
            )

    def _command(self, data: bytes, command: str, read: Callable[[str], Any]) -> Any:
        with self._link.lock:
            self._link.discard_input(command)
            self._link.write(data, command)
            return read(command)

    def _ack(self, command: str, timeout_s: float | None = None) -> None:
        reply = self._link.read_until(CR, command, timeout_s, max_bytes=2)
        if reply == CR:
            return
        raise DeviceFault(self._name, command, reply, reply_error(reply) or "expected a lone CR")

    def _moved(self, command: str, deadline: float, wait: float) -> None:
        """The CR of a move, by ``deadline`` (``wait`` after the move was first sent)."""
        try:
            self._ack(command, timeout_s=max(0.0, deadline - time.monotonic()))
        except ReplyTimeout as exc:
            if exc.reply is None:
                raise self._unfinished(command, wait) from None
            raise

    def _unfinished(self, command: str, wait: float) -> TransportError:
        return TransportError(
            self._name,
            command,
            None,
            f"the move did not finish within {wait:g} s (stalled? the controller may need a reset)",
        )

    def _status(self, command: str) -> Status:
        reply = self._fixed(STATUS_REPLY, command)
        try:
            return parse_status(reply)
        except ValueError as exc:
            raise TransportError(self._name, command, reply, f"garbled status block: {exc}") from None

    def _read_position(self, command: str) -> Steps:
        reply = self._command(b"c" + CR, command, lambda c: self._fixed(POSITION_REPLY, c))
        return self._position(reply, command)

    def _read_back(self, command: str) -> tuple[Steps, bool]:
        """The position after a move's CR, and whether the move had in fact not ended: then
        the ``c`` interrupted it, and the interruption's reply comes ahead of the position,
        or in its place (then the position is asked for again)."""
        with self._link.lock:
            self._link.discard_input(command)
            self._link.write(b"c" + CR, command)
            try:
                reply = self._link.read_exact(POSITION_REPLY, command)
            except ReplyTimeout as exc:
                if exc.reply not in INTERRUPTED:
                    raise self._short(exc, POSITION_REPLY, command) from None
                return self._read_position(command), True
            # 13 bytes ending in CR are a position, even one whose first bytes read '=' CR
            if reply.endswith(CR) or reply[:2] not in INTERRUPTED:
                return self._position(reply, command), False
            return self._position(self._fixed(POSITION_REPLY, command, have=reply[2:]), command), True

    def _position(self, reply: bytes, command: str) -> Steps:
        try:
            return parse_position(reply)
        except ValueError as exc:
            raise TransportError(
                self._name, command, reply, f"garbled position reply: {exc} (reset the controller?)"
            ) from None

    def _fixed(self, n: int, command: str, have: bytes = b"") -> bytes:
        """Exactly ``n`` bytes, ``have`` (already read) first: the payload may contain CR, so
        never read "until CR"."""
        try:
            return have + self._link.read_exact(n - len(have), command)
        except ReplyTimeout as exc:
            raise self._short(exc, n, command, have) from None

    def _short(self, exc: ReplyTimeout, n: int, command: str, have: bytes = b"") -> DeviceError:
        """What a read of ``n`` bytes that timed out means: an error reply, a reply that stopped
        short (a slow or lost controller: it is a timeout, with how far the reply had come), or
        no reply at all (``exc`` as it is)."""
        got = have + (exc.reply if isinstance(exc.reply, bytes) else b"")
        if (meaning := reply_error(got)) is not None:
            return DeviceFault(self._name, command, got, meaning)
        if got:
            reason = incomplete(self._link.timeout_s, f"{len(got)} of {n} bytes")
            return ReplyTimeout(self._name, command, got, reason)
        return exc


@hookimpl
def microalign_register_devices(register: Callable[[Any], None]) -> None:
    """Register sutter.mp285."""
    register(MP285)


if TYPE_CHECKING:  # mypy proves the driver satisfies its Protocol structurally
    _manipulator: type[Manipulator] = MP285
