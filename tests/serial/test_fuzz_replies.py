"""Fuzzing the serial drivers with mutated replies: never a hang, never a stray exception.

The MP-285 and Zaber emulators (backed by the simulated bench, as in test_mp285.py and
test_zaber.py) are subclassed so that every reply they send goes through a mutation drawn by
hypothesis: random bytes, a truncation, one byte changed, garbage before or after, a CR or LF
in an odd place, another line ending, nothing at all, a very long line, the reply twice, the
reply in two pieces with a pause between, or protocol noise (an error reply, a Zaber info,
alert, foreign or stale line) before it. One emulator and one driver serve all the examples of
a test; each example scripts the mutations of the replies it is about to get.

Every call must end within its bounded wait plus :data:`MARGIN_S`, either with the right
result or with a :class:`DeviceError` subclass naming the device and the command. For a
position read the right outcome is computed from the bytes that were sent (a byte changed in
an MP-285 position payload cannot be detected: the driver must return what the bytes say), and
must be met exactly: the value, or the error class (:class:`DeviceFault` for an answer that
refuses, :class:`TransportError` for anything garbled, short or missing).
"""

from __future__ import annotations

import math
import os
import re
import select
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import eventually
from test_fuzz_recipes import EXAMPLES, Tally, tally_fixture

from microalign.devices.serial.emulators.mp285 import MP285Emulator
from microalign.devices.serial.emulators.zaber import DEFAULT_UM_PER_STEP, ZaberEmulator
from microalign.devices.serial.mp285 import (
    INTERRUPTED,
    MP285,
    STEP_UM,
    MP285Params,
    parse_position,
    reply_error,
)
from microalign.devices.serial.zaber import ZaberFocusStage, ZaberFocusStageParams, parse_reply
from microalign.devices.sim.params import BenchParams
from microalign.devices.sim.plugins import SimBench, SimFocusStage, SimManipulator, SimManipulatorParams
from microalign.engine._core.clock import RealClock
from microalign.engine._core.context import DeviceContext
from microalign.engine._core.errors import DeviceError, DeviceFault, LimitError, TransportError

TIMEOUT_S = 0.15
"""Every driver's reply timeout here."""
MARGIN_S = 0.35
"""How much longer than its bounded wait a call may take (scheduling, the pty)."""
MOVE_MARGIN_S = 0.1
"""The drivers' allowance on top of distance / speed when waiting for a move."""
ZABER_SPEED = 10_000.0
"""The Zaber stage's speed_um_per_s: it bounds the wait for a move."""
QUIET_S = 0.01
"""How long the line must stay quiet before an example starts."""
PTY_CHUNK = 1024
"""Replies longer than this may reach the reader in pieces (the pty's line buffer is 4 kB, less
what it holds): the rest may come after the driver's next flush."""
LONG_MAX = 6000
"""The longest mutated reply: the pty takes about 17 kB before a write would block."""

TALLY = Tally("tests/serial/test_fuzz_replies.py")
_write_counts = tally_fixture(TALLY)
FUZZ = settings(
    max_examples=max(20, EXAMPLES * 3 // 5),  # 60 by default, 300 with the explore profile
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],  # one rig for all examples, on purpose
)


# ---------------------------------------------------------------------- mutations
@dataclass(frozen=True)
class Mutation:
    """What becomes of one reply: ``kind`` and its parameters (positions are taken modulo
    the reply's length)."""

    kind: str
    at: int = 0
    byte: int = 0
    junk: bytes = b""
    pause_s: float = 0.0

    def apply(self, valid: bytes, refusal: Callable[[bytes], bytes]) -> list[tuple[float, bytes]]:
        """The bytes to send instead of ``valid``, as ``(pause before, bytes)`` pieces;
        ``refusal`` makes the protocol's error reply to the command ``valid`` answers."""
        n = len(valid)
        at = self.at % (n + 1)
        body = valid.rstrip(b"\r\n")
        out: bytes
        if self.kind == "valid":
            out = valid
        elif self.kind == "nothing":
            out = b""
        elif self.kind == "random":
            out = self.junk
        elif self.kind == "truncate":
            out = valid[: self.at % max(n, 1)]
        elif self.kind == "corrupt":
            i = self.at % max(n, 1)
            out = valid[:i] + bytes([self.byte]) + valid[i + 1 :] if n else bytes([self.byte])
        elif self.kind == "append":
            out = valid + self.junk
        elif self.kind == "prepend":
            out = self.junk + valid
        elif self.kind == "insert":
            out = valid[:at] + self.junk + valid[at:]
        elif self.kind == "line-end":
            out = body + self.junk
        elif self.kind == "long":
            out = (self.junk * LONG_MAX)[: max(1, self.at % LONG_MAX)] + valid[len(body) :]
        elif self.kind == "refuse":
            out = refusal(valid)
        elif self.kind == "twice":
            out = valid + valid
        elif self.kind == "pieces":
            return [(0.0, valid[:at]), (self.pause_s, valid[at:])]
        else:
            raise ValueError(f"unknown mutation {self.kind!r}")
        return [(0.0, out)]


BREAKS = [b"\r", b"\n", b"\r\n", b"\n\r", b"\r\r", b"\n\n", b"\x00", b"\x03"]
ENDINGS = [b"", b"\r", b"\n", b"\r\n", b"\n\r", b"\r\r\n", b"\n\n", b" \r\n", b"\r\n\r\n"]
FILLERS = [b"A", b"0", b" ", b"@", b"\xff", b"\x00", b"\r", b"@02 1 OK IDLE -- 0 "]
MP285_NOISE = [b"4\r", b"0\r", b"=\r", b"*\r", b"\r", b"\x03", b"\xff"]
ZABER_NOISE = [
    b"#02 1 a note\r\n",
    b"!02 1 IDLE --\r\n",
    b"!02 1 IDLE FS\r\n",
    b"@03 1 OK IDLE -- 5\r\n",
    b"@02 2 OK IDLE -- 5\r\n",
    b"@02 1 00 RJ IDLE -- BADDATA\r\n",
    b"@02 1 99 OK IDLE -- 777\r\n",
    b"@02 1 OK IDLE -- 777\r\n",
    b"\r\n",
    b"\n",
    b"#02 1 cont\\\r\n",
]


def mutations(noise: list[bytes]) -> st.SearchStrategy[Mutation]:
    """Every kind of damage to one reply; ``noise`` are protocol lines sent before it."""
    pos = st.integers(0, 10**4)
    junk = st.binary(min_size=1, max_size=24) | st.sampled_from(noise + BREAKS)
    return st.one_of(
        st.just(Mutation("valid")),
        st.just(Mutation("nothing")),
        st.just(Mutation("refuse")),
        st.builds(Mutation, st.just("random"), junk=st.binary(max_size=48)),
        st.builds(Mutation, st.just("random"), junk=st.sampled_from(noise)),
        st.builds(Mutation, st.just("truncate"), at=pos),
        st.builds(Mutation, st.just("corrupt"), at=pos, byte=st.integers(0, 255)),
        st.builds(Mutation, st.just("append"), junk=junk),
        st.builds(Mutation, st.just("prepend"), junk=junk),
        st.builds(Mutation, st.just("prepend"), junk=st.sampled_from(noise)),
        st.builds(Mutation, st.just("insert"), at=pos, junk=st.sampled_from(BREAKS) | junk),
        st.builds(Mutation, st.just("line-end"), junk=st.sampled_from(ENDINGS)),
        st.builds(
            Mutation,
            st.just("long"),
            at=st.sampled_from([100, 4094, 4095, 4096, 4097, LONG_MAX - 1]) | pos,
            junk=st.sampled_from(FILLERS),
        ),
        st.just(Mutation("twice")),
        st.builds(Mutation, st.just("pieces"), at=pos, pause_s=st.sampled_from([0.0, 0.005, 0.02, 0.04])),
    )


def scripts(noise: list[bytes], replies: int) -> st.SearchStrategy[dict[int, Mutation]]:
    """Mutations for one or two of the next ``replies`` replies (the others are sent as they are)."""
    return st.dictionaries(st.integers(0, replies - 1), mutations(noise), min_size=1, max_size=2)


class Scripted:
    """Mixed into a protocol emulator: each reply (each :meth:`send`) after :meth:`arm` goes
    through the scripted mutation for its index; ``sent`` records ``(valid, sent)`` pairs."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.script: dict[int, Mutation] | None = None
        self.sent: list[tuple[bytes, bytes]] = []
        self.commands: list[bytes] = []

    def arm(self, script: dict[int, Mutation]) -> None:
        with self._lock:  # type: ignore[attr-defined]
            self.script, self.sent, self.commands = dict(script), [], []

    def disarm(self) -> None:
        with self._lock:  # type: ignore[attr-defined]
            self.script = None

    def send(self, data: bytes) -> None:
        if self.script is None:
            self._write(data)
            return
        mutation = self.script.get(len(self.sent), Mutation("valid"))
        pieces = mutation.apply(data, self.refusal)
        self.sent.append((data, b"".join(p for _, p in pieces)))
        for pause, piece in pieces:
            if pause:
                time.sleep(pause)  # the physics: a reply trickling in at this pace, no condition
            self._write(piece)

    def refusal(self, valid: bytes) -> bytes:
        """The protocol's error reply in place of ``valid``."""
        raise NotImplementedError

    def _write(self, data: bytes) -> None:
        """All of ``data``, or as much as the pty takes within a second (never blocks for good)."""
        view = memoryview(data)
        while view:
            fd = self._master  # type: ignore[attr-defined]
            if fd < 0:
                return
            _, ready, _ = select.select([], [fd], [], 1.0)
            if not ready:
                return
            try:
                view = view[os.write(fd, view) :]
            except OSError:
                return

    def settle(self) -> None:
        """Between examples: wait until the emulator has answered everything the driver sent,
        then drain what the driver left unread until the line is quiet. (The pty hands a long
        write to the reader 4 kB at a time, so a driver's flush can end while the rest of an
        earlier reply is still on its way: it would be read as the next reply.)"""

        def answered() -> bool:
            with self._lock:  # type: ignore[attr-defined]  # held while it answers what it read
                fd = self._master  # type: ignore[attr-defined]
                return fd < 0 or not select.select([fd], [], [], 0)[0]

        eventually(answered, timeout_s=2.0, what="the emulator to read all the driver sent")
        deadline = time.monotonic() + 2.0
        slave = self._slave  # type: ignore[attr-defined]  # the same input queue the driver reads
        while slave >= 0 and time.monotonic() < deadline and select.select([slave], [], [], QUIET_S)[0]:
            try:
                os.read(slave, 1 << 16)
            except OSError:
                return


class ScriptedMP285(Scripted, MP285Emulator):
    """The MP-285 emulator with scripted replies."""

    def refusal(self, valid: bytes) -> bytes:
        return b"4\r"  # bad command


class ScriptedZaber(Scripted, ZaberEmulator):
    """The Zaber emulator with scripted replies; ``commands`` records the lines it handled."""

    def _handle(self, raw: bytes) -> None:
        if self.script is not None:
            self.commands.append(raw)
        super()._handle(raw)

    def refusal(self, valid: bytes) -> bytes:
        """``@02 1 05 OK IDLE -- 0`` becomes ``@02 1 05 RJ IDLE -- BADDATA`` (checksummed
        again if it was)."""
        m = re.fullmatch(rb"@(\d\d \d(?: \d\d)?) OK (\w+ \S+) .*?(:[0-9A-F]{2})?(\r\n)", valid, re.DOTALL)
        if m is None:
            return valid
        body = f"{m[1].decode()} RJ {m[2].decode()} BADDATA"
        cc = f":{-sum(body.encode()) % 256:02X}" if m[3] else ""
        return f"@{body}{cc}\r\n".encode()


# ---------------------------------------------------------------------- running a call
@dataclass
class Ended:
    """How a call ended: ``value`` or ``error``, after ``seconds``."""

    seconds: float
    value: Any = None
    error: BaseException | None = None


def bounded(call: Callable[[], Any], limit_s: float) -> Ended:
    """Run ``call`` in a thread; fail the test if it is still running well past ``limit_s``."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = call()
        except BaseException as exc:
            box["error"] = exc

    worker = threading.Thread(target=run, name="fuzzed driver call", daemon=True)
    t0 = time.monotonic()
    worker.start()
    worker.join(limit_s + 5.0)
    seconds = time.monotonic() - t0
    if worker.is_alive():
        pytest.fail(f"hang: the call still runs after {seconds:.1f} s (its bound is {limit_s:.2f} s)")
    return Ended(seconds, box.get("value"), box.get("error"))


def check_ended(
    test: str, ended: Ended, limit_s: float, device: str, command_ok: Callable[[str], bool]
) -> str:
    """Within the bound; an error is a DeviceError (not a LimitError: every target is inside
    the limits) naming ``device`` and a command of this call. Returns the outcome's name."""
    exc = ended.error
    name = "ok" if exc is None else type(exc).__name__
    TALLY.record(test, name if exc is None or isinstance(exc, DeviceError) else f"BUG {name}")
    if exc is not None and not isinstance(exc, DeviceError):
        raise exc  # the bug itself, with its traceback
    assert ended.seconds <= limit_s + MARGIN_S, f"took {ended.seconds:.3f} s, bound {limit_s:.3f} s ({name})"
    if isinstance(exc, DeviceError):
        assert not isinstance(exc, LimitError), exc
        assert exc.device == device, exc
        assert command_ok(exc.command), f"{exc.command!r} is not a command of this call: {exc}"
        assert str(exc).startswith(f"device {device!r}: {exc.command}: "), exc
    return name


# ---------------------------------------------------------------------- MP-285
def open_patiently(dev: Any) -> None:
    """Open until it works: the short reply timeout fuzzing needs is for the fuzzed calls; on
    a loaded machine the emulator's thread can miss it while the rig is being set up."""
    failed: list[TransportError] = []

    def opened() -> bool:
        try:
            dev.open()
        except TransportError as exc:
            dev.close()
            failed.append(exc)
            return False
        return True

    eventually(opened, timeout_s=10, what=lambda: f"the device to open (last: {failed[-1]})")


def _ctx(name: str, devices: dict[str, object]) -> DeviceContext:
    return DeviceContext(name, devices, RealClock(), Path("."))


@dataclass
class MP285Rig:
    emu: ScriptedMP285
    dev: MP285
    sim: SimManipulator


@pytest.fixture
def mp285() -> Iterator[MP285Rig]:
    devices: dict[str, object] = {}
    devices["bench"] = SimBench(BenchParams(seed=2), _ctx("bench", devices))
    sim = SimManipulator(SimManipulatorParams(), _ctx("sim", devices))
    emu = ScriptedMP285(sim, time_scale=0.0)
    emu.start()
    params = MP285Params(port=emu.path, timeout_s=TIMEOUT_S, move_margin_s=MOVE_MARGIN_S)
    dev = MP285(params, _ctx("manipulator", devices))
    try:
        open_patiently(dev)
        yield MP285Rig(emu, dev, sim)
    finally:
        dev.stop()
        dev.close()
        emu.close()


def mp285_position_expected(sent: bytes) -> tuple[str, Any]:
    """What the driver must make of ``sent`` as the reply to ``c``: it reads exactly 13 bytes
    (x, y, z int32 LE and CR); two bytes that are an error reply are a refusal."""
    if len(sent) >= 13:
        return ("ok", parse_position(sent[:13])) if sent[12:13] == b"\r" else ("TransportError", None)
    return ("DeviceFault", None) if reply_error(sent) else ("TransportError", None)


def mp285_read_back_expected(sent: bytes) -> tuple[str, Any]:
    """What the driver must make of ``sent`` as the reply to the ``c`` after a move's CR. As
    :func:`mp285_position_expected`, except for a reply that is no position and begins with an
    interruption ('=' CR...): the ``c`` interrupted a move not yet ended, so the position must
    follow it, or be asked for again if nothing does, and the move be sent again if it is not
    there yet. The replies after the scripted ones are not mutated: "asked again" ends well."""
    if sent[12:13] == b"\r" or sent[:2] not in INTERRUPTED:
        return mp285_position_expected(sent)
    rest = sent[2:]
    if not rest or rest[12:13] == b"\r":
        return "asked again", None
    return "TransportError", None


def _is_error(name: str, expected: str) -> bool:
    return name == expected or (expected == "TransportError" and name == "ReplyTimeout")


@FUZZ
@given(script=scripts(MP285_NOISE, 1))
def test_mp285_position_read(mp285: MP285Rig, script: dict[int, Mutation]) -> None:
    mp285.emu.arm(script)
    try:
        ended = bounded(mp285.dev.position_um, TIMEOUT_S)
    finally:
        mp285.emu.settle()
        mp285.emu.disarm()
    sent = mp285.emu.sent[0][1] if mp285.emu.sent else b""
    name = check_ended(
        "test_mp285_position_read", ended, TIMEOUT_S, "manipulator", lambda c: c == "c (get position)"
    )
    want, steps = mp285_position_expected(sent)
    if want == "ok":
        assert name == "ok", f"the reply {sent!r} is a valid position, but: {ended.error}"
        assert ended.value == pytest.approx(tuple(s * STEP_UM for s in steps))
    else:
        assert _is_error(name, want), f"the reply {sent!r} should give {want}, got {name}: {ended.value}"


@FUZZ
@given(
    delta=st.tuples(*[st.sampled_from([0.0, 0.52, -7.0]) | st.floats(-50, 50) for _ in range(3)]),
    script=scripts(MP285_NOISE, 2),
)
def test_mp285_move(mp285: MP285Rig, delta: tuple[float, float, float], script: dict[int, Mutation]) -> None:
    start = mp285.dev.position_um()  # a clean read: the move starts from a true position
    target = tuple(a + d for a, d in zip(start, delta, strict=True))
    limit = math.dist(start, target) / mp285.dev.params.speed_um_per_s + MOVE_MARGIN_S + TIMEOUT_S
    mp285.emu.arm(script)
    try:
        ended = bounded(lambda: mp285.dev.move_to(target), limit)
    finally:
        mp285.emu.settle()
        mp285.emu.disarm()
    sent = [s for _, s in mp285.emu.sent]
    name = check_ended(
        "test_mp285_move",
        ended,
        limit,
        "manipulator",
        lambda c: c.startswith("m (move to ") or c == "c (get position)",
    )
    ack, back = [*sent, b"", b""][:2]
    if ack[:1] == b"\r" and len(ack) > PTY_CHUNK:
        want = name  # the ack's tail may still be arriving when the read-back's flush ends
    elif ack[:1] == b"\r":
        want, steps = mp285_read_back_expected(back)
        if want == "asked again":
            want = "ok"
        elif want == "ok":
            off = math.dist(steps, [round(v / STEP_UM) for v in target]) * STEP_UM
            want = "ok" if off <= mp285.dev.params.tolerance_um else "DeviceFault"
    elif len(ack) >= 2:
        want = "DeviceFault" if ack[1:2] == b"\r" else "TransportError"
    else:
        want = "TransportError"
    assert _is_error(name, want), f"replies {sent!r} should give {want}, got {name}: {ended.error}"
    if name == "ok":
        assert mp285.sim.position_um() == pytest.approx(target, abs=0.021)


# ---------------------------------------------------------------------- Zaber
@dataclass
class ZaberRig:
    emu: ScriptedZaber
    stage: ZaberFocusStage
    sim: SimFocusStage
    id: str


def _zaber(checksum: bool) -> Iterator[ZaberRig]:
    devices: dict[str, object] = {}
    for cls, name, params in ((SimBench, "bench", {}), (SimFocusStage, "sim_focus_L", {"camera": "L"})):
        dev = cls(cls.device_type.params(**params), _ctx(name, devices))  # type: ignore[attr-defined]
        dev.open()
        devices[name] = dev
    sim = devices["sim_focus_L"]
    assert isinstance(sim, SimFocusStage)
    emu = ScriptedZaber(checksums=checksum)
    emu.add_focus_stage(2, sim)
    emu.start()
    params = ZaberFocusStageParams(
        port=emu.path,
        device=2,
        timeout_s=TIMEOUT_S,
        limits_um=(-100.0, 100.0),
        margin_s=MOVE_MARGIN_S,
        speed_um_per_s=ZABER_SPEED,
        checksum=checksum,
    )
    stage = ZaberFocusStage(params, _ctx("focus_L", devices))
    try:
        open_patiently(stage)
        yield ZaberRig(emu, stage, sim, "checksummed" if checksum else "plain")
    finally:
        stage.close()
        emu.close()


@pytest.fixture(params=[False, True], ids=["plain", "checksummed"])
def zaber(request: pytest.FixtureRequest) -> Iterator[ZaberRig]:
    yield from _zaber(request.param)


@pytest.fixture
def zaber_plain() -> Iterator[ZaberRig]:
    yield from _zaber(False)


def zaber_expected(sent: bytes, mid: int) -> tuple[str, int | None]:
    """What the driver must make of ``sent`` as the reply to ``/2 1 MID get pos``: it reads
    lines up to LF (4096 bytes at most each); skips blank lines, info and alert lines, replies
    for another device or axis and replies with another id; the first reply that is for it
    counts (RJ: a refusal; OK: its data, an integer); a line that does not parse is an error."""
    rest = sent
    while True:
        end = rest.find(b"\n")
        if end < 0 or end >= 4096:
            return "TransportError", None
        line, rest = rest[: end + 1], rest[end + 1 :]
        if not line.strip():
            continue
        try:
            reply = parse_reply(line)
        except ValueError:
            return "TransportError", None
        if reply.kind != "@" or (reply.address, reply.axis, reply.message_id) != (2, 1, mid):
            continue
        if reply.status == "RJ":
            return "DeviceFault", None
        try:
            return "ok", int(reply.data)
        except ValueError:
            return "TransportError", None


def _message_id(commands: list[bytes]) -> int:
    m = re.fullmatch(rb"/2 1 (\d+) get pos(:[0-9A-F]{2})?", commands[-1].strip())
    assert m, commands
    return int(m[1])


@FUZZ
@given(script=scripts(ZABER_NOISE, 1))
def test_zaber_position_read(zaber: ZaberRig, script: dict[int, Mutation]) -> None:
    zaber.emu.arm(script)
    try:
        ended = bounded(zaber.stage.position_um, TIMEOUT_S)
    finally:
        zaber.emu.settle()
        zaber.emu.disarm()
    sent = zaber.emu.sent[0][1] if zaber.emu.sent else b""
    mid = _message_id(zaber.emu.commands)
    test = f"test_zaber_position_read[{zaber.id}]"
    name = check_ended(test, ended, TIMEOUT_S, "focus_L", lambda c: c == "/2 1 get pos")
    want, steps = zaber_expected(sent, mid)
    if want == "ok":
        assert name == "ok", f"the reply {sent!r} holds the position, but: {ended.error}"
        assert ended.value == pytest.approx(steps * DEFAULT_UM_PER_STEP)
    else:
        assert _is_error(name, want), f"the reply {sent!r} should give {want}, got {name}: {ended.value}"


@FUZZ
@given(
    target=st.sampled_from([0.0, 10.0, -49.8]) | st.floats(-50, 50),
    script=scripts(ZABER_NOISE, 6),
)
def test_zaber_move(zaber_plain: ZaberRig, target: float, script: dict[int, Mutation]) -> None:
    rig = zaber_plain
    steps = round(target / DEFAULT_UM_PER_STEP)
    travel = abs(rig.sim.position_um() - target)
    # get pos, move abs, the polls until the bound and one more, warnings, get pos
    limit = 5 * TIMEOUT_S + travel / ZABER_SPEED + MOVE_MARGIN_S
    rig.emu.arm(script)
    try:
        ended = bounded(lambda: rig.stage.move_to(target), limit)
    finally:
        rig.emu.settle()
        rig.emu.disarm()
    labels = {"/2 1 get pos", f"/2 1 move abs {steps}", "/2 1", "/2 1 warnings"}
    name = check_ended("test_zaber_move", ended, limit, "focus_L", labels.__contains__)
    if name == "ok":
        assert rig.sim.position_um() == pytest.approx(steps * DEFAULT_UM_PER_STEP, abs=1e-9)
        assert rig.stage.position_um() == pytest.approx(steps * DEFAULT_UM_PER_STEP, abs=1e-9)
    else:
        assert isinstance(ended.error, DeviceFault | TransportError)
