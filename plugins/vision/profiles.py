"""Intensity profiles along rays, sampled sub-pixel, and the levels and crossings read from them.

Pixel conventions: images are row-major ``(v, u)`` arrays; pixel centres are at integer
``(u, v)``, so the centre of the top-left pixel is ``(0, 0)``. Rays are laid out in micrometres
(``x = u k_x``, ``y = v k_y``) because the objects are round in micrometres, not in pixels
(docs/method.md: with k_x = 0.310 and k_y = 0.313 a sphere is an ellipse of axis ratio 0.99 in px).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from microalign.engine import MeasurementError

__all__ = ["MIN_FRAME_PX", "Rays", "as_float_image", "half_level_crossing", "sample_rays"]

F64 = NDArray[np.float64]


MIN_FRAME_PX = 32
"""The smallest frame side a detector works on: a 20 um hole alone is ~65 px across."""


def as_float_image(image: NDArray[np.generic]) -> NDArray[np.float32]:
    """The image as ``float32`` in ``[0, 1]`` of its type's full scale (8- or 16-bit).

    Raises :class:`MeasurementError` for what no detector can measure in: not one grey
    channel, under :data:`MIN_FRAME_PX` on a side, or not a number type."""
    if image.ndim != 2:
        raise MeasurementError(
            f"expected a 2-D grayscale frame, got one of shape {image.shape} (a colour camera: convert "
            "it to grey in the camera's settings or device)"
        )
    if min(image.shape) < MIN_FRAME_PX:
        h, w = image.shape
        raise MeasurementError(
            f"the frame is {w} x {h} px: too small to measure in (at least {MIN_FRAME_PX} px a side)"
        )
    if image.dtype.kind not in "uif":
        raise MeasurementError(f"the frame's pixels are {image.dtype}, not numbers")
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    if image.dtype == np.uint16:
        return image.astype(np.float32) / 65535.0
    return image.astype(np.float32)


@dataclass(frozen=True)
class Rays:
    """``K`` rays, each sampled at ``S`` offsets ``s`` (um) from a base point along a unit
    direction, both in micrometre coordinates; ``scale`` is ``(k_x, k_y)``."""

    base_um: F64  # (K, 2)
    direction: F64  # (K, 2), unit, in um space
    offsets_um: F64  # (S,)
    scale: tuple[float, float]

    def points_px(self, s_um: F64) -> F64:
        """Pixel positions ``(K, 2)`` of offset ``s_um[k]`` along ray ``k``."""
        p = self.base_um + self.direction * s_um[:, None]
        return np.column_stack([p[:, 0] / self.scale[0], p[:, 1] / self.scale[1]])

    def grid_px(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """``(u, v)`` sample maps, each ``(K, S)`` float32, for :func:`cv2.remap`."""
        p = self.base_um[:, None, :] + self.direction[:, None, :] * self.offsets_um[None, :, None]
        return (
            (p[..., 0] / self.scale[0]).astype(np.float32),
            (p[..., 1] / self.scale[1]).astype(np.float32),
        )


def sample_rays(
    image: NDArray[np.float32],
    rays: Rays,
    grid: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None,
) -> tuple[F64, NDArray[np.bool_]]:
    """Bicubic samples ``(K, S)`` of ``image`` along the rays, and which rays stay at least two
    pixels inside the image over their whole length (cubic interpolation needs the margin).
    ``grid`` is ``rays.grid_px()`` when already computed (sampling a stack of frames)."""
    mu, mv = grid or rays.grid_px()
    h, w = image.shape
    inside = (
        (mu.min(axis=1) >= 2) & (mv.min(axis=1) >= 2) & (mu.max(axis=1) <= w - 3) & (mv.max(axis=1) <= h - 3)
    )
    values = cv2.remap(image, mu, mv, interpolation=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    return values.astype(np.float64), inside


def half_level_crossing(offsets: F64, profile: F64, high: float, low: float) -> float | None:
    """Where ``profile`` first falls through the mid level between ``high`` and ``low``, by
    linear interpolation between the two samples around it; ``None`` if it never does.

    For a blurred step (an erf) the half-level crossing is the step's position whatever the
    blur, which is why it is used for silhouettes rather than the gradient peak (biased by the
    sampling phase on sharp edges)."""
    mid = 0.5 * (high + low)
    below = profile < mid
    if not below.any() or below[0]:
        return None
    i = int(np.argmax(below))
    y0, y1 = profile[i - 1], profile[i]
    t = (y0 - mid) / (y0 - y1)
    return float(offsets[i - 1] + t * (offsets[i] - offsets[i - 1]))
