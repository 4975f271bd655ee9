"""What a step can log: small frozen records that observers (event log, Rerun, console) receive.

Coordinates follow the house conventions: image points are ``(u, v)`` pixels, float; 3-D vectors
are in the manipulator frame; angles are degrees. Arrays are numpy arrays, never copied here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    Array = NDArray[np.floating[Any]]
else:
    Array = Any

__all__ = [
    "CameraFrame",
    "Circle2D",
    "Ellipse2D",
    "GrabbedFrame",
    "Image",
    "Line2D",
    "LoggedValue",
    "Points2D",
    "Scalar",
    "Text",
    "Vector3D",
]


@dataclass(frozen=True, eq=False)
class Image:
    """A camera frame as the step saw it. ``image`` has shape ``(height, width)``."""

    camera: str
    image: Any
    meta: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Points2D:
    """Image points ``(N, 2)`` as ``(u, v)`` px, with what they belong to (``label``)."""

    camera: str
    label: str
    points_uv: Array
    radius_px: float = 1.5


@dataclass(frozen=True, eq=False)
class Circle2D:
    """A circle on a camera's image, in pixels."""

    camera: str
    label: str
    center_uv: tuple[float, float]
    radius_px: float


@dataclass(frozen=True, eq=False)
class Ellipse2D:
    """An ellipse on a camera's image: centre, half axes (px) and the first axis' angle (deg,
    from the u axis towards v)."""

    camera: str
    label: str
    center_uv: tuple[float, float]
    half_axes_px: tuple[float, float]
    angle_deg: float = 0.0


@dataclass(frozen=True, eq=False)
class Line2D:
    """A polyline ``(N, 2)`` on a camera's image, ``(u, v)`` px."""

    camera: str
    label: str
    points_uv: Array


@dataclass(frozen=True, eq=False)
class Vector3D:
    """A 3-D vector in the manipulator frame (um for positions, unit for directions)."""

    name: str
    vector: tuple[float, float, float]
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """A camera's pose: ``rotation`` is ``[n o a]`` (columns in the manipulator frame), with its
    pixel scales (um/px) and image size (px): drawn as a frustum in the 3-D view."""

    camera: str
    rotation: tuple[tuple[float, float, float], ...]
    scale_um_per_px: tuple[float, float]
    image_size_px: tuple[int, int]


@dataclass(frozen=True, eq=False)
class Scalar:
    """A number worth plotting over the run. Degrees go to ``/angles/<name>``."""

    name: str
    value: float
    unit: str = ""


@dataclass(frozen=True, eq=False)
class Text:
    """A line for the run's log."""

    text: str
    level: Literal["debug", "info", "warning", "error"] = "info"


@dataclass(frozen=True, eq=False)
class GrabbedFrame:
    """A frame a step grabbed, with the state of every moving device when it was taken: what
    the run record keeps of each frame (``frames/``), and what replay serves back."""

    seq: int
    """Position of this frame among the run's grabs (0, 1, 2, ...)."""
    camera: str
    """The camera device's name in the recipe."""
    image: Any
    timestamp_s: float
    meta: Mapping[str, Any]
    state: Mapping[str, Any]
    """Device name -> position read back: um for a focus stage, [x, y, z] um for a manipulator,
    [theta_x, theta_y] deg for a platform."""


LoggedValue = Image | Points2D | Circle2D | Ellipse2D | Line2D | Vector3D | CameraFrame | Scalar | Text
