"""Sub-pixel points on the hole's rim, from a focus stack.

The hole is seen obliquely (its axis some 50-60 deg from each optical axis), so its rim images
as an ellipse of axis ratio about 0.5 to 0.6 and spans some 16 um of depth, several depths of
field: no single frame shows it all sharp (docs/method.md). The rim is a thin dark line centred on
the projected rim circle, whose centre is the image of the hole centre A. Nearby, and fainter,
lies the line of the bore's bottom edge, displaced along the hole's projected axis.

:func:`find_hole_rim` takes frames of one camera at several focus positions around the hole
(a focus stack) and returns, for each of a fan of points around the rim, the rim line's
centre in the frame where that part of the rim is in focus:

1. *Rough position*: in the stack's sharpest frame (or the one given), the hole is the largest
   compact dark structure inside the search region (a difference of Gaussians, thresholded at
   a multiple of the noise).
2. *First pass*: along each ray the darkest point over all frames is the rim, not the bottom
   line (the rim is about twice as dark); an ellipse through those points (robust: points far
   from a first fit are dropped) gives a centre within a pixel or two.
3. *Refinement*, three times (within 2.5, 1.5, then 1 um of the fitted ellipse): profiles
   across the ellipse along its normals, at even steps of its parametric angle (rays from the
   centre would cross a flat ellipse obliquely, and miss the ends of its major axis, which fix
   the centre along that axis); per profile the frame in which that part of the rim is in
   focus (:func:`_frame_per_ray`: the rim's depth is linear along its minor axis) and the line's
   centre fitted there (:func:`fit_line_profiles`).

Geometry is done in micrometres (``x = u k_x``, ``y = v k_y``), where the rim is the projection
of a circle. Points are returned in pixels ``(u, v)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from microalign.engine import MeasurementError
from microalign.plugins.vision.profiles import Rays, as_float_image, sample_rays

__all__ = ["HoleRim", "find_hole_rim", "hole_candidates", "locate_hole"]

F64 = NDArray[np.float64]
Box = tuple[int, int, int, int]
Circle = tuple[tuple[float, float], float]


@dataclass(frozen=True)
class HoleRim:
    """Rim points of the hole in one camera."""

    points_px: F64
    """``(N, 2)`` sub-pixel ``(u, v)`` points on the rim line's centre."""
    frame_index: NDArray[np.int64]
    """``(N,)`` index into the stack of the frame each point was taken from."""
    depth_contrast: F64
    """``(N,)`` how dark the line was at each point (fraction of the local level)."""
    rough_center_px: tuple[float, float]
    center_px: tuple[float, float]
    """Centre of the ellipse through the points (the detector's own estimate)."""
    half_axes_px: tuple[float, float]
    angle_deg: float
    rays_tried: int


def locate_hole(
    image: NDArray[np.generic],
    *,
    scale_um_per_px: tuple[float, float],
    hole_diameter_um: float = 20.0,
    roi: Box | None = None,
    within: Circle | None = None,
) -> tuple[tuple[float, float], Box]:
    """Rough centre ``(u, v)`` px of the hole in a frame focused near it, and a box around it.

    ``roi`` ``(u0, v0, u1, v1)`` and ``within`` ``((u, v), radius_px)`` restrict the search
    (for instance to the sphere's disc, away from the silhouette)."""
    return hole_candidates(
        image, scale_um_per_px=scale_um_per_px, hole_diameter_um=hole_diameter_um, roi=roi, within=within
    )[0]


def hole_candidates(
    image: NDArray[np.generic],
    *,
    scale_um_per_px: tuple[float, float],
    hole_diameter_um: float = 20.0,
    roi: Box | None = None,
    within: Circle | None = None,
) -> list[tuple[tuple[float, float], Box]]:
    """Every compact dark structure of about the hole's size, best supported first (as
    :func:`locate_hole`'s); a MeasurementError when there is none. Blobs less than a hole's size
    apart are one."""
    # A quarter of the resolution (a pixel is ~1.2 um) finds a 20 um hole well enough.
    f = 4
    full = as_float_image(image)
    img = cv2.resize(full, (full.shape[1] // f, full.shape[0] // f), interpolation=cv2.INTER_AREA)
    h, w = img.shape
    kx, ky = scale_um_per_px[0] * f, scale_um_per_px[1] * f
    size_px = hole_diameter_um / min(kx, ky)
    allowed = np.ones((h, w), dtype=bool)
    if roi is not None:
        u0, v0, u1, v1 = (c // f for c in roi)
        box = np.zeros_like(allowed)
        box[max(v0, 0) : max(v1, 0), max(u0, 0) : max(u1, 0)] = True
        allowed &= box
    if within is not None:
        (cu, cv), r = within
        vv, uu = np.ogrid[:h, :w]
        allowed &= (f * uu + (f - 1) / 2 - cu) ** 2 + (f * vv + (f - 1) / 2 - cv) ** 2 <= r * r
    margin = int(size_px / 2)
    inside = allowed.copy()
    allowed[:margin, :] = allowed[-margin:, :] = False
    allowed[:, :margin] = allowed[:, -margin:] = False
    if not allowed.any():
        raise MeasurementError("hole: the search region is empty (roi or disc outside the frame)")
    fine = cv2.GaussianBlur(img, (0, 0), 0.7)
    sigma = max(size_px, 3.0)
    # Two estimates of the surroundings: the plain blur, and the blur over the region only
    # (normalised convolution). Near the sphere's limb the plain one is darkened by the limb's
    # band just outside the region, and a hole there merges with the band into one long arc;
    # the other is weighted by the hole itself where the region is narrow. The best-supported
    # blob of a hole's size in either is the hole.
    weight_map = inside.astype(np.float32)
    surroundings = (
        cv2.GaussianBlur(img, (0, 0), sigma),
        cv2.GaussianBlur(img * weight_map, (0, 0), sigma)
        / np.maximum(cv2.GaussianBlur(weight_map, (0, 0), sigma), np.float32(1e-3)),
    )
    blobs: list[tuple[float, NDArray[np.intp], NDArray[np.intp], F64]] = []
    for coarse in surroundings:
        dog = coarse - fine  # positive where darker than the surroundings
        noise = 1.4826 * float(np.median(np.abs(dog[allowed] - np.median(dog[allowed]))))
        dark = allowed & (dog > max(6 * noise, 0.01))
        count, labels, stats, _ = cv2.connectedComponentsWithStats(dark.astype(np.uint8), connectivity=8)
        for k in range(1, count):
            extent = max(stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT])
            if not 0.4 * size_px <= extent <= 2.5 * size_px:
                continue
            vs, us = np.nonzero(labels == k)
            blobs.append((float(dog[vs, us].sum()), vs, us, dog[vs, us].astype(np.float64)))
    if not blobs:
        raise MeasurementError(
            f"hole: no dark structure of about {hole_diameter_um:g} um ({size_px:.0f} px) in the "
            "search region; is the hole in focus and inside the region?"
        )
    h, w = full.shape
    half = int(1.2 * f * size_px)
    out: list[tuple[tuple[float, float], Box]] = []
    for _, vs, us, weight in sorted(blobs, key=lambda b: -b[0]):
        cu = f * float((us * weight).sum() / weight.sum()) + (f - 1) / 2
        cv = f * float((vs * weight).sum() / weight.sum()) + (f - 1) / 2
        if any(math.hypot(cu - c[0], cv - c[1]) < f * size_px for c, _ in out):
            continue  # the same blob under the other estimate of the surroundings
        around = (
            max(int(cu) - half, 0),
            max(int(cv) - half, 0),
            min(int(cu) + half, w),
            min(int(cv) + half, h),
        )
        out.append(((cu, cv), around))
    return out


RIM_SIZE_TOLERANCE = 0.2
"""How far (as a fraction) the rim's major half-axis may be from the hole's radius."""


def find_hole_rim(
    frames: Sequence[NDArray[np.generic]],
    *,
    scale_um_per_px: tuple[float, float],
    hole_diameter_um: float = 20.0,
    rough_center_px: tuple[float, float] | None = None,
    roi: Box | None = None,
    within: Circle | None = None,
    rays: int = 240,
) -> HoleRim:
    """Rim points from a focus stack ``frames`` (each ``(H, W)``) of one camera.

    ``rough_center_px`` skips the search for the hole (:func:`locate_hole` on the stack's
    middle frame otherwise, restricted by ``roi`` and ``within``)."""
    if not frames:
        raise MeasurementError("hole: no frames given")
    if rough_center_px is not None:
        return _rim_at(frames, rough_center_px, scale_um_per_px, hole_diameter_um, within, rays)
    # The best-supported dark blob is the hole unless something else of about its size is darker
    # (a tube's tip seen inside the disc): its ring then fails the size check, and the next is
    # tried. Never a rim of another size.
    candidates = hole_candidates(
        frames[len(frames) // 2],
        scale_um_per_px=scale_um_per_px,
        hole_diameter_um=hole_diameter_um,
        roi=roi,
        within=within,
    )[:MAX_CANDIDATES]
    refused: list[str] = []
    for rough, _ in candidates:
        try:
            return _rim_at(frames, rough, scale_um_per_px, hole_diameter_um, within, rays)
        except MeasurementError as exc:
            refused.append(str(exc))
    if len(refused) == 1:
        raise MeasurementError(refused[0])
    raise MeasurementError(
        f"hole: none of the {len(refused)} dark structures of about its size is its rim: "
        + "; ".join(refused)
    )


MAX_CANDIDATES = 3
"""How many dark blobs of about the hole's size are tried, best supported first."""


def _rim_at(
    frames: Sequence[NDArray[np.generic]],
    rough_center_px: tuple[float, float],
    scale_um_per_px: tuple[float, float],
    hole_diameter_um: float,
    within: Circle | None,
    rays: int,
) -> HoleRim:
    """:func:`find_hole_rim` about one rough centre."""
    kx, ky = scale_um_per_px
    r_um = hole_diameter_um / 2
    # Work on a crop around the hole: everything below samples within 2.5 radii of it.
    h, w = frames[0].shape
    reach = int(2.6 * r_um / min(kx, ky)) + 4
    u0, v0 = max(int(rough_center_px[0]) - reach, 0), max(int(rough_center_px[1]) - reach, 0)
    u1, v1 = min(int(rough_center_px[0]) + reach, w), min(int(rough_center_px[1]) + reach, h)
    imgs = [as_float_image(np.ascontiguousarray(f[v0:v1, u0:u1])) for f in frames]
    origin = np.array([u0 * kx, v0 * ky])
    centre = np.array([rough_center_px[0] * kx, rough_center_px[1] * ky]) - origin
    theta = np.linspace(0.0, 2 * math.pi, rays, endpoint=False)
    direction = np.column_stack([np.cos(theta), np.sin(theta)])

    # First pass: candidate line points (the two deepest minima along each ray, over the
    # stack), then the ellipse of half-axis ~r_um they support best. The bottom edge of the
    # bore gives a second such ellipse, displaced towards the sphere's centre; with ``within``
    # known, the rim is the one farther from that centre, else the darker one.
    offsets = np.arange(0.1 * r_um, 2.4 * r_um, 0.1)
    fan = Rays(np.repeat(centre[None, :], rays, axis=0), direction, offsets, (kx, ky))
    stack, inside = _sample_stack(imgs, fan)
    best = _line_depth(stack, 20).max(axis=0)
    cand, weight = _candidates(offsets, best, centre, direction, inside)
    away = None if within is None else np.array([within[0][0] * kx, within[0][1] * ky]) - origin
    ellipse = _pick_rim(cand, weight, r_um, away)
    # The first pass may take the bore's bottom edge for the part of the rim that is sharp in no
    # frame (it lies 1-3 um off the rim's deep end at 65-75 deg): the first refinement looks
    # 2.5 um either side, in the frames where the rim itself is in focus, and pulls it back.
    phi = theta  # the same even steps, now of the ellipse's parametric angle
    for window in (2.5, 1.5, 1.0):
        on, normal = _ellipse_normals(ellipse, phi)
        offsets = np.arange(-window - 1.0, window + 1.0 + 1e-9, 0.05)
        fan = Rays(on, normal, offsets, (kx, ky))
        stack, inside = _sample_stack(imgs, fan)
        depth = _line_depth(stack, 30)
        core = np.abs(offsets) <= window
        per_frame = np.where(core, depth, -np.inf).max(axis=2)
        k_frame = _frame_per_ray(per_frame, np.sin(phi), inside)
        prof = stack[k_frame, np.arange(rays)]
        contrast = per_frame[k_frame, np.arange(rays)]
        s_fit = fit_line_profiles(offsets, prof, offsets[np.argmin(np.where(core, prof, np.inf), axis=1)])
        good = (
            inside
            & np.isfinite(s_fit)
            & (contrast > 0.05)
            & (np.abs(np.nan_to_num(s_fit, nan=9.0)) <= window)
        )
        pts_um = on + normal * np.nan_to_num(s_fit)[:, None]
        if np.count_nonzero(good) < 12:
            raise MeasurementError(
                f"hole: only {int(np.count_nonzero(good))} of {rays} rays found the rim line; "
                "is the focus stack around the hole?"
            )
        ellipse = _robust_ellipse(pts_um[good], r_um)
        residual = _ellipse_residual(ellipse, pts_um)
        good &= np.abs(residual) < max(4 * _mad(residual[good]), 0.1)
        ellipse = _robust_ellipse(pts_um[good], r_um)

    (cx, cy), (a, b), angle = ellipse
    # A circle seen from any side projects to an ellipse whose major half-axis is its radius:
    # a ring of another size is something else (a tube's tip end, a dust ring, the bore's edge).
    if not (1 - RIM_SIZE_TOLERANCE) * r_um <= a <= (1 + RIM_SIZE_TOLERANCE) * r_um:
        raise MeasurementError(
            f"hole: the ring found, half-axes {a:.1f} x {b:.1f} um at ({(cx + origin[0]) / kx:.0f}, "
            f"{(cy + origin[1]) / ky:.0f}) px, is not the rim of a {hole_diameter_um:g} um hole (its major "
            f"half-axis would be {r_um:g} um +-{RIM_SIZE_TOLERANCE:.0%} from any side): something else was "
            "seen (a tube's tip, dust?); check hole_diameter_um and the region searched"
        )
    pts_um = pts_um + origin
    return HoleRim(
        np.column_stack([pts_um[good, 0] / kx, pts_um[good, 1] / ky]),
        k_frame[good].astype(np.int64),
        contrast[good],
        (float(rough_center_px[0]), float(rough_center_px[1])),
        ((cx + origin[0]) / kx, (cy + origin[1]) / ky),
        (a / min(kx, ky), b / min(kx, ky)),
        angle,
        rays,
    )


def _frame_per_ray(contrast: F64, minor: F64, usable: NDArray[np.bool_]) -> NDArray[np.intp]:
    """The frame each ray takes its rim point from, given the line's depth ``contrast`` ``(K, R)``
    in each frame along each ray and the ray's rim point's coordinate ``minor`` ``(R,)`` along the
    ellipse's minor axis (-1 .. 1, in units of the minor half-axis).

    The rim is a circle: the depth of its points is linear in ``minor``, so each frame is sharp
    on one stretch of ``minor`` around where its focal plane cuts the rim, and the stretches of
    the frames follow each other in focus order. Where a ray's rim lies beyond every frame's
    focus (the rim reaches past the stack) the rim is blurred in all of them, and the frame that
    shows the darkest line there may show another line sharp (the bore's bottom edge, a
    micrometre or two off the rim when the hole is seen at 65 deg or more): taking it biases the
    rim point towards that line and hides that the stack is short. So where each frame is sharp
    is read from the rays sharp somewhere (a line at least 60 % as dark as the rim's line at its
    darkest, the 90th percentile over the rays), and every ray takes the frame sharp nearest to
    it along ``minor``: beyond the stack, its end frame."""
    k: NDArray[np.intp] = np.argmax(contrast, axis=0)
    best = contrast[k, np.arange(contrast.shape[1])]
    ok = usable & np.isfinite(best)
    if not ok.any():
        return k
    sharp = ok & (best >= 0.6 * float(np.percentile(best[ok], 90)))
    where = np.full(len(contrast), np.nan)
    for j in range(len(contrast)):
        won = sharp & (k == j)
        if np.count_nonzero(won) >= 3:
            where[j] = float(np.median(minor[won]))
    if np.count_nonzero(np.isfinite(where)) < 2:
        return k
    gap = np.abs(minor[None, :] - np.where(np.isfinite(where), where, np.inf)[:, None])
    return np.asarray(np.argmin(gap, axis=0), dtype=np.intp)


def fit_line_profiles(s: F64, profiles: F64, s_start: F64, iterations: int = 6, half_width: int = 24) -> F64:
    """Centres ``(K,)`` of a thin dark line in ``K`` profiles ``(K, S)`` sampled at ``s``
    (evenly spaced), each searched within ``half_width`` samples of ``s_start``.

    The model, per profile: ``I(s) = a (1 + e Phi(x)) (1 - c exp(-x^2/2)) + g x`` with
    ``x = (s - s0)/w``: a symmetric line of depth ``c`` and width ``w`` on a level ``a`` that
    steps by ``e`` across it (the hole's wall and opening change the brightness exactly at
    the rim) and tilts by ``g``. The step and tilt are what bias the darkest point towards the
    darker side; fitting them keeps ``s0`` on the line. Gauss-Newton with the analytic
    Jacobian, all profiles at once (a batch of small problems: one solver call per profile
    would cost more than the fits); ``nan`` where the fit fails."""
    from scipy.special import erf

    k = len(profiles)
    ds = float(s[1] - s[0])
    centre = np.clip(np.rint((s_start - s[0]) / ds).astype(int), half_width, len(s) - 1 - half_width)
    cols = centre[:, None] + np.arange(-half_width, half_width + 1)[None, :]
    sw = s[cols]
    y = np.take_along_axis(profiles, cols, axis=1)
    a = y.max(axis=1)
    p = np.column_stack([a, np.zeros(k), 1 - y.min(axis=1) / a, s[centre], np.full(k, 0.5), np.zeros(k)])
    for _ in range(iterations):
        a, e, c, s0, w, g = (p[:, j : j + 1] for j in range(6))
        x = (sw - s0) / w
        lin = np.exp(-0.5 * x * x)
        step = 0.5 * (1 + erf(x / math.sqrt(2)))
        up, down = 1 + e * step, 1 - c * lin
        r = y - (a * up * down + g * x)
        d_dx = a * e * lin / math.sqrt(2 * math.pi) * down + a * up * c * x * lin + g
        jac = np.stack([up * down, a * step * down, -a * up * lin, -d_dx / w, -d_dx * x / w, x], axis=2)
        jt = jac.transpose(0, 2, 1)
        jtj = jt @ jac + 1e-9 * np.eye(6)
        jtr = (jt @ r[..., None])[..., 0]
        try:
            delta = np.linalg.solve(jtj, jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return np.full(k, math.nan)
        delta[:, 3:5] = np.clip(delta[:, 3:5], -0.2, 0.2)
        p = p + delta
        p[:, 4] = np.clip(p[:, 4], 0.15, 2.0)
    ok = (p[:, 2] > 0.02) & (np.abs(p[:, 3] - s_start) < 1.0) & (p[:, 4] < 1.9)
    return np.where(ok, p[:, 3], math.nan)


def _candidates(
    offsets: F64, depth: F64, centre: F64, direction: F64, inside: NDArray[np.bool_]
) -> tuple[F64, F64]:
    """The two deepest local minima (line depth > 0.05, 1.5 um apart) along each ray."""
    pts: list[F64] = []
    weights: list[float] = []
    for k in np.nonzero(inside)[0]:
        d = depth[k]
        peak = (d[1:-1] > d[:-2]) & (d[1:-1] >= d[2:]) & (d[1:-1] > 0.05)
        idx = np.nonzero(peak)[0] + 1
        taken: list[int] = []
        for i in idx[np.argsort(-d[idx])]:
            if all(abs(offsets[i] - offsets[j]) >= 1.5 for j in taken):
                taken.append(int(i))
            if len(taken) == 2:
                break
        for i in taken:
            pts.append(centre + direction[k] * offsets[i])
            weights.append(float(d[i]))
    if len(pts) < 12:
        raise MeasurementError(f"hole: only {len(pts)} line points near the hole; is the stack around it?")
    return np.array(pts), np.array(weights)


def _pick_rim(pts: F64, weight: F64, r_um: float, away: F64 | None) -> Ellipse:
    """RANSAC over five-point ellipses of major half-axis within 20 % of ``r_um``: the two
    best-supported ellipses (the rim and the bore's bottom edge), then the rim among them."""
    rng = np.random.default_rng(0)
    found: list[tuple[float, Ellipse]] = []
    free = np.ones(len(pts), dtype=bool)
    for _ in range(2):
        idx = np.nonzero(free)[0]
        best: tuple[float, Ellipse, NDArray[np.bool_]] | None = None
        # Darker points are likelier rim points: sample in proportion to depth squared.
        prob = weight[idx] ** 2 / float((weight[idx] ** 2).sum()) if len(idx) else None
        for _ in range(120):
            if len(idx) < 6:
                break
            e = _ellipse(pts[rng.choice(idx, 5, replace=False, p=prob)])
            if not (0.8 * r_um < e[1][0] < 1.2 * r_um) or e[1][1] < 0.05 * r_um:
                continue
            near = free & (np.abs(_ellipse_residual(e, pts)) < 0.4)
            score = float(weight[near].sum())
            if best is None or score > best[0]:
                best = (score, e, near)
        if best is None:
            break
        e = _ellipse(pts[best[2]]) if best[2].sum() >= 6 else best[1]
        found.append((best[0], e))
        free &= ~(np.abs(_ellipse_residual(e, pts)) < 0.8)
    if not found:
        raise MeasurementError(f"hole: no ellipse of half-axis about {r_um:g} um among the line points")
    if len(found) == 2 and found[1][0] > 0.3 * found[0][0] and away is not None:
        far = [float(np.hypot(*(np.array(e[0]) - away))) for _, e in found]
        return found[int(np.argmax(far))][1]
    return found[0][1]


def _sharpness(img: NDArray[np.float32]) -> float:
    return float(cv2.Laplacian(cv2.GaussianBlur(img, (0, 0), 1.0), cv2.CV_32F).var())


def _sample_stack(
    imgs: Sequence[NDArray[np.float32]], fan: Rays
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    grid = fan.grid_px()
    samples = [sample_rays(img, fan, grid) for img in imgs]
    return np.stack([s for s, _ in samples]), samples[0][1]


def _line_depth(stack: NDArray[np.float64], reach: int) -> NDArray[np.float64]:
    """How far each sample lies below the profile's local level (the brighter of the levels a
    micrometre or two to either side), relative to that level: a dark line scores high, a
    dark region (the bore's wall, a blurred blob) much less."""
    level = np.maximum(_shift(stack, reach), _shift(stack, -reach))
    return (level - stack) / np.maximum(level, 1e-6)


def _shift(a: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    out = np.empty_like(a)
    if n > 0:
        out[..., n:] = a[..., :-n]
        out[..., :n] = a[..., :1]
    else:
        out[..., :n] = a[..., -n:]
        out[..., n:] = a[..., -1:]
    return out


Ellipse = tuple[tuple[float, float], tuple[float, float], float]


def _robust_ellipse(pts: F64, r_um: float) -> Ellipse:
    """Ellipse ``((cx, cy), (a, b), angle_deg)`` (semi-axes, um) through ``pts`` (um), refit
    once without the points far from the first fit."""
    if len(pts) < 6:
        raise MeasurementError(f"hole: only {len(pts)} rim points, too few for an ellipse")
    e = _ellipse(pts)
    res = _ellipse_residual(e, pts)
    keep = np.abs(res) < max(3 * _mad(res), 0.15)
    if keep.sum() >= 6:
        e = _ellipse(pts[keep])
    a = e[1][0]
    if not 0.3 * r_um < a < 2 * r_um:
        raise MeasurementError(
            f"hole: the rim found has a half-axis of {a:.1f} um, not near the hole's radius {r_um:g} um"
        )
    return e


def _ellipse(pts: F64) -> Ellipse:
    mean = pts.mean(axis=0)
    (cx, cy), (da, db), angle = cv2.fitEllipseDirect((pts - mean).astype(np.float32))
    a, b = da / 2, db / 2
    if b > a:
        a, b, angle = b, a, angle + 90.0
    return (float(cx + mean[0]), float(cy + mean[1])), (float(a), float(b)), float(angle)


def _ellipse_radius(e: Ellipse, theta: F64) -> F64:
    """Distance from the centre to the ellipse along directions ``theta`` (rad)."""
    _, (a, b), angle = e
    t = theta - math.radians(angle)
    return np.asarray(a * b / np.sqrt((b * np.cos(t)) ** 2 + (a * np.sin(t)) ** 2), dtype=float)


def _ellipse_normals(e: Ellipse, phi: F64) -> tuple[F64, F64]:
    """Points ``(N, 2)`` of the ellipse at parametric angles ``phi`` (rad; ``sin(phi)`` is the
    minor-axis coordinate in units of the minor half-axis) and the outward unit normals there."""
    (cx, cy), (a, b), angle = e
    ca, sa = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    major, minor = np.array([ca, sa]), np.array([-sa, ca])
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    on = np.array([cx, cy]) + a * c * major + b * s * minor
    normal = c / a * major + s / max(b, 1e-6) * minor
    return on, normal / np.linalg.norm(normal, axis=1, keepdims=True)


def _ellipse_residual(e: Ellipse, pts: F64) -> F64:
    """Radial distance (um) of each point from the ellipse (positive outside)."""
    d = pts - np.array(e[0])
    return np.asarray(
        np.hypot(d[:, 0], d[:, 1]) - _ellipse_radius(e, np.arctan2(d[:, 1], d[:, 0])), dtype=float
    )


def _mad(x: F64) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x))))
