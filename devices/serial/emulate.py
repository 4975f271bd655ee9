"""The emulators ``microalign emulate mp285 zaber`` starts (:mod:`.emulate_command`), standalone,
on one simulated bench, and the options each receives.

Each emulator started by one command moves the same simulated bench (built once, with the
command's seed): the MP-285 the manipulator holding the tube, the Zaber chain the platform
(device 1, axes 1 and 2) and the two focus stages (devices 2 and 3, cameras L and R).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from microalign.devices.serial.emulators.pty import Fault, PtyEmulator, parse_fault
from microalign.engine import DeviceContext, RealClock
from microalign.engine.hookspecs import hookimpl

__all__ = ["EmulatorOptions", "start_mp285", "start_zaber"]


@dataclass(frozen=True)
class EmulatorOptions:
    """What ``microalign emulate`` gives each emulator it starts."""

    faults: tuple[str, ...] = ()
    """Faults to inject, each ``KIND[@COMMAND][*TIMES]``."""
    seed: int = 1
    """The simulated bench's seed."""
    homed: bool = True
    """Whether axes that need homing start homed."""
    time_scale: float = 1.0
    """Multiplies the time every emulated move takes (0: moves end at once)."""
    shared: dict[str, Any] = field(default_factory=dict)
    """Shared by the emulators of one command: they move one simulated bench."""


def _bench(options: EmulatorOptions) -> dict[str, object]:
    """The simulated devices shared by the emulators of one command (built on first use)."""
    devices: dict[str, object] | None = options.shared.get("sim devices")
    if devices is not None:
        return devices
    from microalign.devices.sim.params import BenchParams
    from microalign.devices.sim.plugins import (
        SimBench,
        SimFocusStage,
        SimFocusStageParams,
        SimManipulator,
        SimManipulatorParams,
        SimPlatform,
        SimPlatformParams,
    )

    devices = {}
    clock = RealClock()

    def ctx(name: str) -> DeviceContext:
        return DeviceContext(name, devices, clock, Path.cwd())

    devices["bench"] = SimBench(BenchParams(seed=options.seed), ctx("bench"))
    devices["manipulator"] = SimManipulator(SimManipulatorParams(), ctx("manipulator"))
    devices["platform"] = SimPlatform(SimPlatformParams(), ctx("platform"))
    for cam in ("L", "R"):
        devices[f"focus_{cam}"] = SimFocusStage(SimFocusStageParams(camera=cam), ctx(f"focus_{cam}"))
    options.shared["sim devices"] = devices
    return devices


def _faults(options: EmulatorOptions) -> list[Fault]:
    return [parse_fault(text) for text in options.faults]


def start_mp285(options: EmulatorOptions) -> PtyEmulator:
    """An MP-285 moving the bench's manipulator."""
    from microalign.devices.serial.emulators.mp285 import MP285Emulator
    from microalign.engine.protocols import Manipulator

    manipulator = cast(Manipulator, _bench(options)["manipulator"])
    return MP285Emulator(manipulator, faults=_faults(options), time_scale=options.time_scale).start()


def start_zaber(options: EmulatorOptions) -> PtyEmulator:
    """A Zaber chain: device 1 the platform (axis 1 theta_x, axis 2 theta_y), devices 2 and 3
    the focus stages of cameras L and R, moving at the drivers' default speeds."""
    from microalign.devices.serial.emulators.zaber import (
        BENCH_SPEED_DEG_PER_S,
        BENCH_SPEED_UM_PER_S,
        bench_emulator,
    )
    from microalign.engine.protocols import FocusStage, Platform

    devices = _bench(options)
    emulator = bench_emulator(
        cast(Platform, devices["platform"]),
        {2: cast(FocusStage, devices["focus_L"]), 3: cast(FocusStage, devices["focus_R"])},
        faults=_faults(options),
        homed=options.homed,
        speed_um_per_s=BENCH_SPEED_UM_PER_S,
        speed_deg_per_s=BENCH_SPEED_DEG_PER_S,
        time_scale=options.time_scale,
    )
    return emulator.start() if not emulator.path else emulator


@hookimpl
def microalign_register_emulators(
    register: Callable[[str, str, Callable[[EmulatorOptions], Any]], None],
) -> None:
    """Register the mp285 and zaber emulators."""
    register("mp285", "Sutter MP-285 moving the simulated manipulator", start_mp285)
    register("zaber", "Zaber ASCII chain: platform (device 1), focus stages L and R (2, 3)", start_zaber)
