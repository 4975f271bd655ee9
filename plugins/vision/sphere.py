"""Sub-pixel points on the sphere's silhouette.

In transmitted light the sphere's edge is a dark refraction band; the silhouette is the band's
*outer* side, the step from the bright background to the band (docs/method.md, "What makes
the automatic version hard"). :func:`find_sphere_edge` finds that step along rays normal to a rough
circle and returns one point per ray. Geometry is done in micrometres (``x = u k_x``,
``y = v k_y``), where the silhouette is a circle; the points are returned in pixels ``(u, v)``.

Two stages:

1. *Rough circle.* Strong gradient pixels (Sobel on a lightly smoothed frame) whose gradient
   points outwards, i.e. away from the darker side, vote in a seeded RANSAC over three-point
   circles of plausible radius. Only the outer edge of the band has the bright side outwards
   along its whole length, so the consensus picks it, not the band's inner edge.
2. *Refinement.* Along each ray (about one per ``ray_spacing_px`` of arc) the profile is sampled
   bicubically every 0.1 um from 8 um outside to 6 um inside the rough circle; the edge is the
   half-level crossing between the background just outside and the band's floor. For a blurred
   step that crossing is the step itself whatever the blur.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from microalign.engine import MeasurementError
from microalign.plugins.vision.profiles import Rays, as_float_image, half_level_crossing, sample_rays

__all__ = ["SphereEdge", "find_sphere_edge"]

F64 = NDArray[np.float64]
Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class SphereEdge:
    """Silhouette points of the sphere in one frame."""

    points_px: F64
    """``(N, 2)`` sub-pixel ``(u, v)`` points on the silhouette (outer side of the dark band)."""
    rough_center_px: tuple[float, float]
    """Centre of the rough circle the rays were laid out from."""
    rough_radius_um: float
    contrast: F64
    """``(N,)`` background minus band floor along each ray, as a fraction of full scale."""
    arc_deg: float
    """Angular extent of the points around the rough centre."""
    rays_tried: int


def find_sphere_edge(
    image: NDArray[np.generic],
    *,
    scale_um_per_px: tuple[float, float],
    radius_um: float = 250.0,
    radius_tolerance: float = 0.25,
    roi: Box | None = None,
    ray_spacing_px: float = 2.0,
    min_contrast: float = 0.15,
    seed: int = 0,
) -> SphereEdge:
    """Points on the sphere's silhouette in ``image`` (``(H, W)``, any focus near the equator).

    ``radius_um`` is the expected radius (within ``radius_tolerance`` as a fraction); ``roi``
    ``(u0, v0, u1, v1)`` limits where edge pixels are looked for. Raises
    :class:`MeasurementError` when no circular silhouette is found."""
    img = as_float_image(image)
    kx, ky = scale_um_per_px
    center_um, r_um = _rough_circle(img, (kx, ky), radius_um, radius_tolerance, roi, seed)
    return _refine(img, (kx, ky), center_um, r_um, ray_spacing_px, min_contrast, roi)


def _rough_circle(
    img: NDArray[np.float32],
    scale: tuple[float, float],
    radius_um: float,
    tolerance: float,
    roi: Box | None,
    seed: int,
) -> tuple[F64, float]:
    # Half resolution is plenty for a circle good to a micrometre, and four times cheaper.
    kx, ky = scale[0] * 2, scale[1] * 2
    small = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    smooth = cv2.GaussianBlur(small, (0, 0), 1.0)
    gu = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3)
    gv = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gu, gv)
    if roi is not None:
        keep = np.zeros_like(mag, dtype=bool)
        u0, v0, u1, v1 = (max(c // 2, 0) for c in roi)
        keep[v0:v1, u0:u1] = True
        mag = np.where(keep, mag, 0)
    mag[:2, :] = mag[-2:, :] = 0
    mag[:, :2] = mag[:, -2:] = 0
    threshold = max(float(np.partition(mag.ravel(), int(0.99 * mag.size))[int(0.99 * mag.size)]), 0.02)
    vs, us = np.nonzero(mag >= threshold)
    if len(us) < 20:
        raise MeasurementError(
            f"no sphere silhouette found: only {len(us)} edge pixels above {threshold:.3f} (is the frame in focus?)"
        )
    rng = np.random.default_rng(seed)
    if len(us) > 1500:
        pick = rng.choice(len(us), 1500, replace=False)
        us, vs = us[pick], vs[pick]
    pts = np.column_stack([us * kx, vs * ky]).astype(float)
    grad = np.column_stack([gu[vs, us] * kx, gv[vs, us] * ky]).astype(float)
    grad /= np.linalg.norm(grad, axis=1, keepdims=True)
    lo, hi = radius_um * (1 - tolerance), radius_um * (1 + tolerance)
    best: tuple[int, F64, float] | None = None
    for _ in range(300):
        c, r = _circumcircle(pts[rng.choice(len(pts), 3, replace=False)])
        if c is None or not lo <= r <= hi:
            continue
        d = pts - c
        dist = np.linalg.norm(d, axis=1)
        outward = np.einsum("ij,ij->i", d, grad) > 0.7 * dist
        votes = int(np.count_nonzero((np.abs(dist - r) < 1.5) & outward))
        if best is None or votes > best[0]:
            best = (votes, c, r)
    if best is None or best[0] < 20:
        raise MeasurementError(
            f"no sphere silhouette found: no circle of radius {lo:.0f}-{hi:.0f} um fits the edges "
            f"with the bright side outwards (best support {0 if best is None else best[0]} points)"
        )
    return best[1], best[2]


def _circumcircle(p: F64) -> tuple[F64 | None, float]:
    (ax, ay), (bx, by), (cx, cy) = p
    d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    if abs(d) < 1e-9:
        return None, 0.0
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
    uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    centre = np.array([ux, uy])
    return centre, float(np.hypot(ax - ux, ay - uy))


def _refine(
    img: NDArray[np.float32],
    scale: tuple[float, float],
    center_um: F64,
    r_um: float,
    spacing_px: float,
    min_contrast: float,
    roi: Box | None,
) -> SphereEdge:
    kx, ky = scale
    step = spacing_px * min(kx, ky) / r_um
    theta = np.arange(0.0, 2 * math.pi, step)
    direction = np.column_stack([np.cos(theta), np.sin(theta)])
    base = center_um + r_um * direction
    offsets = np.arange(8.0, -6.0, -0.1)
    rays = Rays(base, direction, offsets, (kx, ky))
    values, inside = sample_rays(img, rays)
    if roi is not None:
        px = rays.points_px(np.zeros(len(theta)))
        u0, v0, u1, v1 = roi
        inside &= (px[:, 0] >= u0) & (px[:, 0] < u1) & (px[:, 1] >= v0) & (px[:, 1] < v1)
    outside = (offsets >= 4.0) & (offsets <= 8.0)
    band = (offsets <= 2.0) & (offsets >= -4.0)
    high = np.median(values[:, outside], axis=1)
    low = values[:, band].min(axis=1)
    crossing = np.array(
        [
            _or_nan(half_level_crossing(offsets, values[k], high[k], low[k])) if ok else np.nan
            for k, ok in enumerate(inside)
        ]
    )
    # Second pass: the levels as medians beside the first crossing. The minimum of a noisy band
    # lies below its floor, which would pull every crossing into the band.
    rel = offsets[None, :] - np.nan_to_num(crossing)[:, None]
    floor = np.where((rel >= -2.0) & (rel <= -0.6), values, np.nan)
    level = np.where((rel >= 1.5) & (rel <= 5.0), values, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a ray with no samples there: NaN, dropped below
        low2, high2 = np.nanmedian(floor, axis=1), np.nanmedian(level, axis=1)
    redo = np.isfinite(crossing) & np.isfinite(low2) & np.isfinite(high2)
    crossing = np.array(
        [
            _or_nan(half_level_crossing(offsets, values[k], high2[k], low2[k])) if redo[k] else np.nan
            for k in range(len(theta))
        ]
    )
    high, low = np.where(redo, high2, high), np.where(redo, low2, low)
    good = inside & redo & (high - low >= min_contrast) & (crossing >= -3.0) & (crossing <= 4.0)
    p = base[good] + crossing[good, None] * direction[good]
    points = np.column_stack([p[:, 0] / kx, p[:, 1] / ky])
    contrast = (high - low)[good]
    angles = theta[good]
    if len(points) < 20:
        raise MeasurementError(
            f"sphere silhouette: only {len(points)} of {int(inside.sum())} rays crossed a clear "
            f"edge (contrast >= {min_contrast}); is the equator in focus?"
        )
    return SphereEdge(
        points,
        (float(center_um[0] / kx), float(center_um[1] / ky)),
        float(r_um),
        contrast,
        _arc_deg(angles),
        int(inside.sum()),
    )


def _or_nan(x: float | None) -> float:
    """A crossing, or NaN where the profile never crosses its mid level (a flat or noisy ray)."""
    return np.nan if x is None else x


def _arc_deg(angles: F64) -> float:
    """Angular extent of a set of angles (rad): 360 minus the largest gap."""
    a = np.sort(np.mod(angles, 2 * math.pi))
    gaps = np.diff(np.concatenate([a, [a[0] + 2 * math.pi]]))
    return math.degrees(2 * math.pi - float(gaps.max()))
