"""What a step (``StepContext``) and a device (``DeviceContext``) receive from the engine."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, TypeVar, cast

from microalign.engine._core.clock import Clock
from microalign.engine._core.errors import MicroalignError, RunAborted, StepTimeout
from microalign.engine._core.events import StepInfo
from microalign.engine._core.kinds import FOCUS_STAGE, MANIPULATOR, PLATFORM, MovingKind
from microalign.engine.protocols import Camera, Frame, GroundTruth, Stacking
from microalign.engine.values import (
    CameraFrame,
    Circle2D,
    Ellipse2D,
    Image,
    Line2D,
    LoggedValue,
    Points2D,
    Scalar,
    Text,
    Vector3D,
)

__all__ = ["Answer", "DeviceContext", "EmulationContext", "StepContext", "StepLogger"]

T = TypeVar("T")


def _lookup(devices: Mapping[str, object], name: str, kind: type[T], who: str) -> T:
    try:
        dev = devices[name]
    except KeyError:
        known = ", ".join(sorted(devices)) or "none"
        raise MicroalignError(f"{who}: no device named {name!r} (devices: {known})") from None
    if not isinstance(dev, kind):
        raise MicroalignError(
            f"{who}: device {name!r} ({type(dev).__name__}) does not provide {kind.__name__}"
        )
    return dev


@dataclass(frozen=True)
class Answer:
    """The operator's answer to a step's question."""

    yes: bool
    by: str
    """Who answered: ``terminal``, ``--yes`` or ``dry run``."""


class StepLogger:
    """Log intermediates of a step; every call reaches the observers (event log, Rerun, ...).

    Image points are ``(u, v)`` px; vectors are in the manipulator frame; angles in degrees.
    """

    def __init__(self, emit: Callable[[LoggedValue], None]) -> None:
        self._emit = emit

    def image(self, camera: str, image: Any, meta: Mapping[str, Any] | None = None) -> None:
        """A frame as the step saw it, shape ``(height, width)``."""
        self._emit(Image(camera, image, dict(meta or {})))

    def points(self, camera: str, label: str, points_uv: Any, radius_px: float = 1.5) -> None:
        """Feature points ``(N, 2)`` on a camera's image, and what they belong to."""
        self._emit(Points2D(camera, label, points_uv, radius_px))

    def circle(self, camera: str, label: str, center_uv: tuple[float, float], radius_px: float) -> None:
        """A fitted circle on a camera's image."""
        self._emit(Circle2D(camera, label, (float(center_uv[0]), float(center_uv[1])), float(radius_px)))

    def ellipse(
        self,
        camera: str,
        label: str,
        center_uv: tuple[float, float],
        half_axes_px: tuple[float, float],
        angle_deg: float = 0.0,
    ) -> None:
        """A fitted ellipse on a camera's image."""
        self._emit(
            Ellipse2D(
                camera,
                label,
                (float(center_uv[0]), float(center_uv[1])),
                (float(half_axes_px[0]), float(half_axes_px[1])),
                float(angle_deg),
            )
        )

    def line(self, camera: str, label: str, points_uv: Any) -> None:
        """A polyline ``(N, 2)`` on a camera's image."""
        self._emit(Line2D(camera, label, points_uv))

    def vector(
        self,
        name: str,
        vector: tuple[float, float, float],
        origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """A 3-D vector in the manipulator frame, drawn under ``/world/<name>``."""
        self._emit(Vector3D(name, _vec3(vector), _vec3(origin)))

    def frame(
        self,
        camera: str,
        rotation: Any,
        scale_um_per_px: tuple[float, float],
        image_size_px: tuple[int, int],
    ) -> None:
        """A camera's pose ``[n o a]`` and scales, drawn as a frustum in the 3-D view."""
        rows = tuple(_vec3(row) for row in rotation)
        self._emit(
            CameraFrame(
                camera,
                rows,
                (float(scale_um_per_px[0]), float(scale_um_per_px[1])),
                (int(image_size_px[0]), int(image_size_px[1])),
            )
        )

    def scalar(self, name: str, value: float, unit: str = "") -> None:
        """A number worth plotting; degrees (``unit="deg"``) go to ``/angles/<name>``."""
        self._emit(Scalar(name, float(value), unit))

    def text(self, text: str, level: str = "info") -> None:
        """A line for the run's log (debug, info, warning, error)."""
        if level not in ("debug", "info", "warning", "error"):
            raise ValueError(f"log level must be debug, info, warning or error, not {level!r}")
        self._emit(Text(text, level))  # type: ignore[arg-type]


def _vec3(v: Any) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in v)
    return (x, y, z)


class StepContext:
    """What a step's run function receives besides its params.

    ``device(name, Protocol)`` is the only way to hardware; ``log`` records intermediates;
    ``check_cancelled()`` should be called in long loops (every frame of a search): it raises
    when the run is aborted or the step's timeout has passed.
    """

    def __init__(
        self,
        step: StepInfo,
        devices: Mapping[str, object],
        clock: Clock,
        log: StepLogger,
        recipe_dir: Path,
        calibration_path: Path | None = None,
        deadline: float | None = None,
        cancelled: Callable[[], bool] = lambda: False,
        run_dir: Path | None = None,
        on_grab: Callable[[str, Frame], None] | None = None,
        on_move: Callable[[str, str, Any], None] | None = None,
        *,
        checkpoint: Callable[[], None] | None = None,
        ask: Callable[[str, list[str]], Answer] | None = None,
        upcoming: Callable[[], list[dict[str, Any]] | None] | None = None,
    ) -> None:
        self.step = step
        self.run_dir = run_dir
        """The run's record folder: where a step may write what it makes (a calibration file)."""
        self.clock = clock
        self.log = log
        self.recipe_dir = recipe_dir
        self.calibration_path = calibration_path
        self._devices = devices
        self._deadline = deadline
        self._cancelled = cancelled
        self._on_grab = on_grab
        self._on_move = on_move
        self._checkpoint = checkpoint
        self._ask = ask
        self._upcoming = upcoming

    def device(self, name: str, kind: type[T]) -> T:
        """The device ``name``, checked to provide ``kind`` (a Protocol of engine.protocols)."""
        who = f"step {self.step.id!r}"
        dev = _lookup(self._devices, name, object, who)
        if isinstance(dev, GroundTruth):
            raise MicroalignError(
                f"{who}: device {name!r} holds the simulation's ground truth and is not available "
                "to steps; use the cameras and stages it drives"
            )
        found = _lookup(self._devices, name, kind, who)
        if self._on_grab is not None and kind is Camera and isinstance(found, Camera):
            return cast(T, _RecordedCamera(name, found, self._on_grab))
        watched = _WATCHED.get(kind)
        if self._on_move is not None and watched is not None:
            return cast(T, watched(name, found, self._on_move))
        return found

    def check_cancelled(self) -> None:
        """A safe point: hold here while the run is paused; raise :class:`RunAborted` or
        :class:`StepTimeout` if the step must stop now (a ``watch:`` condition that trips here
        unwinds the step, to run it again once the condition clears)."""
        if self._checkpoint is not None:
            t0 = self.clock.monotonic()
            self._checkpoint()
            if self._deadline is not None:  # time spent paused does not count against timeout_s
                self._deadline += self.clock.monotonic() - t0
        if self._cancelled():
            raise RunAborted(f"step {self.step.id!r}: run aborted")
        if self._deadline is not None and self.clock.monotonic() > self._deadline:
            raise StepTimeout(f"step {self.step.id!r}: timeout passed")

    def ask(self, question: str, details: list[str] | None = None) -> Answer:
        """The operator's yes or no to ``question`` (``details``: lines shown first). A dry run
        and ``--yes`` answer yes; a step that asks must be declared ``asks_operator=True``."""
        if self._ask is None:
            raise MicroalignError(f"step {self.step.id!r}: there is no operator to ask here")
        return self._ask(question, list(details or []))

    def upcoming_moves(self) -> list[dict[str, Any]] | None:
        """The moves the pre-flight saw the steps after this one command, up to the next step
        that asks (``step``, ``device``, ``command``, ``target``); None without a pre-flight."""
        return None if self._upcoming is None else self._upcoming()


class _RecordedCamera:
    """A camera as a step sees it: every frame it grabs is also handed to the run (kept in the
    record with the devices' state). Everything else goes to the camera itself."""

    def __init__(self, name: str, camera: Camera, on_grab: Callable[[str, Frame], None]) -> None:
        self._name = name
        self._camera = camera
        self._on_grab = on_grab

    def grab(self) -> Frame:
        """Grab from the camera, and hand the frame to the run."""
        frame = self._camera.grab()
        self._on_grab(self._name, frame)
        return frame

    def image_size_px(self) -> tuple[int, int]:
        """The camera's frame size."""
        return self._camera.image_size_px()

    def open(self) -> None:
        """The engine opens devices; a step does not."""
        self._camera.open()

    def stop(self) -> None:
        """Stop the camera."""
        self._camera.stop()

    def close(self) -> None:
        """The engine closes devices; a step does not."""
        self._camera.close()

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._camera, attr)


class _Watched:
    """A moving device as a step sees it: every commanded target is told to the run (which
    records it and checks it against the limits it knows) before the device moves. There is one
    for each moving kind, handed to a step that asks for that kind's Protocol."""

    kind: ClassVar[MovingKind]

    def __init__(self, name: str, device: Any, on_move: Callable[[str, str, Any], None]) -> None:
        self._name = name
        self._device = device
        self._on_move = on_move

    def open(self) -> None:
        """The engine opens devices; a step does not."""
        self._device.open()

    def stop(self) -> None:
        """Stop the device."""
        self._device.stop()

    def close(self) -> None:
        """The engine closes devices; a step does not."""
        self._device.close()

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._device, attr)


class _WatchedFocusStage(_Watched):
    kind = FOCUS_STAGE

    def move_to(self, position_um: float) -> None:
        """Tell the run, then move."""
        self._on_move(self._name, "move_to", float(position_um))
        self._device.move_to(position_um)

    def position_um(self) -> float:
        """The device's reading."""
        return float(self._device.position_um())

    def limits_um(self) -> tuple[float, float]:
        """The device's limits."""
        lo, hi = self._device.limits_um()
        return lo, hi


class _WatchedManipulator(_Watched):
    kind = MANIPULATOR

    def move_to(self, position_um: tuple[float, float, float]) -> None:
        """Tell the run, then move."""
        self._on_move(self._name, "move_to", [float(v) for v in position_um])
        self._device.move_to(position_um)

    def move_by(self, delta_um: tuple[float, float, float]) -> None:
        """Tell the run the absolute target, then move."""
        here = self._device.position_um()
        self._on_move(
            self._name, "move_by", [float(a) + float(d) for a, d in zip(here, delta_um, strict=True)]
        )
        self._device.move_by(delta_um)

    def position_um(self) -> tuple[float, float, float]:
        """The device's reading."""
        x, y, z = self._device.position_um()
        return x, y, z

    def limits_um(self) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """The device's limits."""
        x, y, z = self._device.limits_um()
        return x, y, z


class _WatchedPlatform(_Watched):
    kind = PLATFORM

    def rotate_to(self, angles_deg: tuple[float, float]) -> None:
        """Tell the run, then turn."""
        self._on_move(self._name, "rotate_to", [float(a) for a in angles_deg])
        self._device.rotate_to(angles_deg)

    def angles_deg(self) -> tuple[float, float]:
        """The device's reading."""
        x, y = self._device.angles_deg()
        return x, y

    def limits_deg(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The device's limits."""
        x, y = self._device.limits_deg()
        return x, y

    def stacking(self) -> Stacking:
        """The device's stacking."""
        value: Stacking = self._device.stacking()
        return value


_WATCHED: dict[type, type[_Watched]] = {
    w.kind.protocol: w for w in (_WatchedManipulator, _WatchedPlatform, _WatchedFocusStage)
}
"""The proxy a step gets when it asks for a moving kind's Protocol."""


class DeviceContext:
    """What a device class receives besides its params: its name, the clock, the devices
    declared before it (a simulated camera finds its bench here) and the recipe's folder."""

    def __init__(
        self,
        name: str,
        devices: Mapping[str, object],
        clock: Clock,
        recipe_dir: Path,
    ) -> None:
        self.name = name
        self.clock = clock
        self.recipe_dir = recipe_dir
        self._devices = devices

    def device(self, name: str, kind: type[T]) -> T:
        """Another device of the run, checked to be of ``kind`` (a Protocol or a class)."""
        return _lookup(self._devices, name, kind, f"device {self.name!r}")


class EmulationContext:
    """What a device type's emulator receives under ``run --emulate``.

    ``shared`` holds emulators that several devices use (one per port of a daisy chain: the
    first device on a port starts it, the others add their axes); ``on_close`` registers what to
    do when the run ends (stop serving, close the pty), called after every device is closed.
    """

    def __init__(self, name: str, shared: dict[str, Any], closers: list[Callable[[], None]]) -> None:
        self.name = name
        self.shared = shared
        self._closers = closers

    def on_close(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` once the run's devices are closed (in reverse order of registration)."""
        self._closers.append(fn)
