"""A recipe's ``watch:`` conditions on device state, looked at by the runner.

Each condition is looked at before every step, at every safe point inside a step (each frame
of a focus search) and whenever a step fails with a device error:

- ``flags``: the device reports one of these warning flags (``warning_flags()``; ``[]``: any);
- ``frames``: the camera failed to deliver a frame (a step's grab raised a device error naming
  it); it clears when a probe ``grab()`` delivers one;
- ``inside``: the device's position lies outside the box.

A condition that holds is a :class:`Trip`; the runner then suspends the run (see
``Supervisor.suspend`` in supervisor.py): motion stops, the condition is looked at every ``poll_s`` until it clears
(or ``timeout_s`` passes and the run fails), and the interrupted step runs again.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from microalign.engine._core.errors import DeviceError
from microalign.engine._core.kinds import moving_kind_of
from microalign.engine._recipe.compiled import CompiledWatch
from microalign.engine.protocols import Camera, Warnings

__all__ = ["Trip", "Watcher"]


@dataclass(frozen=True)
class Trip:
    """A watch condition that holds: which, and why (for the record and the operator)."""

    watch: CompiledWatch
    reason: str


class Suspend(BaseException):
    """Raised at a safe point inside a step when a watch trips: unwinds the step."""

    def __init__(self, trip: Trip) -> None:
        super().__init__(trip.reason)
        self.trip = trip


class Watcher:
    """The run's watch conditions over its open devices."""

    def __init__(self, watches: tuple[CompiledWatch, ...], devices: Mapping[str, object]) -> None:
        self.watches = watches
        self.devices = devices
        self.trips: dict[str, int] = {}

    def __bool__(self) -> bool:
        return bool(self.watches)

    def tripped(self, error: BaseException | None = None) -> Trip | None:
        """The first condition that holds now (``error``: a step's failure, for ``frames``)."""
        for w in self.watches:
            reason = self.holds(w, error)
            if reason is not None:
                return Trip(w, reason)
        return None

    def holds(self, w: CompiledWatch, error: BaseException | None = None) -> str | None:
        """Why ``w`` holds now, or None. A device that fails to answer raises its error."""
        spec, dev = w.spec, self.devices.get(w.spec.device)
        if dev is None:
            return None
        if spec.flags is not None and isinstance(dev, Warnings):
            flags = tuple(dev.warning_flags())
            hit = [f for f in flags if not spec.flags or f in spec.flags]
            return f"warning flag{'s' if len(hit) > 1 else ''} {' '.join(hit)} set" if hit else None
        if spec.frames:
            if isinstance(error, DeviceError) and error.device == spec.device:
                return f"the camera delivered no frame ({error.reason})"
            return None
        if spec.inside is not None:
            return _outside(dev, spec.inside)
        return None

    def cleared(self, trip: Trip) -> bool:
        """Whether the tripped condition has cleared (a camera: a probe frame came)."""
        w = trip.watch
        if w.spec.frames:
            dev = self.devices.get(w.spec.device)
            if not isinstance(dev, Camera):
                return True
            try:
                dev.grab()
            except DeviceError:
                return False
            return True
        return self.holds(w) is None


def _outside(dev: object, box: list[list[float]]) -> str | None:
    kind = moving_kind_of(dev)
    if kind is None:
        return None
    out = kind.outside(kind.position(dev), box)
    if out is None:
        return None
    return f"{out.axis} = {out.value:.6g} {kind.unit} is outside the box [{out.low:g}, {out.high:g}]"


def describe(w: CompiledWatch) -> dict[str, Any]:
    """The condition as the record shows it."""
    spec = w.spec
    what = (
        {"flags": spec.flags}
        if spec.flags is not None
        else {"frames": True}
        if spec.frames
        else {"inside": spec.inside}
    )
    return {"watch": w.name, "device": spec.device, **what}
