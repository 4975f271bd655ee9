"""Zaber ``warning_flags()``: the drivers against the emulator on real pseudo-terminals, backed by
sim stages whose ``fault:`` knob shows on the wire as a stall (flag FS) while it lasts."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from microalign.devices.serial.emulators.pty import Fault
from microalign.devices.serial.emulators.zaber import DEFAULT_UM_PER_STEP, ZaberEmulator, bench_emulator
from microalign.devices.serial.zaber import (
    ZaberFocusStage,
    ZaberFocusStageParams,
    ZaberPlatform,
    emulate_focus_stage,
)
from microalign.devices.sim.plugins import SimBench, SimFocusStage, SimPlatform
from microalign.engine._core.clock import FakeClock
from microalign.engine._core.context import DeviceContext, EmulationContext
from microalign.engine._core.errors import DeviceFault, TransportError
from microalign.engine.protocols import Warnings

TIMEOUT_S = 0.3


class Bench:
    """Sim stages on a fake clock (the knob's time), served by emulators (closed at the end)."""

    def __init__(self) -> None:
        self.clock = FakeClock()
        self.devices: dict[str, object] = {}
        self.emulators: list[ZaberEmulator] = []
        self.drivers: list[Any] = []
        self.sim("bench", SimBench)

    def sim(self, name: str, cls: type, **params: Any) -> Any:
        dev = cls(cls.device_type.params(**params), DeviceContext(name, self.devices, self.clock, Path(".")))
        dev.open()
        self.devices[name] = dev
        return dev

    def chain(
        self, focus: dict[str, Any] | None = None, platform: dict[str, Any] | None = None, **options: Any
    ) -> ZaberEmulator:
        """Platform = device 1 (axes 1, 2), focus L = device 2, each with the given fault knob."""
        stage: SimFocusStage = self.sim("sim_focus_L", SimFocusStage, camera="L", fault=focus)
        plat: SimPlatform = self.sim("sim_platform", SimPlatform, fault=platform)
        emu = bench_emulator(plat, {2: stage}, **options)
        self.emulators.append(emu)
        emu.start()
        return emu

    def driver(self, cls: type, emu: ZaberEmulator, **params: Any) -> Any:
        params = {"port": emu.path, "timeout_s": TIMEOUT_S, **params}
        dev = cls(cls.device_type.params(**params), DeviceContext(cls.__name__, {}, self.clock, Path(".")))
        self.drivers.append(dev)
        dev.open()
        return dev

    def close(self) -> None:
        for dev in reversed(self.drivers):
            dev.close()
        for emu in self.emulators:
            emu.close()


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench()
    try:
        yield b
    finally:
        b.close()


def _lose_reference(emu: ZaberEmulator, address: int, axis: int) -> None:
    """Set WR on an emulated axis as a device that lost its reference (rebinding the set: the
    serving thread never sees it half changed)."""
    ax = emu.devices[address][axis]
    ax.flags = ax.flags | {"WR"}


def _sim_focus(bench: Bench) -> SimFocusStage:
    stage = bench.devices["sim_focus_L"]
    assert isinstance(stage, SimFocusStage)
    return stage


# ---------------------------------------------------------------------- no fault, WR
def test_no_flags_normally(bench: Bench) -> None:
    emu = bench.chain()
    focus = bench.driver(ZaberFocusStage, emu, device=2)
    platform = bench.driver(ZaberPlatform, emu)
    for dev in (focus, platform):
        assert isinstance(dev, Warnings)
        assert dev.warning_flags() == ()
    focus.move_to(12.0)
    platform.rotate_to((1.0, -1.0))
    assert focus.warning_flags() == () and platform.warning_flags() == ()


def test_an_axis_without_reference_reports_wr(bench: Bench) -> None:
    emu = bench.chain()
    focus = bench.driver(ZaberFocusStage, emu, device=2)
    platform = bench.driver(ZaberPlatform, emu)
    _lose_reference(emu, 2, 1)
    _lose_reference(emu, 1, 2)  # theta_y only: the union over both axes, once
    assert focus.warning_flags() == ("WR",)
    assert platform.warning_flags() == ("WR",)
    _lose_reference(emu, 1, 1)
    assert platform.warning_flags() == ("WR",)


# ---------------------------------------------------------------------- the sim's fault knob
def test_a_backend_stall_is_fs_on_the_wire_until_it_clears(bench: Bench) -> None:
    emu = bench.chain(focus={"after": 1, "lasts_s": 5.0})
    focus = bench.driver(ZaberFocusStage, emu, device=2)
    sim = _sim_focus(bench)
    focus.move_to(10.0)
    assert focus.warning_flags() == ()
    with pytest.raises(DeviceFault) as info:
        focus.move_to(20.0)
    assert type(info.value) is DeviceFault
    for part in ("ZaberFocusStage", "/2 1 move abs", "fault flag FS", "stalled and stopped", "IDLE FS"):
        assert part in str(info.value)
    assert sim.position_um() == pytest.approx(10.0, abs=DEFAULT_UM_PER_STEP)  # nothing moved
    assert focus.position_um() == pytest.approx(10.0, abs=DEFAULT_UM_PER_STEP)
    assert "FS" in focus.warning_flags()
    assert focus.warning_flags() == ("FS",)
    with pytest.raises(DeviceFault, match="fault flag FS"):  # refused while it lasts
        focus.move_to(-30.0)
    assert sim.position_um() == pytest.approx(10.0, abs=DEFAULT_UM_PER_STEP)
    bench.clock.advance(5.0)
    assert focus.warning_flags() == ()
    focus.move_to(20.0)
    assert sim.position_um() == pytest.approx(20.0, abs=DEFAULT_UM_PER_STEP)
    assert focus.warning_flags() == ()


def test_a_platform_stall_shows_on_both_axes_with_their_own_flags(bench: Bench) -> None:
    emu = bench.chain(platform={"after": 0, "lasts_s": 2.0})
    platform = bench.driver(ZaberPlatform, emu)
    plat = bench.devices["sim_platform"]
    assert isinstance(plat, SimPlatform)
    _lose_reference(emu, 1, 2)
    with pytest.raises(DeviceFault, match="fault flag FS"):
        platform.rotate_to((2.0, 1.0))
    assert plat.angles_deg() == (0.0, 0.0)
    assert platform.warning_flags() == ("FS", "WR")  # the device's order: F before W
    bench.clock.advance(2.0)
    assert platform.warning_flags() == ("WR",)  # the emulator's own flag stays


def test_the_run_emulate_hook_serves_the_fakes_fault(bench: Bench) -> None:
    """Under ``run --emulate`` the driver talks to an emulator backed by the device's fake."""
    fake = bench.sim("fake_focus", SimFocusStage, camera="R", fault={"after": 0, "lasts_s": 1.0})
    closers: list[Callable[[], None]] = []
    ctx = EmulationContext("focus_R", {}, closers)
    try:
        params = emulate_focus_stage(ZaberFocusStageParams(port="/dev/chain0", device=3), fake, ctx)
        driver = ZaberFocusStage(params.model_copy(update={"timeout_s": TIMEOUT_S}), _ctx("focus_R", bench))
        driver.open()
        try:
            with pytest.raises(DeviceFault, match="fault flag FS"):
                driver.move_to(15.0)
            assert driver.warning_flags() == ("FS",) and fake.position_um() == 0.0
            bench.clock.advance(1.0)
            assert driver.warning_flags() == ()
            driver.move_to(15.0)
            assert fake.position_um() == pytest.approx(15.0, abs=DEFAULT_UM_PER_STEP)
        finally:
            driver.close()
    finally:
        for close in reversed(closers):
            close()


def _ctx(name: str, bench: Bench) -> DeviceContext:
    return DeviceContext(name, {}, bench.clock, Path("."))


def test_the_emulators_own_fs_outlasts_the_backends(bench: Bench) -> None:
    emu = bench.chain(focus={"after": 0, "lasts_s": 1.0}, faults=[Fault("stall", on="move")])
    focus = bench.driver(ZaberFocusStage, emu, device=2)
    with pytest.raises(DeviceFault, match="fault flag FS"):
        focus.move_to(40.0)
    assert _sim_focus(bench).position_um() == 0.0  # the half-way move was refused too
    bench.clock.advance(1.0)
    assert focus.warning_flags() == ("FS",)  # set by the emulator's stall: a new move clears it
    focus.move_to(40.0)
    assert focus.warning_flags() == ()
    assert _sim_focus(bench).position_um() == pytest.approx(40.0, abs=DEFAULT_UM_PER_STEP)


def test_any_other_backend_refusal_is_still_a_limit_fault(bench: Bench) -> None:
    emu = bench.chain()
    focus = bench.driver(ZaberFocusStage, emu, device=2)
    _sim_focus(bench).close()  # the backend now refuses every move, with no flag of its own
    with pytest.raises(DeviceFault, match="fault flag FE"):
        focus.move_to(5.0)
    assert focus.warning_flags() == ("FE",)


# ---------------------------------------------------------------------- a device call
def test_warning_flags_is_a_device_call(bench: Bench) -> None:
    emu = bench.chain()
    focus = bench.driver(ZaberFocusStage, emu, device=2)
    emu.faults.append(Fault("silent", on="warnings"))
    with pytest.raises(TransportError, match="no reply"):
        focus.warning_flags()
    assert focus.warning_flags() == ()
    focus.close()
    with pytest.raises(DeviceFault, match="not open"):
        focus.warning_flags()


def test_broken_link(bench: Bench) -> None:
    emu = bench.chain()
    platform = bench.driver(ZaberPlatform, emu)
    emu.faults.append(Fault("hangup", on="warnings"))
    with pytest.raises(TransportError):
        platform.warning_flags()
    assert emu.hung_up.wait(1)
