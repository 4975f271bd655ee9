"""Zaber ASCII: the pure wire functions, and the drivers against the emulator on real
pseudo-terminals (no mocks of pyserial), backed by the simulated bench; one test per fault."""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError
from support import eventually

from microalign.devices.serial.emulate import EmulatorOptions, start_zaber
from microalign.devices.serial.emulators.pty import Fault
from microalign.devices.serial.emulators.zaber import (
    DEFAULT_CYCLE_DIST,
    DEFAULT_DEG_PER_STEP,
    DEFAULT_UM_PER_STEP,
    ZaberEmulator,
    bench_emulator,
)
from microalign.devices.serial.transport import ReplyTimeout, SerialLink
from microalign.devices.serial.zaber import (
    FLAG_MEANINGS,
    Reply,
    ZaberAxis,
    ZaberFocusStage,
    ZaberFocusStageParams,
    ZaberPlatform,
    ZaberPlatformParams,
    checksum,
    emulate_focus_stage,
    emulate_platform,
    encode_command,
    parse_reply,
)
from microalign.devices.sim.plugins import SimBench, SimFocusStage, SimPlatform
from microalign.engine._core.clock import RealClock
from microalign.engine._core.context import DeviceContext, EmulationContext
from microalign.engine._core.errors import DeviceFault, LimitError, TransportError
from microalign.engine.protocols import FocusStage, Platform

TIMEOUT_S = 0.3
MARGIN_S = 0.35
"""How much longer than its reply timeout a failing call may take (scheduling, the pty)."""


def _cc(body: str) -> str:
    """The checksum, computed here independently of the driver."""
    return f"{(-sum(body.encode('ascii'))) % 256:02X}"


# ---------------------------------------------------------------------- pure: checksum, encode
def test_checksum_matches_the_known_vector() -> None:
    assert checksum("1 1 move abs 1000") == "70"
    assert (sum(b"1 1 move abs 1000") + 0x70) % 256 == 0
    assert encode_command(1, 1, "move abs 1000", checksum=True) == b"/1 1 move abs 1000:70\n"


@given(st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=80))
def test_checksum_makes_the_byte_sum_zero(body: str) -> None:
    cc = checksum(body)
    assert re.fullmatch(r"[0-9A-F]{2}", cc)
    assert (sum(body.encode("ascii")) + int(cc, 16)) % 256 == 0


@dataclass(frozen=True)
class EncodeCase:
    id: str
    args: tuple[Any, ...]
    want: bytes


ENCODE = [
    EncodeCase("status-poll", (1, 1, ""), b"/1 1\n"),
    EncodeCase("with-id", (2, 1, "get pos", 7), b"/2 1 7 get pos\n"),
    EncodeCase("poll-with-id", (3, 1, "", 0), b"/3 1 0\n"),
    EncodeCase("broadcast", (0, 0, "stop"), b"/0 0 stop\n"),
    EncodeCase("stripped", (1, 2, "  home "), b"/1 2 home\n"),
    EncodeCase(
        "id-and-checksum",
        (1, 2, "move abs -5", 99, True),
        f"/1 2 99 move abs -5:{_cc('1 2 99 move abs -5')}\n".encode(),
    ),
]


@pytest.mark.parametrize("case", ENCODE, ids=[c.id for c in ENCODE])
def test_encode_command(case: EncodeCase) -> None:
    assert encode_command(*case.args) == case.want


BAD_ENCODE: list[tuple[str, tuple[Any, ...]]] = [
    ("address-100", (100, 1, "home")),
    ("address-negative", (-1, 1, "home")),
    ("axis-10", (1, 10, "home")),
    ("id-100", (1, 1, "home", 100)),
    ("id-negative", (1, 1, "home", -1)),
    ("newline", (1, 1, "move abs 1\n/1 1 home")),
    ("colon", (1, 1, "get pos:12")),
    ("slash", (1, 1, "/1 1 home")),
    ("backslash", (1, 1, "get pos\\")),
    ("digit-first", (1, 1, "5 move abs 1")),
    ("non-ascii", (1, 1, "move abs 1µ")),
]


@pytest.mark.parametrize(("name", "args"), BAD_ENCODE, ids=[n for n, _ in BAD_ENCODE])
def test_encode_command_refuses(name: str, args: tuple[Any, ...]) -> None:
    with pytest.raises(ValueError, match=r"\S"):
        encode_command(*args)


# ---------------------------------------------------------------------- pure: parse
@dataclass(frozen=True)
class ParseCase:
    id: str
    line: bytes
    want: Reply


def _reply(
    address: int,
    axis: int,
    data: str = "0",
    *,
    mid: int | None = None,
    status: str = "OK",
    busy: bool = False,
    flag: str = "--",
    kind: str = "@",
    continued: bool = False,
) -> Reply:
    return Reply(kind, address, axis, mid, status, busy, flag, data, continued)  # type: ignore[arg-type]


GOOD = [
    ParseCase("idle", b"@01 1 OK IDLE -- 0\r\n", _reply(1, 1)),
    ParseCase("message-id", b"@02 1 05 OK BUSY -- 0\r\n", _reply(2, 1, mid=5, busy=True)),
    ParseCase("id-zero", b"@02 1 00 OK IDLE -- 0\r\n", _reply(2, 1, mid=0)),
    ParseCase("rejected", b"@01 1 RJ IDLE -- BADCOMMAND\r\n", _reply(1, 1, "BADCOMMAND", status="RJ")),
    ParseCase("fault-flag", b"@03 2 OK IDLE FS 1234\r\n", _reply(3, 2, "1234", flag="FS")),
    ParseCase("device-words", b"@01 0 OK IDLE WR 100 -200\r\n", _reply(1, 0, "100 -200", flag="WR")),
    ParseCase("lf-only", b"@01 1 OK IDLE -- 0\n", _reply(1, 1)),
    ParseCase("no-terminator", b"@01 1 OK IDLE -- 0", _reply(1, 1)),
    ParseCase("no-data", b"@01 1 OK IDLE --\r\n", _reply(1, 1, "")),
    ParseCase("checksum", f"@01 1 OK IDLE -- 0:{_cc('01 1 OK IDLE -- 0')}\r\n".encode(), _reply(1, 1)),
    ParseCase(
        "checksum-and-id",
        f"@01 2 12 OK IDLE -- 12:{_cc('01 2 12 OK IDLE -- 12')}\r\n".encode(),
        _reply(1, 2, "12", mid=12),
    ),
    ParseCase("info", b"#01 0 COMMAND USAGE\r\n", _reply(1, 0, "COMMAND USAGE", kind="#", status="")),
    ParseCase("alert", b"!01 1 IDLE --\r\n", _reply(1, 1, "", kind="!", status="")),
    ParseCase("alert-flag", b"!02 1 IDLE FS\r\n", _reply(2, 1, "", kind="!", status="", flag="FS")),
    ParseCase("continued", b"@01 0 OK IDLE -- part one\\\r\n", _reply(1, 0, "part one", continued=True)),
    ParseCase(
        "continued-checksum",
        f"#01 0 cont more\\:{_cc('01 0 cont more' + chr(92))}\r\n".encode(),
        _reply(1, 0, "cont more", kind="#", status="", continued=True),
    ),
]


@pytest.mark.parametrize("case", GOOD, ids=[c.id for c in GOOD])
def test_parse_reply(case: ParseCase) -> None:
    assert parse_reply(case.line) == case.want


BAD_LINES: list[tuple[str, bytes]] = [
    ("empty", b""),
    ("crlf-only", b"\r\n"),
    ("no-type", b"01 1 OK IDLE -- 0\r\n"),
    ("command-echo", b"/01 1 OK IDLE -- 0\r\n"),
    ("type-only", b"@\r\n"),
    ("no-axis", b"@01\r\n"),
    ("space-after-type", b"@ 01 1 OK IDLE -- 0\r\n"),
    ("address-3-digits", b"@001 1 OK IDLE -- 0\r\n"),
    ("address-1-digit", b"@1 1 OK IDLE -- 0\r\n"),
    ("address-00", b"@00 1 OK IDLE -- 0\r\n"),
    ("address-letters", b"@0A 1 OK IDLE -- 0\r\n"),
    ("axis-2-digits", b"@01 11 OK IDLE -- 0\r\n"),
    ("axis-letter", b"@01 x OK IDLE -- 0\r\n"),
    ("no-status", b"@01 1\r\n"),
    ("status-bad", b"@01 1 KO IDLE -- 0\r\n"),
    ("status-lowercase", b"@01 1 ok IDLE -- 0\r\n"),
    ("id-3-digits", b"@01 1 123 OK IDLE -- 0\r\n"),
    ("id-without-status", b"@01 1 05 IDLE -- 0\r\n"),
    ("no-busy-no-flag", b"@01 1 OK\r\n"),
    ("no-flag", b"@01 1 OK IDLE\r\n"),
    ("busy-bad", b"@01 1 OK WAIT -- 0\r\n"),
    ("flag-3-dashes", b"@01 1 OK IDLE --- 0\r\n"),
    ("flag-lowercase", b"@01 1 OK IDLE fs 0\r\n"),
    ("flag-letter", b"@01 1 OK IDLE XX 0\r\n"),
    ("checksum-wrong", b"@01 1 OK IDLE -- 0:00\r\n"),
    ("checksum-lowercase", b"@01 1 OK IDLE -- 0:8c\r\n"),
    ("checksum-1-digit", b"@01 1 OK IDLE -- 0:7\r\n"),
    ("checksum-not-hex", b"@01 1 OK IDLE -- 0:ZZ\r\n"),
    ("checksum-empty", b"@01 1 OK IDLE -- 0:\r\n"),
    ("late-byte", b"\xff@01 1 OK IDLE -- 0\r\n"),
    ("garbled", bytes((0xA5 ^ i) & 0xFF or 0x7E for i in range(20)) + b"\r\n"),
    ("nul-inside", b"@01 1 OK\x00 IDLE -- 0\r\n"),
    ("tab-inside", b"@01\t1 OK IDLE -- 0\r\n"),
    ("cr-inside", b"@01 1 OK\rIDLE -- 0\r\n"),
    ("two-lines", b"@01 1 OK IDLE -- 0\r\n@01 1 OK IDLE -- 0\r\n"),
    ("half-reply", b"@01 1 OK ID"),
    ("utf8-data", "@01 1 OK IDLE -- 5µm\r\n".encode()),
    ("alert-no-flag", b"!01 1 IDLE\r\n"),
    ("alert-status", b"!01 1 OK --\r\n"),
    ("info-no-axis", b"#01\r\n"),
]


@pytest.mark.parametrize(("name", "line"), BAD_LINES, ids=[n for n, _ in BAD_LINES])
def test_parse_reply_refuses_malformed_lines(name: str, line: bytes) -> None:
    with pytest.raises(ValueError, match=r"\w{4}"):
        parse_reply(line)


def test_the_malformed_table_has_forty_lines() -> None:
    assert len(BAD_LINES) == 40  # the count reported with this module


@given(st.binary(max_size=64))
def test_parse_reply_raises_only_value_error(line: bytes) -> None:
    try:
        reply = parse_reply(line)
    except ValueError:
        return
    assert reply.kind in "@#!"


FLAGS = ["--", *FLAG_MEANINGS]


@given(
    address=st.integers(1, 99),
    axis=st.integers(0, 9),
    mid=st.none() | st.integers(0, 99),
    status=st.sampled_from(["OK", "RJ"]),
    busy=st.booleans(),
    flag=st.sampled_from(FLAGS),
    data=st.lists(st.text("ABCXYZabcz0123456789.-", min_size=1, max_size=8), max_size=3),
    with_cc=st.booleans(),
)
def test_parse_reply_round_trips_what_a_device_sends(
    address: int,
    axis: int,
    mid: int | None,
    status: str,
    busy: bool,
    flag: str,
    data: list[str],
    with_cc: bool,
) -> None:
    body = f"{address:02d} {axis}" + ("" if mid is None else f" {mid:02d}")
    body += f" {status} {'BUSY' if busy else 'IDLE'} {flag} {' '.join(data)}".rstrip()
    line = f"@{body}" + (f":{_cc(body)}" if with_cc else "") + "\r\n"
    want = Reply("@", address, axis, mid, status, busy, flag, " ".join(data))
    assert parse_reply(line.encode()) == want


# ---------------------------------------------------------------------- fixtures
def _ctx(name: str, devices: dict[str, object] | None = None) -> DeviceContext:
    return DeviceContext(name, {} if devices is None else devices, RealClock(), Path("."))


@dataclass
class Sim:
    focus: dict[str, SimFocusStage]
    platform: SimPlatform


@pytest.fixture
def sim() -> Sim:
    devices: dict[str, object] = {}

    def make(cls: type, name: str, **params: Any) -> Any:
        dev = cls(cls.device_type.params(**params), _ctx(name, devices))
        dev.open()
        devices[name] = dev
        return dev

    make(SimBench, "bench")
    focus = {c: make(SimFocusStage, f"sim_focus_{c}", camera=c) for c in "LR"}
    return Sim(focus, make(SimPlatform, "sim_platform"))


class Chains:
    """Emulators started for one test; all closed at its end."""

    def __init__(self, sim: Sim) -> None:
        self.sim = sim
        self.made: list[ZaberEmulator] = []

    def start(self, **options: Any) -> ZaberEmulator:
        """The standard bench chain: platform = 1, focus L = 2, focus R = 3."""
        emu = bench_emulator(self.sim.platform, {2: self.sim.focus["L"], 3: self.sim.focus["R"]}, **options)
        return self.adopt(emu)

    def adopt(self, emu: ZaberEmulator) -> ZaberEmulator:
        self.made.append(emu)
        emu.start()
        return emu


@pytest.fixture
def chain(sim: Sim) -> Iterator[Chains]:
    chains = Chains(sim)
    try:
        yield chains
    finally:
        for emu in chains.made:
            emu.close()


Opener = Callable[..., Any]


@pytest.fixture
def devices(chain: Chains) -> Iterator[Opener]:
    """Build and open a driver the way the engine does; every one is closed (before the
    emulators: this fixture depends on ``chain``)."""
    made: list[Any] = []

    def open_(cls: type, name: str, **params: Any) -> Any:
        dev = cls(cls.device_type.params(**params), _ctx(name))
        made.append(dev)
        dev.open()
        return dev

    try:
        yield open_
    finally:
        for dev in reversed(made):
            dev.close()


@pytest.fixture
def raw(chain: Chains) -> Iterator[Callable[[str], SerialLink]]:
    """A bare SerialLink on an emulator's port (closed at the end)."""
    links: list[SerialLink] = []

    def open_(path: str) -> SerialLink:
        link = SerialLink("raw", path, baudrate=115200, timeout_s=TIMEOUT_S)
        links.append(link)
        link.open()
        return link

    try:
        yield open_
    finally:
        for link in links:
            link.close()


def focus_L(devices: Opener, emu: ZaberEmulator, **params: Any) -> ZaberFocusStage:
    params = {"port": emu.path, "device": 2, "timeout_s": TIMEOUT_S, **params}
    dev: ZaberFocusStage = devices(ZaberFocusStage, "focus_L", **params)
    return dev


def wire(emu: ZaberEmulator) -> list[str]:
    """The command lines the emulator received, message ids removed: ``/2 1 get pos``."""
    text = b"".join(emu.received).decode("ascii", "replace")
    out = []
    for line in re.split(r"[\r\n]+", text):
        m = re.fullmatch(r"/(\d+) (\d) \d+ ?(.*)", line)
        if m:
            out.append(f"/{m[1]} {m[2]} {m[3]}".rstrip())
    return out


def names_everything(exc: BaseException, *parts: str) -> None:
    text = str(exc)
    for part in parts:
        assert part in text, f"{part!r} not in {text!r}"


# ---------------------------------------------------------------------- round trips
def test_focus_stage_moves_reads_back_and_maps_units(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = ZaberEmulator()
    emu.add_focus_stage(2, sim.focus["L"], um_per_step=0.5, offset_um=100.0)
    chain.adopt(emu)
    stage = focus_L(devices, emu, um_per_step=0.5, offset_um=100.0, limits_um=(-1000.0, 1000.0))
    assert isinstance(stage, FocusStage)
    assert stage.position_um() == pytest.approx(0.0)  # the fake sits at 0 um = device -200
    stage.move_to(110.0)
    assert "/2 1 move abs 20" in wire(emu)
    assert sim.focus["L"].position_um() == pytest.approx(110.0)
    assert stage.position_um() == pytest.approx(110.0)
    stage.move_to(-49.8)  # rounded to the nearest step: device -299.6 -> -300
    assert "/2 1 move abs -300" in wire(emu)
    assert stage.position_um() == pytest.approx(-50.0)
    assert stage.limits_um() == (-1000.0, 1000.0)


def test_limits_are_read_from_the_device_when_not_configured(
    chain: Chains, devices: Opener, sim: Sim
) -> None:
    emu = chain.start()
    stage = focus_L(devices, emu)
    lo, hi = stage.limits_um()
    flo, fhi = sim.focus["L"].limits_um()
    assert flo <= lo < flo + DEFAULT_UM_PER_STEP
    assert fhi - DEFAULT_UM_PER_STEP < hi <= fhi
    assert {"/2 1 get limit.min", "/2 1 get limit.max"} <= set(wire(emu))


def test_moves_outside_the_limits_send_nothing(chain: Chains, devices: Opener) -> None:
    emu = chain.start()
    stage = focus_L(devices, emu, limits_um=(-50.0, 50.0))
    platform = devices(ZaberPlatform, "platform", port=emu.path, timeout_s=TIMEOUT_S)
    sent = len(wire(emu))
    for bad in (50.5, -60.0, float("nan")):
        with pytest.raises(LimitError) as info:
            stage.move_to(bad)
        names_everything(info.value, "focus_L", "move_to(", "nothing was sent")
    for angles in ((20.5, 0.0), (0.0, -25.0)):
        with pytest.raises(LimitError) as info:
            platform.rotate_to(angles)
        names_everything(info.value, "platform", "rotate_to(", "outside (-20.0, 20.0)")
    stage.position_um()  # one exchange more: anything written before it has arrived by its reply
    assert wire(emu)[sent:] == ["/2 1 get pos"]


def test_platform_starts_both_axes_then_polls_and_reads_back(
    chain: Chains, devices: Opener, sim: Sim
) -> None:
    emu = chain.start(speed_steps_per_s=200_000.0)
    platform = devices(ZaberPlatform, "platform", port=emu.path, timeout_s=TIMEOUT_S)
    assert isinstance(platform, Platform)
    assert platform.stacking() == "Rx.Ry"
    assert platform.limits_deg() == ((-20.0, 20.0), (-20.0, 20.0))
    assert {"/1 1 get limit.cycle.dist", "/1 2 get limit.cycle.dist"} <= set(wire(emu))
    before = len(wire(emu))
    platform.rotate_to((3.0, -4.5))
    lines = wire(emu)[before:]
    moves = [i for i, line in enumerate(lines) if "move abs" in line]
    polls = [i for i, line in enumerate(lines) if line in ("/1 1", "/1 2")]
    assert [lines[i] for i in moves] == [
        f"/1 1 move abs {round(3.0 / DEFAULT_DEG_PER_STEP)}",
        f"/1 2 move abs {round(-4.5 / DEFAULT_DEG_PER_STEP)}",
    ]
    assert moves[1] < polls[0]  # both axes turn together
    assert sim.platform.angles_deg() == pytest.approx((3.0, -4.5), abs=DEFAULT_DEG_PER_STEP)
    assert platform.angles_deg() == pytest.approx((3.0, -4.5), abs=DEFAULT_DEG_PER_STEP)


def test_platform_units_offsets_and_given_step(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = ZaberEmulator()
    emu.add_platform(4, sim.platform, 0.01, 1.0, x_axis=2, y_axis=1)
    chain.adopt(emu)
    x = {"device": 4, "axis": 2, "deg_per_step": 0.01, "offset_deg": 1.0}
    y = {"device": 4, "axis": 1, "deg_per_step": 0.01, "offset_deg": 1.0}
    platform = devices(ZaberPlatform, "platform", port=emu.path, x=x, y=y, timeout_s=TIMEOUT_S)
    platform.rotate_to((2.5, -0.5))
    assert {"/4 2 move abs 150", "/4 1 move abs -150"} <= set(wire(emu))
    assert not any("cycle" in line for line in wire(emu))
    assert sim.platform.angles_deg() == pytest.approx((2.5, -0.5))


def test_three_devices_share_one_port(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = chain.start()
    platform = devices(ZaberPlatform, "platform", port=emu.path, timeout_s=TIMEOUT_S)
    left = focus_L(devices, emu)
    right = devices(ZaberFocusStage, "focus_R", port=emu.path, device=3, timeout_s=TIMEOUT_S)
    left.move_to(40.0)
    right.move_to(-30.0)
    platform.rotate_to((1.0, 2.0))
    assert sim.focus["L"].position_um() == pytest.approx(40.0, abs=DEFAULT_UM_PER_STEP)
    assert sim.focus["R"].position_um() == pytest.approx(-30.0, abs=DEFAULT_UM_PER_STEP)
    left.close()  # the others keep the port open
    right.move_to(10.0)
    assert right.position_um() == pytest.approx(10.0, abs=DEFAULT_UM_PER_STEP)
    assert platform.angles_deg() == pytest.approx((1.0, 2.0), abs=DEFAULT_DEG_PER_STEP)


def test_checksums_both_ways(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = chain.start(checksums=True)
    stage = focus_L(devices, emu, checksum=True)
    stage.move_to(12.0)
    assert sim.focus["L"].position_um() == pytest.approx(12.0, abs=DEFAULT_UM_PER_STEP)
    text = b"".join(emu.received).decode()
    assert re.search(r"/2 1 \d+ move abs 252:[0-9A-F]{2}\n", text)


def test_moves_take_time_at_the_emulated_speed(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = chain.start(speed_steps_per_s=10_000.0)
    stage = focus_L(devices, emu)
    t0 = time.monotonic()
    stage.move_to(2000 * DEFAULT_UM_PER_STEP)  # 2000 steps: 0.2 s
    elapsed = time.monotonic() - t0
    assert 0.18 < elapsed < 1.0
    assert sim.focus["L"].position_um() == pytest.approx(2000 * DEFAULT_UM_PER_STEP)


def test_home_on_open(chain: Chains, devices: Opener, sim: Sim) -> None:
    sim.focus["L"].move_to(40.0)
    emu = chain.start(homed=False, speed_steps_per_s=100_000.0)
    stage = focus_L(devices, emu, home=True)
    assert "/2 1 home" in wire(emu)
    assert sim.focus["L"].position_um() == pytest.approx(0.0)  # device position 0
    stage.move_to(5.0)
    assert stage.position_um() == pytest.approx(5.0, abs=DEFAULT_UM_PER_STEP)


def test_stop_mid_move_leaves_the_axis_where_it_was(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = chain.start(speed_steps_per_s=4000.0)
    stage = focus_L(devices, emu)
    target = 4000 * DEFAULT_UM_PER_STEP  # 1 s of travel
    failure: list[BaseException] = []

    def move() -> None:
        try:
            stage.move_to(target)
        except BaseException as exc:
            failure.append(exc)

    mover = threading.Thread(target=move)
    t0 = time.monotonic()
    mover.start()
    eventually(lambda: emu.position_steps(2) >= 1000, timeout_s=5, what="the move to be a quarter done")
    stage.stop()
    mover.join(timeout=3)
    assert not mover.is_alive()
    assert time.monotonic() - t0 < 1.0
    assert len(failure) == 1 and type(failure[0]) is DeviceFault
    names_everything(failure[0], "focus_L", "/2 1 move abs 4000", "movement interrupted", "NI")
    where = sim.focus["L"].position_um()
    assert 0.1 * target < where < 0.8 * target
    assert stage.position_um() == pytest.approx(where, abs=DEFAULT_UM_PER_STEP)


def test_a_move_past_its_bound_is_stopped(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = chain.start(speed_steps_per_s=2000.0)
    stage = focus_L(devices, emu, speed_um_per_s=1e6, margin_s=0.1)
    t0 = time.monotonic()
    with pytest.raises(DeviceFault) as info:
        stage.move_to(2000 * DEFAULT_UM_PER_STEP)  # 1 s at the emulated speed
    assert time.monotonic() - t0 < 0.8
    assert type(info.value) is DeviceFault
    names_everything(info.value, "focus_L", "/2 1 move abs 2000", "still moving after", "BUSY")
    eventually(
        lambda: "/2 1 stop" in b"".join(emu.received).decode(),
        timeout_s=10,
        what="the stop to reach the chain",
    )
    assert 0 < sim.focus["L"].position_um() < 0.8 * 2000 * DEFAULT_UM_PER_STEP


def test_emulator_hooks_share_one_chain_per_port(sim: Sim) -> None:
    shared: dict[str, Any] = {}
    closers: list[Callable[[], None]] = []
    ctx = EmulationContext("focus_L", shared, closers)
    made: list[Any] = []
    try:
        fparams = emulate_focus_stage(
            ZaberFocusStageParams(port="/dev/chain0", device=2), sim.focus["L"], ctx
        )
        pparams = emulate_platform(ZaberPlatformParams(port="/dev/chain0"), sim.platform, ctx)
        assert list(shared) == ["zaber:/dev/chain0"] and len(closers) == 1
        assert fparams.port == pparams.port == shared["zaber:/dev/chain0"].path
        for cls, name, params in (
            (ZaberFocusStage, "focus_L", fparams),
            (ZaberPlatform, "platform", pparams),
        ):
            dev = cls(params, _ctx(name))  # type: ignore[arg-type]
            made.append(dev)
            dev.open()
        made[0].move_to(25.0)
        made[1].rotate_to((-2.0, 1.5))
        assert sim.focus["L"].position_um() == pytest.approx(25.0, abs=DEFAULT_UM_PER_STEP)
        assert sim.platform.angles_deg() == pytest.approx((-2.0, 1.5), abs=DEFAULT_DEG_PER_STEP)
    finally:
        for dev in made:
            dev.close()
        for close in reversed(closers):
            close()


@pytest.mark.parametrize("time_scale", [0.0, 0.5])
def test_emulate_zaber_moves_take_distance_over_speed_times_the_time_scale(time_scale: float) -> None:
    """What ``microalign emulate zaber --time-scale`` serves: each move takes its real time (the
    drivers' default speeds, 1000 um/s and 10 deg/s) times the scale; 0 ends it at once."""
    emu = start_zaber(EmulatorOptions(time_scale=time_scale))
    stage = ZaberFocusStage(
        ZaberFocusStageParams(port=emu.path, device=2, timeout_s=TIMEOUT_S), _ctx("focus_L")
    )
    platform = ZaberPlatform(ZaberPlatformParams(port=emu.path, timeout_s=TIMEOUT_S), _ctx("platform"))

    def seconds(move: Callable[[], None]) -> float:
        t0 = time.monotonic()
        move()
        return time.monotonic() - t0

    try:
        stage.open()
        platform.open()
        # 300 um and 3 deg: 0.3 s each at time scale 1
        took = [seconds(lambda: stage.move_to(300.0)), seconds(lambda: platform.rotate_to((3.0, -1.0)))]
        assert stage.position_um() == pytest.approx(300.0, abs=DEFAULT_UM_PER_STEP)
        assert platform.angles_deg() == pytest.approx((3.0, -1.0), abs=DEFAULT_DEG_PER_STEP)
    finally:
        stage.close()
        platform.close()
        emu.close()
    assert all(0.3 * time_scale <= s < 0.3 * time_scale + 0.2 for s in took), took


def test_registration_and_params(registry: Any) -> None:
    for name, cls in (("zaber.focus_stage", ZaberFocusStage), ("zaber.platform", ZaberPlatform)):
        kind = registry.devices[name]
        assert kind.cls is cls and kind.emulator is not None and not kind.simulated
        for field in kind.params.model_fields.values():
            assert field.description
    assert registry.devices["zaber.focus_stage"].provides(FocusStage)
    assert registry.devices["zaber.platform"].provides(Platform)
    with pytest.raises(ValidationError, match="speed_um_per_sec"):
        ZaberFocusStageParams(port="/dev/x", speed_um_per_sec=3)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="two axes"):
        ZaberPlatformParams(port="/dev/x", y={"axis": 1})  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="low < high"):
        ZaberFocusStageParams(port="/dev/x", limits_um=(5.0, -5.0))


# ---------------------------------------------------------------------- the emulator's protocol
def _ask(link: SerialLink, line: bytes, replies: int = 1) -> list[bytes]:
    link.discard_input("ask")
    link.write(line, "ask")
    out: list[bytes] = []
    while len(out) < replies:
        out += [x + b"\n" for x in link.read_until(b"\n", "ask").split(b"\n")[:-1]]
    return out


def test_emulator_speaks_the_protocol(chain: Chains, raw: Callable[[str], SerialLink]) -> None:
    emu = chain.start()
    link = raw(emu.path)
    assert _ask(link, b"/0 0 get pos\n", 3) == [
        b"@01 0 OK IDLE -- 0 0\r\n",
        b"@02 0 OK IDLE -- 0\r\n",
        b"@03 0 OK IDLE -- 0\r\n",
    ]
    assert _ask(link, b"/2 1 7 get pos\r") == [b"@02 1 07 OK IDLE -- 0\r\n"]
    assert _ask(link, b"/2 1\r\n") == [b"@02 1 OK IDLE -- 0\r\n"]
    assert _ask(link, b"/1 1 get limit.cycle.dist\n") == [
        f"@01 1 OK IDLE -- {DEFAULT_CYCLE_DIST}\r\n".encode()
    ]
    assert _ask(link, b"/1 1 get resolution\n") == [b"@01 1 OK IDLE -- 64\r\n"]
    assert _ask(link, b"/2 1 get limit.cycle.dist\n") == [b"@02 1 RJ IDLE -- BADCOMMAND\r\n"]
    assert _ask(link, b"/2 1 frobnicate\n") == [b"@02 1 RJ IDLE -- BADCOMMAND\r\n"]
    assert _ask(link, b"/2 1 move abs 1.5\n") == [b"@02 1 RJ IDLE -- BADDATA\r\n"]
    assert _ask(link, b"/2 1 move abs\n") == [b"@02 1 RJ IDLE -- BADDATA\r\n"]
    assert _ask(link, b"/2 1 move abs 999999999\n") == [b"@02 1 RJ IDLE -- BADDATA\r\n"]
    assert _ask(link, b"/2 4 get pos\n") == [b"@02 4 RJ IDLE -- BADAXIS\r\n"]
    assert _ask(link, b"/2 1 warnings\n") == [b"@02 1 OK IDLE -- 00\r\n"]
    good = f"/2 1 move rel 10:{_cc('2 1 move rel 10')}\n".encode()
    assert _ask(link, good) == [b"@02 1 OK BUSY -- 0\r\n"]
    eventually(
        lambda: _ask(link, b"/2 1 get pos\n") == [b"@02 1 OK IDLE -- 10\r\n"],
        timeout_s=10,
        what="the axis to end its move at 10",
    )
    link.write(b"/2 1 get pos:00\n", "bad checksum")  # dropped without a reply
    link.write(b"/9 1 get pos\n", "no such device")  # nobody answers
    assert link.read_for(0.1, "silence") == b""


def test_emulator_without_reference_reports_wr_until_homed(
    chain: Chains, raw: Callable[[str], SerialLink], sim: Sim
) -> None:
    sim.focus["R"].move_to(-20.0)
    emu = chain.start(homed=False)
    link = raw(emu.path)
    assert _ask(link, b"/3 1\n") == [b"@03 1 OK IDLE WR 0\r\n"]
    assert _ask(link, b"/3 1 warnings clear\n") == [b"@03 1 OK IDLE WR 01 WR\r\n"]
    _ask(link, b"/3 1 home\n")
    eventually(
        lambda: _ask(link, b"/3 1\n") == [b"@03 1 OK IDLE -- 0\r\n"],
        timeout_s=10,
        what="the axis to be homed",
    )
    assert sim.focus["R"].position_um() == pytest.approx(0.0)


# ---------------------------------------------------------------------- faults
def test_silent_device_times_out_within_the_bound(chain: Chains, devices: Opener) -> None:
    emu = chain.start(faults=[Fault("silent", on="get")])
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    t0 = time.monotonic()
    with pytest.raises(TransportError) as info:
        stage.position_um()
    assert type(info.value) is ReplyTimeout
    assert time.monotonic() - t0 < TIMEOUT_S + MARGIN_S
    names_everything(info.value, "focus_L", "/2 1 get pos", "no reply within 0.3 s", "115200 baud")
    assert stage.position_um() == pytest.approx(0.0)  # the next command works


def test_short_reply(chain: Chains, devices: Opener) -> None:
    emu = chain.start(faults=[Fault("short", on="get")])
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    t0 = time.monotonic()
    with pytest.raises(TransportError) as info:
        stage.position_um()
    assert type(info.value) is ReplyTimeout
    assert time.monotonic() - t0 < TIMEOUT_S + MARGIN_S
    names_everything(
        info.value,
        "focus_L",
        "/2 1 get pos",
        "no complete reply within 0.3 s: got ",
        " byte(s) of a line that did not end",
        "(controller slow or disconnected?)",
        "got b'@02 1 ",
    )
    assert stage.position_um() == pytest.approx(0.0)


def test_garbled_reply(chain: Chains, devices: Opener) -> None:
    emu = chain.start(faults=[Fault("garbled", on="get")])
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    with pytest.raises(TransportError) as info:
        stage.position_um()
    assert type(info.value) is ReplyTimeout
    names_everything(info.value, "focus_L", "/2 1 get pos", "garbled reply", "got b'\\xa5")
    assert stage.position_um() == pytest.approx(0.0)


def test_malformed_reply_names_the_raw_line(chain: Chains, devices: Opener) -> None:
    emu = chain.start(faults=[Fault("late", on="get")])
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    with pytest.raises(TransportError) as info:
        stage.position_um()
    assert type(info.value) is TransportError
    names_everything(
        info.value, "focus_L", "/2 1 get pos", "malformed reply", "not ASCII", "got b'\\xff@02 1 "
    )
    assert stage.position_um() == pytest.approx(0.0)


def test_stale_copy_of_a_reply_is_flushed(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = chain.start(faults=[Fault("stale", on="get", times=3)])
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    assert stage.position_um() == pytest.approx(0.0)
    stage.move_to(20.0)  # its get pos replies come twice
    assert sim.focus["L"].position_um() == pytest.approx(20.0, abs=DEFAULT_UM_PER_STEP)
    assert stage.position_um() == pytest.approx(20.0, abs=DEFAULT_UM_PER_STEP)


def test_stale_bytes_in_the_buffer_are_discarded(
    chain: Chains, devices: Opener, caplog: pytest.LogCaptureFixture
) -> None:
    emu = chain.start()
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    stale = b"@02 1 42 OK IDLE -- 777\r\n@02 1 OK IDLE -- 5\r\n\xff\x00junk"
    emu.send(stale)
    eventually(lambda: emu.unread() == len(stale), timeout_s=5, what="the stale bytes in the driver's buffer")
    with caplog.at_level(logging.WARNING, logger="microalign.devices.serial"):
        assert stage.position_um() == pytest.approx(0.0)
    assert "discarded" in caplog.text and "stale byte" in caplog.text


class NoisyEmulator(ZaberEmulator):
    """Before every reply: an info line, an alert, a reply from another axis, and a stale
    rejection with the previous message id; the driver must skip them all."""

    def reply(self, command: str, data: bytes, fault: Fault | None, error: bytes = b"") -> None:
        m = re.match(rb"@(\d\d) (\d) (\d\d) ", data)
        if m:
            addr, axis, mid = m[1], m[2], int(m[3])
            old = b"%02d" % ((mid - 1) % 100)
            noise = b"#%s %s a note\r\n!%s %s IDLE --\r\n" % (addr, axis, addr, axis)
            noise += b"@%s 9 %s OK IDLE -- 1\r\n@%s %s %s RJ IDLE -- BADDATA\r\n" % (
                addr,
                m[3],
                addr,
                axis,
                old,
            )
            data = noise + data
        super().reply(command, data, fault, error)


def test_info_alert_foreign_and_stale_replies_are_skipped(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = NoisyEmulator()
    emu.add_focus_stage(2, sim.focus["L"])
    chain.adopt(emu)
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    stage.move_to(-15.0)
    assert stage.position_um() == pytest.approx(-15.0, abs=DEFAULT_UM_PER_STEP)


def test_rejection_is_a_device_fault(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = chain.start(faults=[Fault("error", on="move")])
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    with pytest.raises(DeviceFault) as info:
        stage.move_to(10.0)
    assert type(info.value) is DeviceFault
    names_everything(info.value, "focus_L", "/2 1 move abs 210", "rejected with BADDATA", "got b'@02 1 ")
    assert "RJ IDLE -- BADDATA" in str(info.value)
    assert sim.focus["L"].position_um() == 0.0
    stage.move_to(10.0)  # the fault was one-shot


def test_rejections_name_their_reason(
    chain: Chains, raw: Callable[[str], SerialLink], devices: Opener
) -> None:
    emu = chain.start()
    link = raw(emu.path)
    ax = ZaberAxis("probe", link, 2, 1, timeout_s=TIMEOUT_S)
    for command, reason in (("frobnicate", "BADCOMMAND"), ("move abs 1.5", "BADDATA")):
        with pytest.raises(DeviceFault) as info:
            ax.command(command)
        names_everything(info.value, "probe", f"/2 1 {command}", reason, "RJ IDLE")
    link.close()
    with pytest.raises(DeviceFault) as info:
        focus_L(devices, emu, axis=2)
    assert type(info.value) is DeviceFault
    names_everything(info.value, "focus_L", "/2 2", "BADAXIS", "no such axis")


def test_stall_is_a_fault(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = chain.start(faults=[Fault("stall", on="move")])
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    with pytest.raises(DeviceFault) as info:
        stage.move_to(40.0)
    assert type(info.value) is DeviceFault
    names_everything(info.value, "focus_L", "/2 1 move abs 840", "FS", "stalled and stopped", "OK IDLE FS")
    assert sim.focus["L"].position_um() == pytest.approx(20.0, abs=DEFAULT_UM_PER_STEP)
    stage.move_to(40.0)  # a new move clears FS
    assert stage.position_um() == pytest.approx(40.0, abs=DEFAULT_UM_PER_STEP)


def test_interrupted_move_is_a_fault(chain: Chains, devices: Opener, sim: Sim) -> None:
    emu = chain.start(faults=[Fault("interrupt", on="move")])
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    with pytest.raises(DeviceFault) as info:
        stage.move_to(-40.0)
    assert type(info.value) is DeviceFault
    names_everything(info.value, "focus_L", "/2 1 move abs -840", "movement interrupted", "OK IDLE NI")
    assert sim.focus["L"].position_um() == pytest.approx(-20.0, abs=DEFAULT_UM_PER_STEP)


def test_port_closed_mid_move(chain: Chains, devices: Opener) -> None:
    emu = chain.start(speed_steps_per_s=1000.0)
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    emu.faults.append(Fault("hangup", on="poll"))
    t0 = time.monotonic()
    with pytest.raises(TransportError) as info:
        stage.move_to(20.0)
    assert type(info.value) is TransportError
    assert time.monotonic() - t0 < TIMEOUT_S + MARGIN_S
    assert emu.hung_up.wait(1)
    names_everything(info.value, "focus_L", "/2 1", "the port", "is the device still connected?")
    with pytest.raises(TransportError):
        stage.position_um()


def test_port_in_use_by_another_link(
    chain: Chains, devices: Opener, raw: Callable[[str], SerialLink]
) -> None:
    emu = chain.start()
    stage = focus_L(devices, emu, limits_um=(-100.0, 100.0))
    with pytest.raises(TransportError) as info:
        raw(emu.path)
    assert type(info.value) is TransportError
    names_everything(info.value, "raw", f"open {emu.path}", "in use")
    stage.close()
    other = chain.start()
    holder = raw(other.path)
    with pytest.raises(TransportError) as info:
        focus_L(devices, other)
    assert type(info.value) is TransportError
    names_everything(info.value, "focus_L", f"open {other.path}", "in use")
    holder.close()
    assert focus_L(devices, other).position_um() == pytest.approx(0.0)


def test_unreferenced_axis_is_refused(
    chain: Chains, devices: Opener, raw: Callable[[str], SerialLink]
) -> None:
    emu = chain.start(homed=False)
    with pytest.raises(DeviceFault) as info:
        focus_L(devices, emu)
    assert type(info.value) is DeviceFault
    names_everything(
        info.value, "focus_L", "/2 1 warnings", "WR", "no reference position", "home it, or set home: true"
    )
    assert "got b'@02 1 " in str(info.value)
    raw(emu.path).close()  # the failed open released the port
