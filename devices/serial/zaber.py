"""Zaber ASCII stages: ``zaber.focus_stage`` and ``zaber.platform`` on one daisy chain.

Several recipe devices may share one port (the platform as device 1 axes 1 and 2, the focus
stages as devices 2 and 3): each opens the port through :func:`shared_link`, and every command
is one exchange under the link's lock: flush stale input, write ``/DEV AXIS ID command``, read
lines until the ``@`` reply from that device, axis and message id (ids cycle 0-99; ``#`` info and
``!`` alert lines, replies for other axes and replies with another id are logged and skipped). A
rejection (``RJ``) is a :class:`DeviceFault` naming the reason; a silent, short, garbled or
malformed reply is a :class:`TransportError` naming the device, the command and the bytes.

A move is ``move abs N`` (acknowledged BUSY), then status polls until IDLE within
``distance / speed + margin_s``, then the warning flags (F* fault, NI interrupted, WR/WH no
reference: errors; other W*/N*: logged), then ``get pos`` must equal the target. A move outside
the limits is a :class:`LimitError` before anything is sent. Encoding and parsing are the pure
functions :func:`checksum`, :func:`encode_command` and :func:`parse_reply`::

    devices:
      platform: {use: zaber.platform, with: {port: /dev/ttyUSB0}}
      focus_L: {use: zaber.focus_stage, with: {port: /dev/ttyUSB0, device: 2}}
      focus_R: {use: zaber.focus_stage, with: {port: /dev/ttyUSB0, device: 3}}
"""

from __future__ import annotations

import itertools
import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from microalign.devices.serial.transport import ReplyTimeout, SerialLink, release_link, shared_link
from microalign.engine.context import DeviceContext, EmulationContext
from microalign.engine.errors import DeviceError, DeviceFault, LimitError, TransportError
from microalign.engine.hookspecs import hookimpl
from microalign.engine.protocols import FocusStage, Platform, Stacking
from microalign.engine.registry import device

if TYPE_CHECKING:
    from microalign.devices.serial.emulators.zaber import ZaberEmulator

__all__ = [
    "FLAG_MEANINGS",
    "Reply",
    "ZaberAxis",
    "ZaberFocusStage",
    "ZaberFocusStageParams",
    "ZaberPlatform",
    "ZaberPlatformParams",
    "ZaberRotaryAxisParams",
    "checksum",
    "encode_command",
    "parse_reply",
]

log = logging.getLogger("microalign.devices.serial.zaber")

BAUDRATE = 115200
POLL_S = 0.005
"""Pause between status polls while waiting for a move."""

FLAG_MEANINGS: dict[str, str] = {
    "FS": "stalled and stopped",
    "FZ": "peripheral inactive",
    "FD": "driver disabled",
    "FO": "driver disabled",
    "FQ": "encoder error",
    "FE": "limit error",
    "WR": "no reference position",
    "WH": "not homed",
    "WL": "unexpected limit",
    "WS": "stalled with recovery",
    "NI": "movement interrupted",
    "NC": "manual control",
    "NR": "value rounded",
}
"""The warning flags of PROTOCOLS.md: F fault, W warning, N notice."""
REJECTIONS: dict[str, str] = {
    "BADCOMMAND": "the device does not know this command",
    "BADDATA": "a value is missing, malformed or out of range",
    "BADAXIS": "the device has no such axis",
    "AGAIN": "the device is busy; try again",
}
_HINT = f"is the device on, at {BAUDRATE} baud, in ASCII mode, at this address?"


# ---------------------------------------------------------------------- wire: pure functions
@dataclass(frozen=True)
class Reply:
    """One line from a Zaber device.

    ``kind`` is ``@`` (reply), ``#`` (info) or ``!`` (alert); ``status`` is ``OK``/``RJ`` for
    replies and empty otherwise; ``flag`` is the highest warning flag (``--``: none); ``data``
    is the rest of the line (for info lines everything after the axis: their message id cannot
    be told from the data); ``continued`` marks a trailing ``\\`` (``#... cont`` lines follow).
    """

    kind: Literal["@", "#", "!"]
    address: int
    axis: int
    message_id: int | None
    status: str
    busy: bool
    flag: str
    data: str
    continued: bool = False


def _sum_checksum(body: str) -> str:
    return f"{-sum(body.encode('ascii')) % 256:02X}"


def checksum(body: str) -> str:
    """Two uppercase hex digits: the two's complement of the byte sum (mod 256) of ``body``,
    the text after ``/`` or ``@`` up to ``:`` (``checksum("1 1 move abs 1000") == "70"``)."""
    if not body.isascii():
        raise ValueError(f"a Zaber message is ASCII, not {body!r}")
    return _sum_checksum(body)


def encode_command(
    address: int, axis: int, command: str, message_id: int | None = None, checksum: bool = False
) -> bytes:
    """``/ADDRESS AXIS [ID] command[:CC]`` LF; ``command=""`` is a status poll. Raises
    :class:`ValueError` for an address outside 0-99, an axis outside 0-9, an id outside 0-99,
    or a command that is not printable ASCII, holds a reserved character or starts with a digit."""
    if not 0 <= address <= 99:
        raise ValueError(f"device address must be 0-99 (0: all devices), not {address}")
    if not 0 <= axis <= 9:
        raise ValueError(f"axis must be 0-9 (0: the whole device), not {axis}")
    if message_id is not None and not 0 <= message_id <= 99:
        raise ValueError(f"message id must be 0-99, not {message_id}")
    command = command.strip()
    if command and (not command.isascii() or not command.isprintable()):
        raise ValueError(f"command {command!r} must be printable ASCII")
    if any(c in command for c in "/@#!:\\"):
        raise ValueError(f"command {command!r} holds a character Zaber reserves (/ @ # ! : \\)")
    if command[:1].isdigit():
        raise ValueError(f"command {command!r} starts with a digit: it would be read as a message id")
    parts = [str(address), str(axis)] + ([] if message_id is None else [str(message_id)])
    text = " ".join([*parts, command] if command else parts)
    if checksum:
        text += ":" + _sum_checksum(text)
    return f"/{text}\n".encode("ascii")


_FLAG = re.compile(r"--|[FWN][A-Z]")
_HEX2 = re.compile(r"[0-9A-F]{2}")


def parse_reply(line: bytes) -> Reply:
    """Parse one line (``@``, ``#`` or ``!``, with or without its CR LF), checking the checksum
    when there is one; :class:`ValueError` saying what is wrong with anything else."""
    text = line[:-1] if line.endswith(b"\n") else line
    text = text[:-1] if text.endswith(b"\r") else text
    if not text:
        raise ValueError("empty line")
    try:
        s = text.decode("ascii")
    except UnicodeDecodeError:
        raise ValueError("not ASCII (line noise, wrong baud rate or Binary mode?)") from None
    if not s.isprintable():
        raise ValueError("control characters inside the line")
    kind, body = s[0], s[1:]
    if kind not in "@#!":
        raise ValueError(f"starts with {kind!r}, not '@' (reply), '#' (info) or '!' (alert)")
    if ":" in body:
        body, _, cc = body.rpartition(":")
        if not _HEX2.fullmatch(cc):
            raise ValueError(f"checksum {cc!r} is not two uppercase hex digits")
        if (sum(body.encode("ascii")) + int(cc, 16)) % 256:
            raise ValueError(f"checksum {cc} does not match the line (expected {_sum_checksum(body)})")
    continued = body.rstrip().endswith("\\")
    if continued:
        body = body.rstrip()[:-1]
    if body[:1] == " " or not body:
        raise ValueError("no device address after the message type")
    words = body.split()
    if len(words) < 2:
        raise ValueError("no axis number after the device address")
    address, axis, rest = words[0], words[1], words[2:]
    if not (len(address) == 2 and address.isdigit() and address != "00"):
        raise ValueError(f"device address {address!r} is not two digits 01-99")
    if not (len(axis) == 1 and axis.isdigit()):
        raise ValueError(f"axis {axis!r} is not one digit")
    if kind == "#":
        return Reply("#", int(address), int(axis), None, "", False, "--", " ".join(rest), continued)
    mid = None
    if kind == "@":
        if rest and rest[0].isdigit():
            if len(rest[0]) > 2:
                raise ValueError(f"message id {rest[0]!r} is not 0-99")
            mid, rest = int(rest[0]), rest[1:]
        if not rest or rest[0] not in ("OK", "RJ"):
            raise ValueError(f"reply status {rest[:1]} is not OK or RJ")
        status, rest = rest[0], rest[1:]
    else:
        status = ""
    if len(rest) < 2:
        raise ValueError("the line ends before the BUSY/IDLE status and the warning flag")
    if rest[0] not in ("BUSY", "IDLE"):
        raise ValueError(f"device status {rest[0]!r} is not BUSY or IDLE")
    if not _FLAG.fullmatch(rest[1]):
        raise ValueError(f"warning flag {rest[1]!r} is not '--' or two letters starting F, W or N")
    busy, flag, data = rest[0] == "BUSY", rest[1], " ".join(rest[2:])
    return Reply(
        "@" if kind == "@" else "!", int(address), int(axis), mid, status, busy, flag, data, continued
    )


# ---------------------------------------------------------------------- the chain: one axis
_ids = itertools.count()
_ids_lock = threading.Lock()


def _next_id() -> int:
    with _ids_lock:
        return next(_ids) % 100


def _printable(data: bytes) -> bool:
    return all(0x20 <= b < 0x7F or b in (0x0D, 0x0A) for b in data)


class ZaberAxis:
    """One axis of one device on a (possibly shared) link. :meth:`command` is one exchange:
    under the link's lock, flush, write, and read until the reply with this address, axis and
    message id. ``owner`` is the recipe device named in errors."""

    def __init__(
        self,
        owner: str,
        link: SerialLink,
        address: int,
        axis: int,
        *,
        timeout_s: float,
        checksum: bool = False,
    ) -> None:
        self.owner, self.link, self.address, self.axis = owner, link, address, axis
        self.timeout_s = timeout_s
        self.checksum = checksum
        self.last: bytes = b""
        """The raw line of the last reply (for error messages)."""

    def label(self, command: str) -> str:
        """The command as errors name it, ``/2 1 move abs 100``."""
        return f"/{self.address} {self.axis} {command}".rstrip()

    def command(self, command: str) -> Reply:
        """Send ``command`` and return its reply; ``RJ`` is a :class:`DeviceFault`."""
        label = self.label(command)
        mid = _next_id()
        wire = encode_command(self.address, self.axis, command, mid, checksum=self.checksum)
        with self.link.lock:
            try:
                try:
                    self.link.discard_input(label)
                    self.link.write(wire, label)
                except TransportError as exc:
                    raise TransportError(self.owner, label, exc.reply, exc.reason) from None
                reply = self._await(label, mid)
            except DeviceError:
                raise
            except Exception as exc:  # a port failure the transport let through: still name it
                raise TransportError(
                    self.owner, label, None, f"the port failed ({exc}); is the device still connected?"
                ) from None
        if reply.status == "RJ":
            meaning = REJECTIONS.get(reply.data, "see the device's manual")
            raise DeviceFault(self.owner, label, self.last, f"rejected with {reply.data or '?'}: {meaning}")
        return reply

    def _await(self, label: str, mid: int) -> Reply:
        deadline = time.monotonic() + self.timeout_s
        skipped: list[bytes] = []
        while True:
            left = deadline - time.monotonic()
            failure: TransportError | None = None
            if left <= 0:
                failure = ReplyTimeout(self.owner, label, None, "no reply")
                chunk = b""
            else:
                try:
                    chunk = self.link.read_until(b"\n", label, timeout_s=left)
                except TransportError as exc:
                    failure = exc
                    chunk = exc.reply if isinstance(exc.reply, bytes) else b""
            *lines, tail = chunk.split(b"\n")
            for line in lines:  # a complete reply may precede a partial line
                reply = self._match(line + b"\n", mid, label)
                if reply is not None:
                    self.last = line + b"\n"
                    return reply
                if line.strip():
                    skipped.append(line + b"\n")
            if failure is not None:
                raise self._failed(failure, label, tail, skipped)

    def _match(self, line: bytes, mid: int, label: str) -> Reply | None:
        if not line.strip():
            return None
        try:
            reply = parse_reply(line)
        except ValueError as exc:
            raise TransportError(self.owner, label, line, f"malformed reply: {exc}") from None
        if reply.kind == "#":
            log.info("%s: %s: info %r", self.owner, label, line)
        elif reply.kind == "!":
            log.warning("%s: %s: alert %r", self.owner, label, line)
        elif (reply.address, reply.axis) != (self.address, self.axis):
            log.warning(
                "%s: %s: skipping a reply from device %d axis %d: %r",
                self.owner,
                label,
                reply.address,
                reply.axis,
                line,
            )
        elif reply.message_id != mid:
            log.warning(
                "%s: %s: skipping a stale reply (id %s, not %d): %r",
                self.owner,
                label,
                reply.message_id,
                mid,
                line,
            )
        else:
            if reply.continued:
                log.warning("%s: %s: continued reply: only its first packet is used", self.owner, label)
            return reply
        return None

    def _failed(self, exc: TransportError, label: str, tail: bytes, skipped: list[bytes]) -> TransportError:
        timed_out = isinstance(exc, ReplyTimeout)
        wait = f"{self.timeout_s:g} s"
        if tail and not _printable(tail):
            reason = f"garbled reply: not Zaber ASCII (is the device at {BAUDRATE} baud, in ASCII mode?)"
        elif tail and timed_out:
            reason = f"incomplete reply: the line did not end within {wait}"
        elif tail:
            reason = f"incomplete reply: {exc.reason}"
        elif timed_out:
            reason = f"no reply within {wait}; {_HINT}"
        else:
            reason = exc.reason
        if skipped:
            reason += f"; skipped {len(skipped)} line(s) that were not the reply"
        kind = ReplyTimeout if timed_out else TransportError
        return kind(self.owner, label, tail or b"".join(skipped) or None, reason)

    # ------------------------------------------------------------------ commands
    def status(self) -> Reply:
        """The status poll (the empty command)."""
        return self.command("")

    def get_int(self, setting: str) -> int:
        """``get SETTING`` as an integer."""
        reply = self.command(f"get {setting}")
        try:
            return int(reply.data)
        except ValueError:
            raise TransportError(
                self.owner, self.label(f"get {setting}"), self.last, "the reply's data is not an integer"
            ) from None

    def warnings(self) -> list[str]:
        """Every warning flag now set (``warnings`` answers ``NN F1 F2 ...``)."""
        words = self.command("warnings").data.split()
        return words[1:] if words and words[0].isdigit() else words

    def send_stop(self) -> None:
        """Write ``stop`` without waiting for the reply (on the way out of a failed move, when
        the link may be broken); never raises."""
        try:
            with self.link.lock:
                self.link.write(encode_command(self.address, self.axis, "stop"), self.label("stop"))
        except Exception as exc:  # on the way out of a failure: never mask it
            log.warning("%s: %s: %s", self.owner, self.label("stop"), exc)


def _wait_idle(axes: Sequence[ZaberAxis], bound_s: float, labels: Sequence[str]) -> list[Reply]:
    """Poll every axis until IDLE (a failed poll raises: never read "not busy" from it)."""
    deadline = time.monotonic() + bound_s
    final: dict[int, Reply] = {}
    while True:
        for i, ax in enumerate(axes):
            if i not in final and not (reply := ax.status()).busy:
                final[i] = reply
        if len(final) == len(axes):
            return [final[i] for i in range(len(axes))]
        if time.monotonic() > deadline:
            i = next(i for i in range(len(axes)) if i not in final)
            raise DeviceFault(
                axes[i].owner,
                labels[i],
                axes[i].last,
                f"still moving after {bound_s:.3g} s (distance / speed + margin_s); stopped it: "
                "is speed set at or below the device's maxspeed?",
            )
        time.sleep(POLL_S)


def _check_flags(ax: ZaberAxis, reply: Reply, label: str) -> None:
    """The warning flags after a move: F*, WR/WH and NI raise, the others are logged. The reply
    shows only the highest flag, so anything but a fault is looked at with ``warnings``."""
    if reply.flag == "--":
        return
    got = ax.last
    flags = [reply.flag] if reply.flag.startswith("F") else ax.warnings() or [reply.flag]
    for flag in flags:
        if flag.startswith("F"):
            meaning = FLAG_MEANINGS.get(flag, "see the device's manual")
            raise DeviceFault(ax.owner, label, got, f"fault flag {flag} ({meaning}) after the move")
    for flag in flags:
        if flag in ("WR", "WH"):
            raise DeviceFault(ax.owner, label, got, _unreferenced(flag))
    if "NI" in flags:
        raise DeviceFault(
            ax.owner,
            label,
            got,
            "movement interrupted (flag NI): a stop, the knob or another program halted it",
        )
    for flag in flags:
        log.warning("%s: %s: flag %s (%s)", ax.owner, label, flag, FLAG_MEANINGS.get(flag, "unknown"))


def _unreferenced(flag: str) -> str:
    return f"flag {flag}: the axis has {FLAG_MEANINGS[flag]} (it is not homed): home it, or set home: true"


# ---------------------------------------------------------------------- devices
def _ordered(r: tuple[float, float]) -> tuple[float, float]:
    if not r[0] < r[1]:
        raise ValueError(f"limits {list(r)} must be (low, high) with low < high")
    return r


Limits = Annotated[tuple[float, float], AfterValidator(_ordered)]


class _Common(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    port: str = Field(description="Serial port of the daisy chain (devices on one port share it).")
    margin_s: float = Field(2.0, ge=0, description="Added to distance / speed when waiting for a move.")
    tolerance_steps: int = Field(0, ge=0, description="Accepted difference of the read-back position.")
    timeout_s: float = Field(0.5, gt=0, description="How long to wait for each reply.")
    home: bool = Field(False, description="Home at open; false: an axis without reference is an error.")
    home_timeout_s: float = Field(60.0, gt=0, description="How long homing at open may take.")
    checksum: bool = Field(False, description="Append a checksum to every command.")


class ZaberFocusStageParams(_Common):
    """Parameters of zaber.focus_stage."""

    device: int = Field(1, ge=1, le=99, description="Device address on the daisy chain (1-99).")
    axis: int = Field(1, ge=1, le=9, description="Axis number on the device.")
    um_per_step: float = Field(
        0.047625, gt=0, description="Microstep size: lead / steps per rev / resolution."
    )
    offset_um: float = Field(0.0, description="Position in um of device position 0.")
    limits_um: Limits | None = Field(
        None, description="(low, high) travel limits in um; None: limit.min/limit.max read at open."
    )
    speed_um_per_s: float = Field(1000.0, gt=0, description="Speed bounding the wait for a move.")


class ZaberRotaryAxisParams(BaseModel):
    """One rotary axis of zaber.platform."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    device: int = Field(1, ge=1, le=99, description="Device address on the daisy chain (1-99).")
    axis: int = Field(ge=1, le=9, description="Axis number on the device.")
    deg_per_step: float | None = Field(
        None, gt=0, description="Degrees per microstep; None: 360 / limit.cycle.dist read at open."
    )
    offset_deg: float = Field(0.0, description="Angle in degrees of device position 0.")


class ZaberPlatformParams(_Common):
    """Parameters of zaber.platform."""

    x: ZaberRotaryAxisParams = Field(
        default_factory=lambda: ZaberRotaryAxisParams(axis=1), description="The theta_x axis."
    )
    y: ZaberRotaryAxisParams = Field(
        default_factory=lambda: ZaberRotaryAxisParams(axis=2), description="The theta_y axis."
    )
    limits_deg: tuple[Limits, Limits] = Field(
        ((-20.0, 20.0), (-20.0, 20.0)), description="(low, high) limits of theta_x and theta_y."
    )
    stacking: Stacking = Field("Rx.Ry", description="How the rotations compose (Rx.Ry: R = Rx @ Ry).")
    speed_deg_per_s: float = Field(10.0, gt=0, description="Speed bounding the wait for a turn.")

    @model_validator(mode="after")
    def _distinct(self) -> ZaberPlatformParams:
        if (self.x.device, self.x.axis) == (self.y.device, self.y.axis):
            raise ValueError(f"x and y are both device {self.x.device} axis {self.x.axis}: give two axes")
        return self


class _ZaberDevice:
    """Shared plumbing: the shared link, the axes, referencing, moves, stop and close."""

    def __init__(self, params: _Common, ctx: DeviceContext) -> None:
        self._common = params
        self._name = ctx.name
        self._link: SerialLink | None = None
        self._axes: list[ZaberAxis] = []

    def _open_axes(self, where: Sequence[tuple[int, int]]) -> list[ZaberAxis]:
        p = self._common
        link = shared_link(
            self._name,
            p.port,
            lambda: SerialLink(self._name, p.port, baudrate=BAUDRATE, timeout_s=p.timeout_s),
        )
        self._link = link
        self._axes = [
            ZaberAxis(self._name, link, d, a, timeout_s=p.timeout_s, checksum=p.checksum) for d, a in where
        ]
        try:
            for ax in self._axes:
                if ax.status().busy:
                    log.warning("%s: %s: the axis is moving at open", self._name, ax.label(""))
            if p.home:
                self._home()
            for ax in self._axes:
                flags = ax.warnings()
                for flag in flags:
                    if flag in ("WR", "WH"):
                        raise DeviceFault(self._name, ax.label("warnings"), ax.last, _unreferenced(flag))
                if flags:
                    log.warning("%s: %s: flags at open: %s", self._name, ax.label(""), " ".join(flags))
        except BaseException:
            self.close()
            raise
        return self._axes

    def _home(self) -> None:
        labels = [ax.label("home") for ax in self._axes]
        try:
            for ax in self._axes:
                ax.command("home")
            finals = _wait_idle(self._axes, self._common.home_timeout_s, labels)
        except DeviceError:
            for ax in self._axes:
                ax.send_stop()
            raise
        for ax, reply, label in zip(self._axes, finals, labels, strict=True):
            _check_flags(ax, reply, label)

    def _ready(self, label: str) -> None:
        if self._link is None:
            raise DeviceFault(self._name, label, None, "the device is not open")

    def _move(self, moves: Sequence[tuple[ZaberAxis, int, float]], speed: float) -> None:
        """Move each ``(axis, target steps, units per step)`` at once, wait, check, read back."""
        axes = [ax for ax, _, _ in moves]
        labels = [ax.label(f"move abs {target}") for ax, target, _ in moves]
        try:
            starts = [ax.get_int("pos") for ax in axes]
            travel = max(abs(t - s) * u for (_, t, u), s in zip(moves, starts, strict=True))
            bound = travel / speed + self._common.margin_s
            for ax, target, _ in moves:
                ax.command(f"move abs {target}")
            finals = _wait_idle(axes, bound, labels)
        except DeviceError:
            for ax in axes:  # whatever happened, the axes must not go on moving
                ax.send_stop()
            raise
        for ax, reply, label in zip(axes, finals, labels, strict=True):
            _check_flags(ax, reply, label)
        for (ax, target, _), label in zip(moves, labels, strict=True):
            pos = ax.get_int("pos")
            if abs(pos - target) > self._common.tolerance_steps:
                raise DeviceFault(
                    self._name,
                    label,
                    ax.last,
                    f"ended at {pos} steps, not {target} (tolerance {self._common.tolerance_steps} steps)",
                )

    def warning_flags(self) -> tuple[str, ...]:
        """Every warning flag set now on any of the device's axes (``warnings``), in the order
        the axes reported them, each once; ``()`` when none. A broken link raises."""
        self._ready("warning_flags()")
        return tuple(dict.fromkeys(flag for ax in self._axes for flag in ax.warnings()))

    def stop(self) -> None:
        """Send ``stop`` to every axis and wait for the replies; never raises (logs)."""
        for ax in self._axes if self._link is not None else []:
            try:
                ax.command("stop")
            except Exception as exc:  # stop() must never raise
                log.warning("%s: stop failed: %s", self._name, exc)

    def close(self) -> None:
        """Release the port (the last device of the chain closes it)."""
        link, self._link = self._link, None
        if link is not None:
            release_link(self._name, link)


def _emulator(port: str, ctx: EmulationContext) -> ZaberEmulator:
    """The emulator serving ``port``'s chain under ``run --emulate``, started by the first
    device on the port and stopped when the run ends."""
    from microalign.devices.serial.emulators.zaber import ZaberEmulator

    key = f"zaber:{port}"
    emu = ctx.shared.get(key)
    if emu is None:
        emu = ZaberEmulator()
        emu.start()
        ctx.shared[key] = emu
        ctx.on_close(emu.close)
    if not isinstance(emu, ZaberEmulator):
        raise TypeError(f"{key} holds {emu!r}, not a ZaberEmulator")
    return emu


def emulate_focus_stage(
    params: ZaberFocusStageParams, fake: FocusStage, ctx: EmulationContext
) -> ZaberFocusStageParams:
    """Serve this stage's axis on the port's emulated chain, backed by ``fake``; the returned
    params point the driver at the emulator."""
    emu = _emulator(params.port, ctx)
    emu.add_focus_stage(params.device, fake, params.um_per_step, params.offset_um, axis=params.axis)
    return params.model_copy(update={"port": emu.path})


def emulate_platform(
    params: ZaberPlatformParams, fake: Platform, ctx: EmulationContext
) -> ZaberPlatformParams:
    """Serve the platform's two axes on the port's emulated chain, backed by ``fake``."""
    from microalign.devices.serial.emulators.zaber import DEFAULT_DEG_PER_STEP

    emu = _emulator(params.port, ctx)
    x, y = params.x, params.y
    emu.add_platform(
        x.device,
        fake,
        x.deg_per_step or DEFAULT_DEG_PER_STEP,
        x.offset_deg,
        x_axis=x.axis,
        y_axis=y.axis,
        y_address=y.device,
        y_deg_per_step=y.deg_per_step or DEFAULT_DEG_PER_STEP,
        y_offset_deg=y.offset_deg,
    )
    return params.model_copy(update={"port": emu.path})


@device("zaber.focus_stage", params=ZaberFocusStageParams, emulator=emulate_focus_stage)
class ZaberFocusStage(_ZaberDevice):
    """A Zaber linear stage (one axis of a daisy chain) moving a camera's focus."""

    def __init__(self, params: ZaberFocusStageParams, ctx: DeviceContext) -> None:
        super().__init__(params, ctx)
        self._p = params
        self._limits = params.limits_um

    def open(self) -> None:
        """Open the (shared) port, check the axis answers and is referenced (or home it), and
        read the travel limits if none are configured."""
        (ax,) = self._open_axes([(self._p.device, self._p.axis)])
        if self._p.limits_um is None:
            try:
                lo, hi = ax.get_int("limit.min"), ax.get_int("limit.max")
            except BaseException:
                self.close()
                raise
            self._limits = (self._um(lo), self._um(hi))

    def _um(self, steps: int) -> float:
        return self._p.offset_um + steps * self._p.um_per_step

    def move_to(self, position_um: float) -> None:
        """Move to ``position_um`` and return when settled and read back; :class:`LimitError`
        outside the limits (nothing is sent)."""
        label = f"move_to({position_um!r})"
        self._ready(label)
        lo, hi = self.limits_um()
        if not lo <= position_um <= hi:
            raise LimitError(
                self._name,
                label,
                None,
                f"{position_um} um is outside the limits ({lo}, {hi}) um; nothing was sent",
            )
        target = round((position_um - self._p.offset_um) / self._p.um_per_step)
        self._move([(self._axes[0], target, self._p.um_per_step)], self._p.speed_um_per_s)

    def position_um(self) -> float:
        """The position read back from the device (um)."""
        self._ready("position_um()")
        return self._um(self._axes[0].get_int("pos"))

    def limits_um(self) -> tuple[float, float]:
        """``(low, high)`` travel limits (um): configured, or read from the device at open."""
        if self._limits is None:
            raise DeviceFault(
                self._name,
                "limits_um()",
                None,
                "limits are read at open: open the device first, or set limits_um",
            )
        return self._limits


@device("zaber.platform", params=ZaberPlatformParams, emulator=emulate_platform)
class ZaberPlatform(_ZaberDevice):
    """A two-axis Zaber rotary platform (theta_x, theta_y) on a daisy chain."""

    def __init__(self, params: ZaberPlatformParams, ctx: DeviceContext) -> None:
        super().__init__(params, ctx)
        self._p = params
        self._deg_per_step = (params.x.deg_per_step, params.y.deg_per_step)
        self._steps = (params.x.deg_per_step or 0.0, params.y.deg_per_step or 0.0)

    def open(self) -> None:
        """Open the (shared) port, check both axes answer and are referenced (or home them), and
        read ``limit.cycle.dist`` of an axis without ``deg_per_step``."""
        axes = self._open_axes([(self._p.x.device, self._p.x.axis), (self._p.y.device, self._p.y.axis)])
        try:
            steps = [self._step(ax, given) for ax, given in zip(axes, self._deg_per_step, strict=True)]
        except BaseException:
            self.close()
            raise
        self._steps = (steps[0], steps[1])

    def _step(self, ax: ZaberAxis, given: float | None) -> float:
        if given is not None:
            return given
        cycle = ax.get_int("limit.cycle.dist")
        if cycle <= 0:
            raise DeviceFault(
                self._name,
                ax.label("get limit.cycle.dist"),
                ax.last,
                "not a rotary axis (no cycle): set deg_per_step",
            )
        return 360.0 / cycle

    def rotate_to(self, angles_deg: tuple[float, float]) -> None:
        """Turn both axes at once to ``(theta_x, theta_y)`` and return when settled and read
        back; :class:`LimitError` outside the limits (nothing is sent)."""
        label = f"rotate_to({tuple(angles_deg)!r})"
        self._ready(label)
        for name, value, (lo, hi) in zip(("theta_x", "theta_y"), angles_deg, self._p.limits_deg, strict=True):
            if not lo <= value <= hi:
                raise LimitError(
                    self._name,
                    label,
                    None,
                    f"{name} = {value} deg is outside ({lo}, {hi}) deg; nothing was sent",
                )
        moves = [
            (ax, round((value - axis.offset_deg) / step), step)
            for ax, value, axis, step in zip(
                self._axes, angles_deg, (self._p.x, self._p.y), self._steps, strict=True
            )
        ]
        self._move(moves, self._p.speed_deg_per_s)

    def angles_deg(self) -> tuple[float, float]:
        """``(theta_x, theta_y)`` read back from the device (deg)."""
        self._ready("angles_deg()")
        x, y = (
            axis.offset_deg + ax.get_int("pos") * step
            for ax, axis, step in zip(self._axes, (self._p.x, self._p.y), self._steps, strict=True)
        )
        return (x, y)

    def limits_deg(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """``(low, high)`` limits of theta_x and theta_y (deg)."""
        return self._p.limits_deg

    def stacking(self) -> Stacking:
        """``"Rx.Ry"``: R = Rx(theta_x) @ Ry(theta_y); ``"Ry.Rx"``: R = Ry(theta_y) @ Rx(theta_x)."""
        return self._p.stacking


@hookimpl
def microalign_register_devices(register: Callable[[Any], None]) -> None:
    """Register zaber.focus_stage and zaber.platform."""
    for cls in (ZaberFocusStage, ZaberPlatform):
        register(cls)


if TYPE_CHECKING:  # mypy proves the drivers satisfy their Protocols structurally
    from microalign.engine.protocols import Warnings

    _focus: type[FocusStage] = ZaberFocusStage
    _platform: type[Platform] = ZaberPlatform
    _warn_focus: type[Warnings] = ZaberFocusStage
    _warn_platform: type[Warnings] = ZaberPlatform
