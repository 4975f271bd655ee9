"""The kinds of device the engine tells apart, in one table: :data:`KINDS`.

A device's kind is the first kind in :data:`KINDS` whose Protocol it satisfies. The order
matters because the Protocols overlap: a manipulator has a focus stage's ``position_um`` too
(and its ``move_to`` and ``limits_um``), so the manipulator comes first. Everything the engine
does with a device by its kind is read here: the name the run record gives it, its axes and
their unit, how its position and limits are read, how a position is checked against limits,
and how a recorded position is restored. The runner, the ``watch:`` conditions, the recipe
checker, the pre-flight and the step context therefore always agree on it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

from microalign.engine.protocols import Camera, FocusStage, GroundTruth, Manipulator, Platform

if TYPE_CHECKING:
    from microalign.engine._core.registry import DeviceType

__all__ = [
    "CAMERA",
    "FOCUS_STAGE",
    "KINDS",
    "MANIPULATOR",
    "MOVING",
    "PLATFORM",
    "DeviceKind",
    "MovingKind",
    "Outside",
    "kind_of",
    "moving_kind_of",
    "moving_kind_of_type",
]


@dataclass(frozen=True)
class DeviceKind:
    """A kind of device: its Protocol, and its name in the run record (the ``kind`` of each
    device the record describes)."""

    name: str
    protocol: type


class Outside(NamedTuple):
    """An axis whose value lies outside its ``[low, high]`` range."""

    axis: str
    value: float
    low: float
    high: float


@dataclass(frozen=True)
class MovingKind(DeviceKind):
    """A kind of device that moves: its axes, their unit, and how it is read and moved.

    ``position`` reads one value per axis. ``limits`` reads the limits as the device gives them
    (one ``(low, high)`` for a one-axis device, one per axis otherwise), the form the run record
    and the pre-flight keep. ``move_to`` commands an absolute position, one value per axis.
    """

    axes: tuple[str, ...]
    unit: str
    position: Callable[[Any], tuple[float, ...]] = field(repr=False)
    limits: Callable[[Any], Any] = field(repr=False)
    move_to: Callable[[Any, tuple[float, ...]], None] = field(repr=False)

    def recorded(self, position: tuple[float, ...]) -> float | list[float]:
        """A position as the run record holds it: a number for a one-axis device, a list of one
        number per axis otherwise."""
        return position[0] if len(self.axes) == 1 else list(position)

    def from_record(self, value: Any) -> tuple[float, ...]:
        """A position the run record holds (see :meth:`recorded`), one float per axis."""
        return (float(value),) if len(self.axes) == 1 else tuple(float(v) for v in value)

    def ranges(self, limits: Any) -> list[Any]:
        """Limits as the device gives them (see :attr:`limits`), one ``(low, high)`` per axis."""
        return [limits] if len(self.axes) == 1 else list(limits)

    def outside(self, position: Sequence[float], ranges: Sequence[Sequence[float]]) -> Outside | None:
        """The first axis of ``position`` outside its range in ``ranges``, or None."""
        for axis, value, (low, high) in zip(self.axes, position, ranges, strict=False):
            if not low <= value <= high:
                return Outside(axis, value, low, high)
        return None


def _manipulator_position(device: Manipulator) -> tuple[float, ...]:
    return tuple(device.position_um())


def _manipulator_limits(device: Manipulator) -> tuple[tuple[float, float], ...]:
    return device.limits_um()


def _manipulator_move_to(device: Manipulator, position: tuple[float, ...]) -> None:
    x, y, z = position
    device.move_to((x, y, z))


def _platform_position(device: Platform) -> tuple[float, ...]:
    return tuple(device.angles_deg())


def _platform_limits(device: Platform) -> tuple[tuple[float, float], ...]:
    return device.limits_deg()


def _platform_move_to(device: Platform, position: tuple[float, ...]) -> None:
    theta_x, theta_y = position
    device.rotate_to((theta_x, theta_y))


def _focus_stage_position(device: FocusStage) -> tuple[float, ...]:
    return (device.position_um(),)


def _focus_stage_limits(device: FocusStage) -> tuple[float, float]:
    return device.limits_um()


def _focus_stage_move_to(device: FocusStage, position: tuple[float, ...]) -> None:
    (value,) = position
    device.move_to(value)


CAMERA = DeviceKind("camera", Camera)
MANIPULATOR = MovingKind(
    "manipulator",
    Manipulator,
    axes=("x", "y", "z"),
    unit="um",
    position=_manipulator_position,
    limits=_manipulator_limits,
    move_to=_manipulator_move_to,
)
PLATFORM = MovingKind(
    "platform",
    Platform,
    axes=("theta_x", "theta_y"),
    unit="deg",
    position=_platform_position,
    limits=_platform_limits,
    move_to=_platform_move_to,
)
FOCUS_STAGE = MovingKind(
    "focus_stage",
    FocusStage,
    axes=("position",),
    unit="um",
    position=_focus_stage_position,
    limits=_focus_stage_limits,
    move_to=_focus_stage_move_to,
)

KINDS: tuple[DeviceKind, ...] = (CAMERA, MANIPULATOR, PLATFORM, FOCUS_STAGE)
"""Every kind, in matching order: a camera first, a manipulator before a focus stage."""

MOVING: tuple[MovingKind, ...] = tuple(k for k in KINDS if isinstance(k, MovingKind))
"""The kinds that move, in the same order. A camera that also focuses is a camera to the run
record, and a focus stage to whatever reads, stops, watches or limits its motion."""


def kind_of(device: object) -> DeviceKind | None:
    """The kind of ``device`` (the first of :data:`KINDS` it satisfies), or None. The
    simulation's ground truth has no kind: it is the world, not a device a step may use."""
    if isinstance(device, GroundTruth):
        return None
    return next((k for k in KINDS if isinstance(device, k.protocol)), None)


def moving_kind_of(device: object) -> MovingKind | None:
    """The kind of motion of ``device`` (the first of :data:`MOVING` it satisfies), or None
    for a device that does not move and for the simulation's ground truth."""
    if isinstance(device, GroundTruth):
        return None
    return next((k for k in MOVING if isinstance(device, k.protocol)), None)


def moving_kind_of_type(dtype: DeviceType) -> MovingKind | None:
    """:func:`moving_kind_of` for the devices of ``dtype``, known before one is built (a recipe
    being checked, a driver whose limits the pre-flight needs)."""
    if dtype.provides(GroundTruth):
        return None
    return next((k for k in MOVING if dtype.provides(k.protocol)), None)
