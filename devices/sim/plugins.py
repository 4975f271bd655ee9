"""The simulated bench's device types: one world (``sim.bench``) and thin devices around it.

``sim.bench`` holds the world (:class:`~microalign.devices.sim.world.World`) and is the only
device with ``truth()``; the engine reads it into the run record and never hands it to a step.
``sim.camera``, ``sim.focus_stage``, ``sim.manipulator`` and ``sim.platform`` name their bench
(default ``bench``) and satisfy the Camera, FocusStage, Manipulator and Platform Protocols; they
expose no truth. Moving any of them changes what every camera sees. A move outside the limits
raises :class:`~microalign.engine.LimitError` before anything moves. Moves are instant
unless a speed is given; then they take ``distance / speed`` on the run's clock.

Each device but the bench has a ``fault:`` knob (default: none) for testing recovery: counting
its own successful commands (grabs, moves), the fault trips on command ``after + 1`` and lasts
``lasts_s`` on the run's clock, ``times`` times (it trips again ``after`` commands after it
clears). A faulted camera delivers no frame (and uses no frame number); a faulted focus stage or
platform refuses every move and reports ``flag`` in ``warning_flags()``; a faulted manipulator
(knocked) completes the move, then reads ``offset_um`` off the true tip until the fault clears::

    devices:
      bench: {use: sim.bench, with: {seed: 3}}
      cam_L: {use: sim.camera, with: {camera: L}}
      focus_L: {use: sim.focus_stage, with: {camera: L, fault: {after: 3, lasts_s: 2}}}
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from microalign.devices.sim.params import (
    BenchParams,
    FaultParams,
    ManipulatorFaultParams,
    StageFaultParams,
)
from microalign.engine import Clock, DeviceContext, DeviceFault, DeviceRef, device
from microalign.engine.hookspecs import hookimpl
from microalign.engine.protocols import Frame, Stacking

if TYPE_CHECKING:  # the world (numpy, OpenCV) loads when a bench is built, not on validation
    from microalign.devices.sim.world import World

__all__ = ["SimBench", "SimCamera", "SimFocusStage", "SimManipulator", "SimPlatform"]

Vec3 = tuple[float, float, float]
Range = tuple[float, float]


@device("sim.bench", params=BenchParams, simulated=True)
class SimBench:
    """The simulated two-microscope bench: sphere, hole, tube, platform, cameras, ground truth."""

    def __init__(self, params: BenchParams, ctx: DeviceContext) -> None:
        from microalign.devices.sim.world import World

        self._world = World(params, ctx.name)

    def open(self) -> None:
        """Nothing to acquire: the world exists from construction."""

    def stop(self) -> None:
        """Nothing moves on its own in the simulation."""

    def close(self) -> None:
        """The world stays readable: the run record reads ``truth()`` after closing."""

    def truth(self) -> dict[str, Any]:
        """Ground truth (see :meth:`World.truth`): unit vectors in M, um, px, stage positions."""
        return self._world.truth()


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    bench: Annotated[str, DeviceRef(SimBench)] = Field(
        "bench", description="Name of the sim.bench device this device belongs to."
    )


class _Fault:
    """The state of a device's fault knob, on the run's clock; expiry is checked at each call."""

    def __init__(self, knob: FaultParams | None, clock: Clock) -> None:
        self._knob, self._clock = knob, clock
        self._count = 0  # successful commands since the start or the last clearing
        self._trips = 0
        self._tripped_at: float | None = None

    def active(self) -> bool:
        """Whether the fault is on now."""
        if self._knob is None or self._tripped_at is None:
            return False
        if self._clock.monotonic() - self._tripped_at < self._knob.lasts_s:
            return True
        self._tripped_at = None  # cleared: counting starts again
        return False

    def _due(self) -> bool:
        k = self._knob
        return k is not None and self._trips < k.times and self._count >= k.after

    def _trip(self) -> None:
        self._tripped_at = self._clock.monotonic()
        self._trips += 1
        self._count = 0

    def refuses(self) -> bool:
        """Whether the command about to run fails: the fault is on, or trips on it."""
        if self.active():
            return True
        if self._due():
            self._trip()
            return True
        return False

    def succeeded(self) -> None:
        """Count a command that succeeded; a fault that lets commands through (a knock) trips
        here, after its command. Commands while the fault is on do not count."""
        if self.active():
            return
        if self._due():
            self._trip()
        else:
            self._count += 1


class _SimDevice:
    """Shared plumbing: the world, the device's name and clock, open/closed state."""

    def __init__(self, params: _Params, ctx: DeviceContext, fault: FaultParams | None) -> None:
        self._world: World = ctx.device(params.bench, SimBench)._world
        self._name = ctx.name
        self._clock: Clock = ctx.clock
        self._closed = False
        self._fault = _Fault(fault, self._clock)

    def open(self) -> None:
        """Acquire the device (a simulated one is always there)."""
        self._closed = False

    def stop(self) -> None:
        """Simulated moves complete within their call: nothing to halt."""

    def close(self) -> None:
        """Release the device; later commands fail."""
        self._closed = True

    def _ready(self, command: str) -> None:
        if self._closed:
            raise DeviceFault(self._name, command, None, "the device is closed")

    def _camera(self, camera: str) -> str:
        if camera not in self._world.views:
            known = ", ".join(self._world.views)
            raise DeviceFault(
                self._name, "connect", None, f"the bench has no camera {camera!r} (cameras: {known})"
            )
        return camera

    def _travel(self, distance: float, speed: float | None) -> None:
        if speed is not None and distance > 0:
            self._clock.sleep(distance / speed)


def _numbers(value: Sequence[float], n: int, device_name: str, command: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        out = ()
    if len(out) != n:
        raise DeviceFault(device_name, command, None, f"expected {n} numbers, got {value!r}")
    return out


class _Stage(_SimDevice):
    """A focus stage or platform: a simulated stall refuses moves and sets a warning flag."""

    def __init__(self, params: _Params, ctx: DeviceContext, fault: StageFaultParams | None) -> None:
        super().__init__(params, ctx, fault)
        self._flag = fault.flag if fault is not None else "FS"

    def _stalled(self, command: str) -> None:
        """Refuse ``command`` (nothing moves) while the stall is on or trips on it."""
        if self._fault.refuses():
            raise DeviceFault(
                self._name, command, None, f"stalled: warning flag {self._flag} (simulated fault)"
            )

    def warning_flags(self) -> tuple[str, ...]:
        """``(flag,)`` while the simulated stall is on, ``()`` otherwise."""
        return (self._flag,) if self._fault.active() else ()


class SimCameraParams(_Params):
    """Parameters of sim.camera."""

    camera: str = Field(description="Which camera of the bench this is (L or R by default).")
    frame_time_s: float = Field(
        0.0, ge=0, description="Simulated exposure and readout time of one frame, spent on the run's clock."
    )
    fault: FaultParams | None = Field(
        None, description="A simulated fault: no frame is delivered while it lasts. None: no fault."
    )


@device("sim.camera", params=SimCameraParams, simulated=True)
class SimCamera(_SimDevice):
    """A simulated microscope camera: renders the bench as its camera sees it."""

    def __init__(self, params: SimCameraParams, ctx: DeviceContext) -> None:
        super().__init__(params, ctx, params.fault)
        self._cam = self._camera(params.camera)
        self._frame_time_s = params.frame_time_s

    def image_size_px(self) -> tuple[int, int]:
        """``(width, height)`` of every frame, in pixels."""
        return self._world.views[self._cam].size

    def grab(self) -> Frame:
        """Render one frame (``uint8``, or ``uint16`` beyond 8 bits), shape ``(height, width)``."""
        self._ready("grab")
        if self._fault.refuses():  # no world.grab: the frame number is not used up
            raise DeviceFault(self._name, "grab", None, "no frame delivered (simulated fault)")
        self._clock.sleep(self._frame_time_s)
        seq = self._world.frame_count(self._cam)
        image = self._world.grab(self._cam)
        meta = {
            "camera": self._cam,
            "sequence": seq,
            "bit_depth": self._world.bit_depth(self._cam),
            "simulated": True,
        }
        self._fault.succeeded()
        return Frame(image, self._clock.wall(), meta)

    def delivering(self) -> bool:
        """False while the simulated fault is on (grabs fail)."""
        return not self._fault.active()


class SimFocusStageParams(_Params):
    """Parameters of sim.focus_stage."""

    camera: str = Field(description="The camera whose focus this stage moves (L or R).")
    speed_um_per_s: float | None = Field(None, gt=0, description="Simulated speed; None: moves are instant.")
    fault: StageFaultParams | None = Field(
        None, description="A simulated stall: moves are refused while it lasts. None: no fault."
    )


@device("sim.focus_stage", params=SimFocusStageParams, simulated=True)
class SimFocusStage(_Stage):
    """A simulated focus stage moving one camera along its optical axis (position = focal
    plane depth, um; positive away from the camera)."""

    def __init__(self, params: SimFocusStageParams, ctx: DeviceContext) -> None:
        super().__init__(params, ctx, params.fault)
        self._cam = self._camera(params.camera)
        self._speed = params.speed_um_per_s

    def move_to(self, position_um: float) -> None:
        """Move to ``position_um``; :class:`LimitError` outside the limits (nothing moves), a
        :class:`DeviceFault` while the simulated stall is on (nothing moves)."""
        command = f"move_to({position_um!r})"
        self._ready(command)
        (target,) = _numbers([position_um], 1, self._name, command)
        self._stalled(command)
        before = self._world.focus_um(self._cam)
        self._world.move_focus(self._cam, target, self._name)
        self._travel(abs(target - before), self._speed)
        self._fault.succeeded()

    def position_um(self) -> float:
        """The current position (um)."""
        return self._world.focus_um(self._cam)

    def limits_um(self) -> Range:
        """``(low, high)`` travel limits (um)."""
        return self._world.focus_limits[self._cam]


class SimManipulatorParams(_Params):
    """Parameters of sim.manipulator."""

    speed_um_per_s: float | None = Field(None, gt=0, description="Simulated speed; None: moves are instant.")
    fault: ManipulatorFaultParams | None = Field(
        None, description="A simulated knock: the reading is offset while it lasts. None: no fault."
    )


@device("sim.manipulator", params=SimManipulatorParams, simulated=True)
class SimManipulator(_SimDevice):
    """The simulated 3-axis manipulator holding the tube; its reading is the tip (M, um)."""

    def __init__(self, params: SimManipulatorParams, ctx: DeviceContext) -> None:
        super().__init__(params, ctx, params.fault)
        self._speed = params.speed_um_per_s
        self._offset = params.fault.offset_um if params.fault is not None else (0.0, 0.0, 0.0)

    def move_to(self, position_um: Vec3) -> None:
        """Move the tip to ``position_um`` (rounded to the resolution); :class:`LimitError`
        outside the travel limits (nothing moves)."""
        command = f"move_to({tuple(position_um)!r})"
        self._ready(command)
        x, y, z = _numbers(position_um, 3, self._name, command)
        before = self._world.manipulator_um()
        self._world.move_manipulator((x, y, z), self._name)
        after = self._world.manipulator_um()
        self._travel(sum((a - b) ** 2 for a, b in zip(after, before, strict=True)) ** 0.5, self._speed)
        self._fault.succeeded()

    def move_by(self, delta_um: Vec3) -> None:
        """Move by ``delta_um`` from where the tip is (a knock's offset is not added)."""
        dx, dy, dz = _numbers(delta_um, 3, self._name, f"move_by({tuple(delta_um)!r})")
        x, y, z = self._world.manipulator_um()
        self.move_to((x + dx, y + dy, z + dz))

    def position_um(self) -> Vec3:
        """The current reading (um, M): the tip, plus the offset while a simulated knock is on."""
        x, y, z = self._world.manipulator_um()
        if not self._fault.active():
            return (x, y, z)
        dx, dy, dz = self._offset
        return (x + dx, y + dy, z + dz)

    def warning_flags(self) -> tuple[str, ...]:
        """``()``: a knock sets no flag."""
        return ()

    def limits_um(self) -> tuple[Range, Range, Range]:
        """``(low, high)`` travel limits of x, y and z (um)."""
        return self._world.manipulator_limits()


class SimPlatformParams(_Params):
    """Parameters of sim.platform."""

    speed_deg_per_s: float | None = Field(None, gt=0, description="Simulated speed; None: turns are instant.")
    fault: StageFaultParams | None = Field(
        None, description="A simulated stall: turns are refused while it lasts. None: no fault."
    )


@device("sim.platform", params=SimPlatformParams, simulated=True)
class SimPlatform(_Stage):
    """The simulated two-axis rotary platform turning the sphere about manipulator x and y."""

    def __init__(self, params: SimPlatformParams, ctx: DeviceContext) -> None:
        super().__init__(params, ctx, params.fault)
        self._speed = params.speed_deg_per_s

    def rotate_to(self, angles_deg: tuple[float, float]) -> None:
        """Turn to absolute ``(theta_x, theta_y)`` deg; :class:`LimitError` outside the limits, a
        :class:`DeviceFault` while the simulated stall is on (nothing moves in either case)."""
        command = f"rotate_to({tuple(angles_deg)!r})"
        self._ready(command)
        tx, ty = _numbers(angles_deg, 2, self._name, command)
        self._stalled(command)
        bx, by = self._world.platform_deg()
        self._world.rotate_platform((tx, ty), self._name)
        self._travel(max(abs(tx - bx), abs(ty - by)), self._speed)
        self._fault.succeeded()

    def angles_deg(self) -> tuple[float, float]:
        """The current ``(theta_x, theta_y)`` (deg)."""
        return self._world.platform_deg()

    def limits_deg(self) -> tuple[Range, Range]:
        """``(low, high)`` limits of theta_x and theta_y (deg)."""
        return self._world.platform_limits()

    def stacking(self) -> Stacking:
        """``"Rx.Ry"``: R = Rx(theta_x) @ Ry(theta_y); ``"Ry.Rx"``: R = Ry(theta_y) @ Rx(theta_x)."""
        return self._world.params.platform.stacking


@hookimpl
def microalign_register_devices(register: Callable[[Any], None]) -> None:
    """Register the sim.* device types."""
    for cls in (SimBench, SimCamera, SimFocusStage, SimManipulator, SimPlatform):
        register(cls)


if TYPE_CHECKING:  # mypy proves the sim devices satisfy their Protocols structurally
    from microalign.engine.protocols import (
        Camera,
        FocusStage,
        GroundTruth,
        Manipulator,
        Platform,
        Warnings,
    )

    _camera: type[Camera] = SimCamera
    _focus: type[FocusStage] = SimFocusStage
    _manipulator: type[Manipulator] = SimManipulator
    _platform: type[Platform] = SimPlatform
    _truth: type[GroundTruth] = SimBench
    _warn_focus: type[Warnings] = SimFocusStage
    _warn_manipulator: type[Warnings] = SimManipulator
    _warn_platform: type[Warnings] = SimPlatform
