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

import logging
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from microalign.devices.serial.transport import SerialLink, release_link, shared_link
from microalign.devices.serial.zaber_axis import (
    BAUDRATE,
    FLAG_MEANINGS,
    Reply,
    ZaberAxis,
    check_flags,
    checksum,
    encode_command,
    parse_reply,
    unreferenced,
    wait_idle,
)
from microalign.engine import DeviceContext, DeviceError, DeviceFault, EmulationContext, LimitError, device
from microalign.engine.hookspecs import hookimpl
from microalign.engine.protocols import FocusStage, Platform, Stacking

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
                        raise DeviceFault(self._name, ax.label("warnings"), ax.last, unreferenced(flag))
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
            finals = wait_idle(self._axes, self._common.home_timeout_s, labels)
        except DeviceError:
            for ax in self._axes:
                ax.send_stop()
            raise
        for ax, reply, label in zip(self._axes, finals, labels, strict=True):
            check_flags(ax, reply, label)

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
            finals = wait_idle(axes, bound, labels)
        except DeviceError:
            for ax in axes:  # whatever happened, the axes must not go on moving
                ax.send_stop()
            raise
        for ax, reply, label in zip(axes, finals, labels, strict=True):
            check_flags(ax, reply, label)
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
