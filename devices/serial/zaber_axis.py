"""The Zaber ASCII wire and one axis of a daisy chain: the pure functions (:func:`checksum`,
:func:`encode_command`, :func:`parse_reply`), the flag and rejection tables of the protocol, and
:class:`ZaberAxis`, which makes one exchange at a time on a shared link and matches its reply by
device, axis and message id. The devices built on it are in :mod:`microalign.devices.serial.zaber`.
"""

from __future__ import annotations

import itertools
import logging
import re
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from microalign.devices.serial.transport import ReplyTimeout, SerialLink, incomplete
from microalign.engine import DeviceError, DeviceFault, TransportError

__all__ = [
    "BAUDRATE",
    "FLAG_MEANINGS",
    "REJECTIONS",
    "Reply",
    "ZaberAxis",
    "check_flags",
    "checksum",
    "encode_command",
    "parse_reply",
    "unreferenced",
    "wait_idle",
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
"""The warning flags of Zaber's ASCII protocol: F fault, W warning, N notice."""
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
            reason = incomplete(self.timeout_s, f"{len(tail)} byte(s) of a line that did not end")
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


def wait_idle(axes: Sequence[ZaberAxis], bound_s: float, labels: Sequence[str]) -> list[Reply]:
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


def check_flags(ax: ZaberAxis, reply: Reply, label: str) -> None:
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
            raise DeviceFault(ax.owner, label, got, unreferenced(flag))
    if "NI" in flags:
        raise DeviceFault(
            ax.owner,
            label,
            got,
            "movement interrupted (flag NI): a stop, the knob or another program halted it",
        )
    for flag in flags:
        log.warning("%s: %s: flag %s (%s)", ax.owner, label, flag, FLAG_MEANINGS.get(flag, "unknown"))


def unreferenced(flag: str) -> str:
    return f"flag {flag}: the axis has {FLAG_MEANINGS[flag]} (it is not homed): home it, or set home: true"
