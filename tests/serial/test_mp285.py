"""The Sutter MP-285 driver against its emulator, over real pseudo-terminals.

The emulator moves a real simulated manipulator, so a move's effect is checked on the bench;
every fault the MP-285 can show (docs/hardware.md) is injected and must give a DeviceError that names the
device, the command and the bytes that came back, within the bounded wait.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from pathlib import Path

import pytest
from support import eventually

from microalign.devices.serial.emulators.mp285 import MP285Emulator
from microalign.devices.serial.emulators.pty import Fault, parse_fault
from microalign.devices.serial.mp285 import (
    MP285,
    STEP_UM,
    MP285Params,
    encode_move,
    encode_velocity,
    parse_position,
    parse_status,
    reply_error,
    steps_to_um,
    um_to_steps,
)
from microalign.devices.serial.transport import ReplyTimeout, SerialLink
from microalign.devices.sim.params import BenchParams
from microalign.devices.sim.plugins import SimBench, SimManipulator, SimManipulatorParams
from microalign.engine._core.clock import RealClock
from microalign.engine._core.context import DeviceContext
from microalign.engine._core.errors import DeviceFault, LimitError, TransportError

# ---------------------------------------------------------------------- the wire, pure


def test_a_move_is_m_three_little_endian_int32_and_cr() -> None:
    data = encode_move((1, -2, 13))
    assert len(data) == 14
    assert data[:1] == b"m" and data[-1:] == b"\r"
    assert struct.unpack("<3i", data[1:13]) == (1, -2, 13)
    assert b"\r" in data[1:13]  # 13 = 0x0D: the payload may hold a CR, so replies are read by length


def test_position_replies_round_trip_even_when_the_payload_holds_cr() -> None:
    for steps in [(0, 0, 0), (13, 13 * 256, -13), (2**31 - 1, -(2**31), 25)]:
        assert parse_position(struct.pack("<3i", *steps) + b"\r") == steps


def test_micrometres_and_microsteps() -> None:
    assert um_to_steps((1.0, -0.04, 12_500.0)) == (25, -1, 312_500)
    assert steps_to_um((25, -1, 0)) == pytest.approx((1.0, -0.04, 0.0))


def test_velocity_word_carries_the_resolution_in_bit_15() -> None:
    assert encode_velocity(1000, fine=False) == b"V" + struct.pack("<H", 1000) + b"\r"
    assert encode_velocity(1000, fine=True)[1:3] == struct.pack("<H", 1000 | 0x8000)
    for bad in (0, 0x8000, -5):
        with pytest.raises(ValueError, match=r"outside 1\.\.32767"):
            encode_velocity(bad, fine=False)


def test_status_block_offsets() -> None:
    block = bytearray(32)
    struct.pack_into("<4H", block, 24, 25, 1, 0x8000 | 700, 0x0201)
    status = parse_status(bytes(block) + b"\r")
    assert (status.step_div, status.step_mul, status.speed_um_per_s, status.fine, status.version) == (
        25,
        1,
        700,
        True,
        0x0201,
    )


@pytest.mark.parametrize(
    ("reply", "meaning"),
    [
        (b"0\r", "serial over-run"),
        (b"4\r", "bad command"),
        (b"8\r", "move interrupted"),
        (b"=\r", "interrupted"),
    ],
)
def test_error_replies_are_recognised(reply: bytes, meaning: str) -> None:
    assert meaning in (reply_error(reply) or "")


BAD_REPLIES = [
    (b"", "expected 13 bytes, got 0"),
    (b"\r", "expected 13 bytes, got 1"),
    (b"\x00" * 12, "expected 13 bytes, got 12"),
    (b"\x00" * 13, "does not end in CR"),
    (b"\x00" * 14, "expected 13 bytes, got 14"),
    (b"4\r", "expected 13 bytes, got 2"),
    (b"\xff" * 12 + b"\n", "does not end in CR"),
]


@pytest.mark.parametrize(("reply", "message"), BAD_REPLIES)
def test_malformed_position_replies_are_refused(reply: bytes, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_position(reply)


def test_non_error_replies_are_not_taken_for_errors() -> None:
    for reply in (b"\r", b"A\r", b"44\r", b"4", b"\x00\r"):
        assert reply_error(reply) is None


def test_fault_specs_parse() -> None:
    assert parse_fault("silent@m*2") == Fault("silent", "m", 2)
    assert parse_fault("error") == Fault("error", None, 1)
    for bad in ("nonsense", "silent@m*x", "silent@m*0"):
        with pytest.raises(ValueError):
            parse_fault(bad)


# ---------------------------------------------------------------------- driver and emulator


class Bench:
    """A simulated manipulator behind an MP-285 emulator, and drivers opened on it."""

    def __init__(self) -> None:
        self.devices: dict[str, object] = {}
        self.devices["bench"] = SimBench(BenchParams(seed=2), self.ctx("bench"))
        self.sim = SimManipulator(SimManipulatorParams(), self.ctx("sim"))
        self.emulators: list[MP285Emulator] = []
        self.drivers: list[MP285] = []

    def ctx(self, name: str) -> DeviceContext:
        return DeviceContext(name, self.devices, RealClock(), Path("."))

    def emulator(self, *faults: Fault, time_scale: float = 0.0) -> MP285Emulator:
        emu = MP285Emulator(self.sim, faults=list(faults), time_scale=time_scale).start()
        self.emulators.append(emu)
        return emu

    def driver(self, emu: MP285Emulator, open_: bool = True, **params: object) -> MP285:
        base: dict[str, object] = {"port": emu.path, "timeout_s": 0.3, "move_margin_s": 0.3}
        dev = MP285(MP285Params.model_validate(base | params), self.ctx("manipulator"))
        self.drivers.append(dev)
        if open_:
            dev.open()
        return dev

    def close(self) -> None:
        for dev in self.drivers:
            dev.stop()
            dev.close()
        for emu in self.emulators:
            emu.close()


@pytest.fixture
def bench():
    b = Bench()
    try:
        yield b
    finally:
        b.close()


def test_open_reads_the_status_and_position(bench: Bench) -> None:
    emu = bench.emulator()
    dev = bench.driver(emu)
    assert dev.status is not None and dev.status.step_div == 25
    assert dev.position_um() == pytest.approx(bench.sim.position_um(), abs=0.02)
    sent = b"".join(emu.received)
    assert sent.startswith(b"a\rs\rV" + struct.pack("<H", 1000) + b"\rc\r")


def test_a_move_moves_the_bench_and_is_read_back(bench: Bench) -> None:
    emu = bench.emulator()
    dev = bench.driver(emu)
    x, y, z = dev.position_um()
    dev.move_to((x + 0.52, y - 7.0, z + 100.0))  # 0.52 um = 13 microsteps: a CR in the payload
    assert bench.sim.position_um() == pytest.approx((x + 0.52, y - 7.0, z + 100.0), abs=0.021)
    assert dev.position_um() == pytest.approx((x + 0.52, y - 7.0, z + 100.0), abs=0.021)
    dev.move_by((-0.52, 7.0, -100.0))
    assert bench.sim.position_um() == pytest.approx((x, y, z), abs=0.021)


def test_a_move_waits_for_the_controllers_cr(bench: Bench) -> None:
    emu = bench.emulator(time_scale=1.0)  # 1000 um/s, as the driver set with V
    dev = bench.driver(emu, move_margin_s=1.0)
    t0 = time.monotonic()
    dev.move_by((200.0, 0.0, 0.0))
    assert 0.19 <= time.monotonic() - t0 < 1.0


def test_a_move_outside_the_limits_is_refused_before_anything_is_sent(bench: Bench) -> None:
    emu = bench.emulator()
    dev = bench.driver(emu, limits_um=[[-100, 100], [-100, 100], [0, 500]])
    before = list(emu.received)
    with pytest.raises(
        LimitError, match=r"device 'manipulator': m \(move to .*\): x = 150 um is outside \[-100, 100\]"
    ):
        dev.move_to((150.0, 0.0, 100.0))
    assert emu.received == before


def test_stale_bytes_are_flushed_before_the_next_command(
    bench: Bench, caplog: pytest.LogCaptureFixture
) -> None:
    emu = bench.emulator()
    dev = bench.driver(emu)
    emu.faults.append(Fault("stale", "c"))
    dev.position_um()  # answered right, and a second copy of the reply waits in the buffer
    eventually(lambda: emu.unread() == 13, timeout_s=5, what="the stale copy in the driver's buffer")
    with caplog.at_level(logging.WARNING, logger="microalign.devices.serial"):
        dev.move_by((1.0, 0.0, 0.0))
    assert "discarded 13 stale byte(s)" in caplog.text


# ---------------------------------------------------------------------- faults

FAULTS = [
    # (fault, command, error class, message, reply shown)
    ("silent", "c", TransportError, r"c \(get position\): no reply within 0.3 s$", None),
    (
        "short",
        "c",
        ReplyTimeout,
        r"c \(get position\): no complete reply within 0.3 s: got 6 of 13 bytes "
        r"\(controller slow or disconnected\?\) \(got b'",
        "6 bytes",
    ),
    (
        "garbled",
        "c",
        TransportError,
        r"c \(get position\): garbled position reply: the reply does not end in CR \(reset the controller\?\) \(got b'\\xa5",
        "13 bytes",
    ),
    (
        "late",
        "c",
        TransportError,
        r"c \(get position\): garbled position reply: the reply does not end in CR .* \(got b'\\xff",
        "13 bytes",
    ),
    (
        "error",
        "m",
        DeviceFault,
        r"m \(move to .*\): the controller replied error '4' \(bad command\) \(got b'4\\r'\)",
        "b'4\\r'",
    ),
    (
        "interrupt",
        "m",
        DeviceFault,
        r"m \(move to .*\): the controller replied error '=' \(move interrupted\) \(got b'=\\r'\)",
        "b'=\\r'",
    ),
    (
        "stall",
        "m",
        TransportError,
        r"m \(move to .*\): the move did not finish within 0.6 s \(stalled\?",
        None,
    ),
    (
        "hangup",
        "m",
        TransportError,
        r"m \(move to .*\): the port closed \(.*\); is the device still connected\?",
        None,
    ),
]


@pytest.mark.parametrize(("kind", "on", "error", "message", "shown"), FAULTS, ids=[f[0] for f in FAULTS])
def test_each_fault_gives_a_device_error_naming_device_command_and_reply(
    bench: Bench, kind: str, on: str, error: type[Exception], message: str, shown: str | None
) -> None:
    emu = bench.emulator(time_scale=1.0)
    dev = bench.driver(emu)
    emu.faults.append(Fault(kind, on))
    start = bench.sim.position_um()
    t0 = time.monotonic()
    with pytest.raises(error, match=r"^device 'manipulator': " + message) as info:
        if on == "c":
            dev.position_um()
        else:
            dev.move_by((300.0, 0.0, 0.0))  # 0.3 s at 1000 um/s: the wait is 0.6 s
    assert time.monotonic() - t0 < 1.5  # every wait is bounded
    exc = info.value
    assert exc.device == "manipulator"  # type: ignore[attr-defined]
    if shown is None:
        assert exc.reply is None  # type: ignore[attr-defined]
    if kind in ("error", "silent", "short", "garbled", "late"):
        assert bench.sim.position_um() == pytest.approx(start, abs=0.021)  # nothing moved
    if kind in ("interrupt", "hangup"):  # stopped half-way
        assert start[0] + 50 < bench.sim.position_um()[0] < start[0] + 250


def test_a_silent_controller_fails_open_within_the_timeout(bench: Bench) -> None:
    emu = bench.emulator(Fault("silent", "a"))
    t0 = time.monotonic()
    with pytest.raises(
        TransportError, match=r"^device 'manipulator': a \(absolute mode\): no reply within 0.3 s$"
    ):
        bench.driver(emu)
    assert time.monotonic() - t0 < 1.0


def test_the_driver_recovers_after_a_fault(bench: Bench) -> None:
    emu = bench.emulator(Fault("late", "c"))
    dev = bench.driver(emu, open_=False)
    with pytest.raises(TransportError):
        dev.open()
    dev.open()  # the stray byte is gone with the flush; the controller answers again
    dev.move_by((5.0, 0.0, 0.0))


def test_the_port_cannot_be_opened_twice(bench: Bench) -> None:
    emu = bench.emulator()
    bench.driver(emu)
    other = MP285(MP285Params(port=emu.path), bench.ctx("second"))
    with pytest.raises(TransportError, match=r"^device 'second': open /dev/pts/\d+: the port is in use"):
        other.open()
    link = SerialLink("third", emu.path, baudrate=9600, timeout_s=0.1)
    with pytest.raises(TransportError, match="in use"):
        link.open()


def test_a_missing_port_is_named() -> None:
    dev = MP285(MP285Params(port="/dev/ttyNOPE9"), DeviceContext("m", {}, RealClock(), Path(".")))
    with pytest.raises(TransportError, match=r"^device 'm': open /dev/ttyNOPE9: no such serial port$"):
        dev.open()


def test_stop_interrupts_a_move_in_progress(bench: Bench) -> None:
    emu = bench.emulator(time_scale=1.0)
    dev = bench.driver(emu, move_margin_s=1.0)
    start = bench.sim.position_um()
    errors: list[Exception] = []

    def move() -> None:
        try:
            dev.move_by((1000.0, 0.0, 0.0))  # one second
        except Exception as exc:
            errors.append(exc)

    mover = threading.Thread(target=move)
    mover.start()
    eventually(
        lambda: emu.position_steps()[0] >= um_to_steps(start)[0] + 300 / STEP_UM,
        timeout_s=5,
        what="the move to have travelled 300 um",
    )
    dev.stop()  # the interrupt byte goes out while the move holds the lock
    mover.join(timeout=3)
    assert emu.interrupts == 1
    assert start[0] + 200 < bench.sim.position_um()[0] < start[0] + 600
    # the move's own wait either saw '=' CR or lost it to stop()'s drain: never a silent success
    assert not errors or isinstance(errors[0], (DeviceFault, TransportError))


class DropsTheInterruptingCommand(MP285Emulator):
    """An MP-285 that, interrupted by a command, answers the interruption and drops the command
    (the manuals do not say whether the controller then carries it out)."""

    def feed(self, data: bytes) -> None:
        if self.move is not None and data[:1] != b"\x03":
            self._interrupt(time.monotonic())
            return
        super().feed(data)


@pytest.mark.parametrize("emulator", [MP285Emulator, DropsTheInterruptingCommand], ids=["runs", "drops"])
def test_a_stray_cr_during_a_move_neither_ends_it_nor_garbles_the_read_back(
    bench: Bench, emulator: type[MP285Emulator], caplog: pytest.LogCaptureFixture
) -> None:
    """Line noise can be a CR: the read-back after it interrupts the move (any byte does), the
    controller's '=' CR says the move had not ended, and the driver sends it again."""
    emu = emulator(bench.sim, time_scale=1.0).start()
    bench.emulators.append(emu)
    dev = bench.driver(emu, move_margin_s=1.0)
    x, y, z = dev.position_um()
    target = (x + 300.0, y, z)  # 0.3 s at 1000 um/s: the driver waits 1.3 s at most
    errors: list[Exception] = []

    def move() -> None:
        try:
            dev.move_to(target)
        except Exception as exc:
            errors.append(exc)

    mover = threading.Thread(target=move)
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="microalign.devices.serial.mp285"):
        mover.start()
        eventually(lambda: emu.move is not None, timeout_s=5, what="the move to be under way")
        emu.send(b"\r")  # the stray byte, on the wire the driver reads
        mover.join(timeout=5)
    assert not mover.is_alive() and not errors, errors
    assert time.monotonic() - t0 < 1.3 + 0.5
    assert emu.interrupts == 1  # the read-back caught the move under way; it was sent again
    assert b"".join(emu.received).count(encode_move(um_to_steps(target))) == 2
    assert bench.sim.position_um() == pytest.approx(target, abs=0.021)
    assert "a CR came before the move had ended" in caplog.text


def test_an_unknown_command_gets_error_4(bench: Bench) -> None:
    emu = bench.emulator()
    link = SerialLink("raw", emu.path, baudrate=9600, timeout_s=0.3)
    link.open()
    try:
        link.write(b"Q\r", "Q")
        assert link.read_until(b"\r", "Q") == b"4\r"
        link.write(b"\x03", "interrupt")  # idle: a lone CR
        assert link.read_until(b"\r", "interrupt") == b"\r"
    finally:
        link.close()


def test_reset_restores_the_controller_after_a_garbled_exchange(bench: Bench) -> None:
    emu = bench.emulator()
    dev = bench.driver(emu)
    emu.faults.append(Fault("garbled", "c"))
    with pytest.raises(TransportError, match="reset the controller"):
        dev.position_um()
    dev.reset(settle_s=0.05)
    assert b"r\r" in b"".join(emu.received)
    assert dev.position_um() == pytest.approx(bench.sim.position_um(), abs=0.021)
