"""A camera read through OpenCV's ``cv2.VideoCapture`` (``opencv.camera``).

The source is a camera index (``0``), a video file or an image sequence (``frames/f_%03d.png``;
relative paths are resolved against the recipe's folder), a device node (``/dev/video2``), a
stream URL (``rtsp://``, ``http://``) or, with ``api: gstreamer``, a pipeline. Every frame is
returned grayscale, 2-D ``uint8`` (``uint16`` when the source gives 16 bits), shape
``(height, width)``; colour frames are converted with ``cv2.cvtColor``::

    devices:
      cam_top:
        use: opencv.camera
        with: {source: 0, api: v4l2, width: 1280, height: 960, exposure: 100, flush_frames: 2}
        fake: {use: sim.camera, with: {camera: L}}
      replay:
        use: opencv.camera
        with: {source: takes/approach.avi, loop: true}

``width``/``height`` are requested, then checked: a backend giving another size fails ``open``.
``exposure`` and ``gain`` are set and read back; a backend that refuses them is logged as a
warning and the frames' ``meta`` say so (``exposure_accepted: false``). ``flush_frames`` frames
are read and dropped before each grab, since a live camera hands out frames it buffered before a
stage moved. OpenCV is imported when the camera opens, never when a recipe is validated.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from microalign.engine import DeviceContext, DeviceFault, TransportError, device
from microalign.engine.hookspecs import hookimpl
from microalign.engine.protocols import Frame

if TYPE_CHECKING:  # OpenCV and numpy load when the camera opens, not on validation
    import cv2
    import numpy as np
    from numpy.typing import NDArray

__all__ = ["API_CONSTANTS", "OpenCVCamera", "OpenCVCameraParams", "Source", "resolve_source", "to_gray"]

log = logging.getLogger("microalign.devices.opencv_camera")

Api = Literal["any", "v4l2", "ffmpeg", "gstreamer", "images", "mjpeg", "dshow", "msmf", "avfoundation"]
API_CONSTANTS: dict[str, str] = {
    "any": "CAP_ANY",
    "v4l2": "CAP_V4L2",
    "ffmpeg": "CAP_FFMPEG",
    "gstreamer": "CAP_GSTREAMER",
    "images": "CAP_IMAGES",
    "mjpeg": "CAP_OPENCV_MJPEG",
    "dshow": "CAP_DSHOW",
    "msmf": "CAP_MSMF",
    "avfoundation": "CAP_AVFOUNDATION",
}
"""Backend names of the ``api`` parameter and the ``cv2`` constants they stand for."""

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


class OpenCVCameraParams(BaseModel):
    """Parameters of opencv.camera."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    source: int | Annotated[str, StringConstraints(min_length=1)] = Field(
        description="Camera index (0, 1, ...), video file or image sequence (relative to the recipe), or stream URL."
    )
    api: Api = Field("any", description="Backend: any (OpenCV picks), v4l2, ffmpeg, gstreamer, images, ...")
    width: int | None = Field(
        None, gt=0, description="Width to request (px); open fails if the backend gives another."
    )
    height: int | None = Field(
        None, gt=0, description="Height to request (px); open fails if another is given."
    )
    exposure: float | None = Field(
        None, description="CAP_PROP_EXPOSURE to set (backend units); a refusal warns."
    )
    gain: float | None = Field(None, description="CAP_PROP_GAIN to set (backend units); a refusal warns.")
    flush_frames: int = Field(
        0, ge=0, le=1000, description="Frames read and dropped before each grab (stale buffers)."
    )
    loop: bool = Field(False, description="Rewind a video file at its end instead of failing.")
    timeout_s: float = Field(
        5.0, gt=0, le=3600, description="Longest wait to open or read a frame (s), if supported."
    )


@dataclass(frozen=True)
class Source:
    """What ``cv2.VideoCapture`` is given and how messages name it.

    ``kind`` is ``index`` (a camera number), ``path`` (a file, image sequence or device node,
    made absolute), ``url`` (a stream) or ``pipeline`` (a GStreamer pipeline string).
    """

    kind: Literal["index", "path", "url", "pipeline"]
    target: int | str
    label: str

    @property
    def path(self) -> Path | None:
        """The absolute path of a ``path`` source."""
        return Path(str(self.target)) if self.kind == "path" else None

    @property
    def is_sequence(self) -> bool:
        """A printf-style image sequence (``f_%03d.png``), read by the images backend."""
        return self.kind == "path" and "%" in Path(str(self.target)).name

    def is_file(self) -> bool:
        """A video file or image sequence (it has a position and an end), not a live camera."""
        path = self.path
        return path is not None and (self.is_sequence or path.is_file())


def resolve_source(source: int | str, api: str, recipe_dir: Path) -> Source:
    """Classify ``source``; a relative path is resolved against ``recipe_dir``."""
    if isinstance(source, int):
        return Source("index", source, f"camera {source}")
    if _URL.match(source):
        return Source("url", source, source)
    if api == "gstreamer" and "!" in source:
        return Source("pipeline", source, f"pipeline {source!r}")
    path = Path(source).expanduser()
    if not path.is_absolute():
        path = recipe_dir / path
    resolved = str(path.resolve())
    return Source("path", resolved, resolved)


def to_gray(image: NDArray[Any]) -> NDArray[np.generic]:
    """``image`` as a grayscale 2-D array of the same dtype (``uint8`` or ``uint16``), shape ``(h, w)``.

    ``(h, w, 3)`` is taken as BGR and ``(h, w, 4)`` as BGRA (OpenCV's order) and converted with
    ``cv2.cvtColor``; ``(h, w)`` and ``(h, w, 1)`` pass through. Raise ``ValueError`` otherwise.
    """
    import cv2
    import numpy as np

    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"frames of dtype {image.dtype} are not supported (uint8 or uint16 only)")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = np.asarray(cv2.cvtColor(image, code))
    elif image.ndim != 2:
        raise ValueError(f"frames of shape {image.shape} are not images (expected (h, w) or (h, w, 3))")
    return np.ascontiguousarray(image)


@dataclass(frozen=True)
class _Control:
    """A camera property set at open and read back."""

    readback: float | None
    accepted: bool


@device("opencv.camera", params=OpenCVCameraParams)
class OpenCVCamera:
    """A camera, video file, image sequence or stream read through OpenCV's VideoCapture."""

    def __init__(self, params: OpenCVCameraParams, ctx: DeviceContext) -> None:
        self._params = params
        self._name = ctx.name
        self._clock = ctx.clock
        self._source = resolve_source(params.source, params.api, ctx.recipe_dir)
        self._cap: cv2.VideoCapture | None = None
        self._closed = False
        self._backend = ""
        self._is_file = False
        self._size: tuple[int, int] | None = None
        self._sequence = 0
        self._read_since_rewind = 0
        self._exposure: _Control | None = None
        self._gain: _Control | None = None

    # ------------------------------------------------------------------ Device
    def open(self) -> None:
        """Open the source, apply size, exposure and gain, and learn the frame size."""
        self.close()
        self._closed = False
        self._size = None
        self._read_since_rewind = 0
        self._check_path()
        self._is_file = self._source.is_file()
        cap = self._open_capture()
        self._cap = cap
        try:
            self._backend = cap.getBackendName()
            self._configure(cap)
        except BaseException:
            self.close()
            self._size = None
            raise
        width, height = self.image_size_px()
        log.info(
            "device %r: opened %s (%s, %d x %d px)",
            self._name,
            self._source.label,
            self._backend,
            width,
            height,
        )

    def stop(self) -> None:
        """A camera has nothing to halt; never raises."""

    def close(self) -> None:
        """Release the capture; later grabs fail until ``open()`` runs again."""
        cap, self._cap = self._cap, None
        self._closed = True
        if cap is not None:
            try:
                cap.release()
            except Exception as exc:  # close must release what it can and go on
                log.warning("device %r: releasing %s failed: %s", self._name, self._source.label, exc)

    # ------------------------------------------------------------------ Camera
    def image_size_px(self) -> tuple[int, int]:
        """``(width, height)`` of every frame, in pixels, known once the camera is open."""
        if self._size is None:
            raise DeviceFault(
                self._name,
                "image_size_px",
                None,
                "the camera is not open: its size is known once open() has run",
            )
        return self._size

    def grab(self) -> Frame:
        """Drop ``flush_frames`` frames, read one and return it grayscale, shape ``(h, w)``."""
        import numpy as np

        cap = self._ready("grab")
        for _ in range(self._params.flush_frames):
            self._next(cap, decode=False)
        raw = self._next(cap, decode=True)
        try:
            image = to_gray(np.asarray(raw))
        except ValueError as exc:
            raise DeviceFault(
                self._name, "grab", None, f"{self._source.label} gave a frame it cannot use: {exc}"
            ) from None
        width, height = self.image_size_px()
        if image.shape != (height, width):
            raise DeviceFault(
                self._name,
                "grab",
                f"{image.shape[1]} x {image.shape[0]}",
                f"the frame size changed from {width} x {height} px since open",
            )
        meta = self._meta(cap, image)
        self._sequence += 1
        return Frame(image, self._clock.wall(), meta)

    # ------------------------------------------------------------------ opening
    def _check_path(self) -> None:
        path = self._source.path
        if path is None:
            return
        given = self._params.source
        if self._source.is_sequence:
            if not path.parent.is_dir():
                raise TransportError(
                    self._name, "open", None, f"no folder {path.parent} for the image sequence {given!r}"
                )
        elif not path.exists():
            hint = f"; for camera {given} write the number unquoted" if str(given).isdigit() else ""
            raise TransportError(
                self._name,
                "open",
                None,
                f"no such file: {path} (source {given!r}, relative to the recipe's folder){hint}",
            )

    def _api_id(self) -> int:
        import cv2

        name = self._params.api
        api = int(getattr(cv2, API_CONSTANTS[name], -1))  # a constant missing on this platform
        if name != "any" and (api < 0 or not cv2.videoio_registry.hasBackend(api)):
            names = sorted(
                {cv2.videoio_registry.getBackendName(b) for b in cv2.videoio_registry.getBackends()}
            )
            raise TransportError(
                self._name,
                "open",
                None,
                f"this OpenCV has no {name!r} backend (it has {', '.join(names)}); choose another api",
            )
        return api

    def _open_capture(self) -> cv2.VideoCapture:
        import cv2

        api = self._api_id()
        ms = max(1, round(self._params.timeout_s * 1000))
        # FFmpeg takes open/read timeouts as open parameters; other backends refuse to open with
        # parameters they do not know, so they get them (if at all) as properties afterwards.
        with_timeouts = self._params.api == "ffmpeg" or (
            self._params.api == "any" and self._source.kind == "url"
        )
        target = self._source.target
        try:
            if with_timeouts:
                timeouts = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
                cap = cv2.VideoCapture(target, api, timeouts)
            else:
                cap = cv2.VideoCapture(target, api)
        except cv2.error as exc:
            raise TransportError(
                self._name, "open", None, self._did_not_open(f"OpenCV raised {exc}")
            ) from None
        if not cap.isOpened():
            cap.release()
            raise TransportError(self._name, "open", None, self._did_not_open(self._hint()))
        if not with_timeouts and not self._is_file and not cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms):
            log.info(
                "device %r: backend %s takes no read timeout; timeout_s does not apply",
                self._name,
                cap.getBackendName(),
            )
        return cap

    def _did_not_open(self, why: str) -> str:
        return f"{self._source.label} did not open with backend {self._params.api!r}: {why}"

    def _hint(self) -> str:
        kind = self._source.kind
        if kind == "index":
            return "is the camera plugged in and not used by another program? (or try another api)"
        if kind == "url":
            return "is the stream up and the address right?"
        if kind == "pipeline":
            return "check the pipeline with gst-launch-1.0 (it must end in appsink)"
        return "is it a video or image format this OpenCV can read? (or try another api)"

    def _configure(self, cap: cv2.VideoCapture) -> None:
        import cv2

        p = self._params
        if p.width is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, p.width)
        if p.height is not None:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, p.height)
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if width <= 0 or height <= 0:  # some streams only know their size once a frame came
            ok, first = cap.read()
            if not ok or first is None:
                raise TransportError(
                    self._name, "open", None, f"{self._source.label} opened but gave no frame"
                )
            height, width = first.shape[:2]
            if self._is_file:
                self._rewind(cap)
        self._size = (int(width), int(height))
        if (p.width is not None and p.width != width) or (p.height is not None and p.height != height):
            asked = f"{p.width or 'any'} x {p.height or 'any'}"
            raise DeviceFault(
                self._name,
                "open",
                f"{width} x {height}",
                f"asked for {asked} px but {self._source.label} ({self._backend}) gives {width} x {height} px; "
                "choose a size the camera supports or leave width/height out",
            )
        if p.exposure is not None:
            self._exposure = self._set(cap, cv2.CAP_PROP_EXPOSURE, "exposure", p.exposure)
        if p.gain is not None:
            self._gain = self._set(cap, cv2.CAP_PROP_GAIN, "gain", p.gain)

    def _set(self, cap: cv2.VideoCapture, prop: int, what: str, value: float) -> _Control:
        ok = cap.set(prop, value)
        readback = float(cap.get(prop))
        accepted = ok and math.isclose(readback, value, rel_tol=0.01, abs_tol=1e-9)
        if not accepted:
            log.warning(
                "device %r: backend %s did not take %s=%g (set %s, reads back %g); frames use the camera's own %s",
                self._name,
                self._backend,
                what,
                value,
                "accepted" if ok else "refused",
                readback,
                what,
            )
        return _Control(readback if ok else None, accepted)

    # ------------------------------------------------------------------ reading
    def _ready(self, command: str) -> cv2.VideoCapture:
        if self._cap is None:
            state = "closed" if self._closed else "not open (open() has not run)"
            raise DeviceFault(self._name, command, None, f"the camera is {state}")
        return self._cap

    def _next(self, cap: cv2.VideoCapture, *, decode: bool) -> Any:
        """Read (``decode``) or skip one frame; at a file's end rewind if ``loop``, else fail."""
        ok, image = self._read(cap, decode)
        if not ok:
            self._at_end(cap)
            ok, image = self._read(cap, decode)
            if not ok:
                raise DeviceFault(
                    self._name, "grab", None, f"the video {self._source.label} gave no frame after rewinding"
                )
        self._read_since_rewind += 1
        return image

    @staticmethod
    def _read(cap: cv2.VideoCapture, decode: bool) -> tuple[bool, Any]:
        if decode:
            ok, image = cap.read()
            return ok and image is not None, image
        return cap.grab(), None

    def _at_end(self, cap: cv2.VideoCapture) -> None:
        """A read failed: a live source's failure, a video's end, or (``loop``) a rewind."""
        if not self._is_file:
            raise TransportError(
                self._name,
                "grab",
                None,
                f"{self._source.label} gave no frame (backend {self._backend}, timeout_s "
                f"{self._params.timeout_s:g}): is the camera unplugged, stalled or used elsewhere?",
            )
        frames = self._read_since_rewind
        if frames == 0:
            raise DeviceFault(
                self._name, "grab", None, f"the video {self._source.label} gave no frame at all"
            )
        if not self._params.loop:
            raise DeviceFault(
                self._name, "grab", None, f"the video ended after {frames} frames (set loop: true to rewind)"
            )
        self._rewind(cap)

    def _rewind(self, cap: cv2.VideoCapture) -> None:
        import cv2

        if not cap.set(cv2.CAP_PROP_POS_FRAMES, 0):
            raise DeviceFault(
                self._name, "grab", None, f"backend {self._backend} cannot rewind {self._source.label}"
            )
        self._read_since_rewind = 0

    def _meta(self, cap: cv2.VideoCapture, image: NDArray[np.generic]) -> dict[str, Any]:
        import cv2

        meta: dict[str, Any] = {
            "source": self._source.label,
            "sequence": self._sequence,
            "backend": self._backend,
            "bit_depth": int(image.dtype.itemsize * 8),
            "flushed": self._params.flush_frames,
        }
        if self._is_file:  # CAP_PROP_POS_FRAMES is the index of the next frame
            meta["frame_index"] = int(cap.get(cv2.CAP_PROP_POS_FRAMES)) - 1
        for what, control in (("exposure", self._exposure), ("gain", self._gain)):
            meta[what] = None if control is None else control.readback
            meta[f"{what}_accepted"] = None if control is None else control.accepted
        return meta


@hookimpl
def microalign_register_devices(register: Callable[[Any], None]) -> None:
    """Register the opencv.camera device type."""
    register(OpenCVCamera)


if TYPE_CHECKING:  # mypy proves the camera satisfies the Protocol structurally
    from microalign.engine.protocols import Camera

    _camera: type[Camera] = OpenCVCamera
