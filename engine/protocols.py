"""Device Protocols: the only way a step sees hardware.

Each Protocol is one capability. Drivers, simulated devices and replay devices satisfy them
structurally (no inheritance needed); a step asks the context for ``ctx.device(name, Camera)``
and never imports a device module. Every member is a method, so ``issubclass(DeviceClass,
Camera)`` works on a class and capability mismatches are found when a recipe is validated.

Conventions: positions in micrometres, angles in degrees, images row-major ``(v, u)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

__all__ = [
    "Camera",
    "Device",
    "FocusStage",
    "Frame",
    "GroundTruth",
    "Manipulator",
    "Platform",
    "Reports",
    "Stacking",
    "Warnings",
]

Vec3 = tuple[float, float, float]
Range = tuple[float, float]
Stacking = Literal["Rx.Ry", "Ry.Rx"]
"""The platform's rotation as a matrix product applied to the sample: ``"Rx.Ry"`` means
``R = Rx(theta_x) @ Ry(theta_y)`` (the y rotation acts first on the sample's vectors)."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One grabbed image.

    ``image`` is a 2-D ``uint8`` or ``uint16`` array, shape ``(height, width)``, row-major
    ``(v, u)``. ``meta`` holds what the camera knows of itself (exposure, gain, sequence number).
    """

    image: NDArray[np.generic]
    timestamp_s: float
    meta: Mapping[str, Any] = field(default_factory=dict)


@runtime_checkable
class Device(Protocol):
    """What every device does: open, stop (a safe state at once), close."""

    def open(self) -> None:
        """Acquire the device (port, handle, stream); called once before the first step."""
        ...

    def stop(self) -> None:
        """Halt any motion now and leave the device in a safe state; must never raise."""
        ...

    def close(self) -> None:
        """Release the device; called once after ``stop()`` at the end of every run."""
        ...


@runtime_checkable
class Camera(Device, Protocol):
    """A camera that grabs grayscale frames."""

    def image_size_px(self) -> tuple[int, int]:
        """``(width, height)`` of every frame, in pixels."""
        ...

    def grab(self) -> Frame:
        """Expose and return one frame."""
        ...


@runtime_checkable
class FocusStage(Device, Protocol):
    """A one-axis stage moving a camera along its optical axis."""

    def move_to(self, position_um: float) -> None:
        """Move to ``position_um`` and return when the stage has settled."""
        ...

    def position_um(self) -> float:
        """The current position, read back from the device."""
        ...

    def limits_um(self) -> Range:
        """``(low, high)`` travel limits."""
        ...


@runtime_checkable
class Manipulator(Device, Protocol):
    """A three-axis translation stage (x, y, z in the manipulator frame)."""

    def move_to(self, position_um: Vec3) -> None:
        """Move to an absolute position and return when settled."""
        ...

    def move_by(self, delta_um: Vec3) -> None:
        """Move by a relative displacement and return when settled."""
        ...

    def position_um(self) -> Vec3:
        """The current position, read back from the device."""
        ...

    def limits_um(self) -> tuple[Range, Range, Range]:
        """``(low, high)`` travel limits of x, y and z."""
        ...


@runtime_checkable
class Platform(Device, Protocol):
    """A two-axis rotary platform turning the sample about the manipulator's x and y axes."""

    def rotate_to(self, angles_deg: tuple[float, float]) -> None:
        """Turn to absolute ``(theta_x, theta_y)`` and return when settled."""
        ...

    def angles_deg(self) -> tuple[float, float]:
        """The current ``(theta_x, theta_y)``, read back from the device."""
        ...

    def limits_deg(self) -> tuple[Range, Range]:
        """``(low, high)`` limits of theta_x and theta_y."""
        ...

    def stacking(self) -> Stacking:
        """How the two rotations compose (see :data:`Stacking`)."""
        ...


@runtime_checkable
class Warnings(Protocol):
    """A device that reports warning flags (a Zaber axis: ``FS`` stalled, ``WR`` not homed; a
    simulated device with a fault knob). A recipe's ``watch:`` block can suspend the run while
    one is set."""

    def warning_flags(self) -> tuple[str, ...]:
        """The flags set now, e.g. ``("FS",)``; ``()`` when none."""
        ...


@runtime_checkable
class GroundTruth(Protocol):
    """A simulated world that knows the truth. The runner reads it into the run record;
    the step context refuses to hand such a device to a step."""

    def truth(self) -> Mapping[str, Any]:
        """JSON-compatible ground truth (unit vectors in the manipulator frame, pixels, um)."""
        ...


@runtime_checkable
class Reports(Protocol):
    """A device with facts for the run record once the steps are done (a replay camera's set:
    how far the frames it served were from the positions asked). The runner reads ``report()``
    into ``summary.json``'s ``device_reports`` and records and prints each of its ``warnings``.
    It is asked after every device is stopped and closed: it reports what the device holds, and
    never talks to hardware."""

    def report(self) -> Mapping[str, Any]:
        """JSON-compatible facts; ``warnings``, if present, a list of lines for people."""
        ...
