"""Find the glass tube in one transmitted-light frame: its centreline and the centre of its sharp stretch.

The tube images as a band with two dark walls around a brighter lumen; the outer edge of each wall is
the silhouette, ``R_o`` from the axis's image. Only a short stretch is sharp (a few um of depth of
field, the tube inclined to the optical axis); the rest is blurred more and more with distance along
the axis, but symmetrically across it, so every cross-section is mirror-symmetric about the axis.

Method. (1) Coarse, on a frame downsampled to ~7 px per tube radius: a wall-pair response (darkness
rising ``R_o`` on one side of a pixel and falling ``R_o`` on the other, best of 12 directions) marks
the band's middle and ignores ramps such as a blurred sphere edge; the largest elongated blob gives
a first line. (2) Two passes (the first every 2 px along, searching over more than a radius, since the coarse
line may lie along one wall of a capillary whose lumen is as bright as the background): cross-sections
perpendicular (in um) to the current line, one per ~1 px along it across the whole roi, sampled every
0.5 px by bicubic interpolation over ``+-3 R_o`` and normalised by a straight background through
their ends; the mirror-symmetry centre of each (peak of its autoconvolution, parabola-refined; blurred
rows smoothed across by 0.05 R_o first); a weighted straight line through the centres over the whole
visible length (variance ~ kappa / sharpness, kappa from nearby residuals; 4-sigma outliers dropped).
(3) The sharpness of each row (gradient energy of a template averaged over +-5 rows and mirrored)
along the axis; the centre of the sharp stretch is the midpoint of the half-height crossings of its
peak, projected onto the fitted line. The tip is where the row's integrated darkness reaches half its
plateau. ``offset_sigma_px`` and ``angle_sigma_deg`` come from the residuals (leverage-corrected,
correlations between neighbouring rows summed, never below the weights' own); on the simulator they
agree with the actual scatter within about 25 %. The outer wall edges (gradient peaks) sit ~0.06 um
outside the silhouettes, pushed out by the wall's inner edge 1.2 um away: ``width`` reads ~0.1 um wide.
A sharp stretch whose outer width is not the tube's diameter (within :data:`WIDTH_TOLERANCE`), or
whose walls are not centred on the line found, is refused: never a centreline on another structure.

Conventions: images ``(H, W)``, rows ``v``, columns ``u``; pixel centres at integers, ``(0, 0)`` the
top-left pixel's centre. Pixels need not be square: geometry is done in um (``x = u k_x``,
``y = v k_y``) and reported in px. Positions along the axis are px from the tip, towards the body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from microalign.engine import MeasurementError

__all__ = [
    "StretchOutOfView",
    "TubeGeometry",
    "TubeObservation",
    "TubeStrip",
    "centreline",
    "coarse_axis",
    "find_tube",
]

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
Box = tuple[int, int, int, int]
Circle = tuple[tuple[float, float], float]
WIDTH_TOLERANCE = 0.25
"""How far (as a fraction) the sharp stretch's outer width may be from the tube's diameter."""
_LAGS = 12
"""Neighbouring rows whose residual correlation enters the uncertainties."""


class StretchOutOfView(MeasurementError):
    """The tube was found, but not its sharp stretch: it lies at the tip's end of what is seen
    (``end == "tip"``: the focus is at or in front of the tip) or past where the tube leaves the
    roi (``end == "edge"``). Between a focus of each kind the stretch is in view."""

    def __init__(self, message: str, end: str) -> None:
        super().__init__(message)
        self.end = end


@dataclass(frozen=True)
class TubeObservation:
    """One frame's tube; points ``(u, v)`` px, along-axis positions px from the tip towards the body."""

    point_px: tuple[float, float]  # centre of the sharp stretch, on the fitted centreline
    direction_px: tuple[float, float]  # unit (du, dv) along the centreline, tip -> body
    centreline_point_px: tuple[float, float]  # weighted centroid of the midpoints, on the centreline
    tip_px: tuple[float, float] | None  # where the band's darkness is half, on the line; None: unseen
    wall_points_px: F64  # (N, 2) sub-pixel outer edges of both walls, rows of the sharp stretch
    midpoints_px: F64  # (M, 2) mirror-symmetry centres of the rows the centreline was fitted to
    midpoint_sigma_px: F64  # (M,) their 1-sigma across the line: weight them (blurred ones are poor)
    sharpness_profile: F64  # (K, 2) (along-axis position px, gradient energy of the row 1/um)
    width_px: float  # outer width (median over the sharp stretch) perpendicular to the line
    width_um: float
    offset_sigma_px: float  # 1-sigma of point_px perpendicular to the centreline
    angle_sigma_deg: float
    sharp_extent_px: tuple[float, float]  # along-axis interval where the sharpness exceeds half height
    rms_px: float  # weighted rms of the midpoints about the centreline


@dataclass(frozen=True)
class TubeGeometry:
    """Scales (um/px), the search box and the excluded circle (px): where the tube may be."""

    kx: float
    ky: float
    box: Box
    circle: Circle | None

    def px(self, xy: F64) -> F64:
        out: F64 = np.asarray(xy, dtype=np.float64) / np.array([self.kx, self.ky])
        return out


def find_tube(
    image: NDArray[np.generic],
    *,
    scale_um_per_px: tuple[float, float] = (0.31, 0.31),
    outer_diameter_um: float = 17.0,
    roi: Box | None = None,
    exclude_circle: Circle | None = None,
    direction_hint: tuple[float, float] | None = None,
) -> TubeObservation:
    """Find the tube in ``image`` (``(H, W)`` uint8/uint16/float, transmitted light, tube darker).

    ``roi``: half-open box ``(u0, v0, u1, v1)`` px to search; ``exclude_circle``: ``((cu, cv), r)`` px,
    pixels inside are ignored. ``direction_hint`` ``(du, dv)`` orients the result only when no tip is
    visible in the roi. Raises MeasurementError when no tube is found in the roi; when it shows no
    sharp stretch (focus at or in front of the tip, the stretch within about its half-width of the tip
    or running out of the roi); when the band ends inside the roi at both ends; or when no tip is
    visible and no hint given."""
    strip, p, t = centreline(image, scale_um_per_px, outer_diameter_um, roi, exclude_circle, who="find_tube")
    return strip.observe(p, t, direction_hint)


def centreline(
    image: NDArray[np.generic],
    scale_um_per_px: tuple[float, float],
    outer_diameter_um: float,
    roi: Box | None,
    exclude_circle: tuple[tuple[float, float], float] | None,
    who: str,
) -> tuple[TubeStrip, F64, F64]:
    """The tube's cross-sections every pixel along it and its fitted centreline ``p + s t`` (um):
    a coarse line, a wide search every 2 px, then a fine one every px. What ``find_tube`` and
    the tip locator both start from; ``who`` names the caller in errors."""
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 16:
        raise MeasurementError(f"{who} needs a 2-D image of at least 16 x 16 px, got shape {img.shape}")
    h_img, w_img = img.shape
    u0, v0, u1, v1 = (0, 0, w_img, h_img) if roi is None else roi
    box = (max(0, int(u0)), max(0, int(v0)), min(w_img, int(u1)), min(h_img, int(v1)))
    geom = TubeGeometry(float(scale_um_per_px[0]), float(scale_um_per_px[1]), box, exclude_circle)
    radius = outer_diameter_um / 2.0
    img32 = img.astype(np.float32)
    p, t = coarse_axis(img32, geom, radius)
    # The first pass searches over more than a radius: the coarse line may lie along one wall of a
    # capillary (lumen as bright as the background), and a single wall is mirror-symmetric too;
    # the autoconvolution is twice as high midway between the two walls, so the wide search finds it.
    coarse = TubeStrip(img32, geom, p, t, radius, 1.3 * radius, 2)  # every 2 px along
    p, t = coarse.fit()
    strip = TubeStrip(img32, geom, p, t, radius, 0.2 * radius, 1)
    p, t = strip.fit()
    return strip, p, t


def _no_tube(geom: TubeGeometry, why: str) -> MeasurementError:
    return MeasurementError(f"no tube found in the roi {geom.box}: {why}")


def coarse_axis(img: F32, geom: TubeGeometry, radius: float) -> tuple[F64, F64]:
    """First line (point, unit direction; um) through the middle of the largest wall-pair blob."""
    u0, v0, u1, v1 = geom.box
    r_px = radius / math.sqrt(geom.kx * geom.ky)
    f = max(1, int(r_px // 6))
    hc, wc, rc = (v1 - v0) // f, (u1 - u0) // f, r_px / f
    if min(hc, wc) < 2 * rc + 4:
        raise _no_tube(geom, f"the roi is narrower than the tube ({2 * r_px:.0f} px)")
    small = cv2.resize(img[v0 : v0 + hc * f, u0 : u0 + wc * f], (wc, hc), interpolation=cv2.INTER_AREA)
    uc = u0 + f * np.arange(wc) + (f - 1) / 2.0
    vc = v0 + f * np.arange(hc) + (f - 1) / 2.0
    valid = np.ones((hc, wc), np.float32)
    if geom.circle is not None:
        (cu, cv), r = geom.circle
        valid[(uc[None, :] - cu) ** 2 + (vc[:, None] - cv) ** 2 < (r + f) ** 2] = 0.0
    if valid.sum() < 4 * rc * rc:
        raise _no_tube(geom, "almost all of it is excluded")
    level = float(np.median(small[valid > 0]))
    if not level > 0:
        raise _no_tube(
            geom, f"the frame is dark (median level {level:.3g}): no transmitted light to see it against"
        )
    dark = np.where(valid > 0, 1.0 - small / level, 0.0).astype(np.float32)
    sc = max(1.0, rc / 3.0)
    smooth = cv2.GaussianBlur(dark, (0, 0), sc) / np.maximum(cv2.GaussianBlur(valid, (0, 0), sc), 1e-3)
    ok = cv2.erode(valid, np.ones((2 * math.ceil(2 * sc) + 1,) * 2, np.uint8))
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3) * (ok / 8)
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3) * (ok / 8)
    per_um = f * math.sqrt(geom.kx * geom.ky)  # response units: darkness per um
    best: tuple[float, F64, F64] | None = None
    biggest = [0.0, 0.0]
    strongest = 0.0
    # Dark walls first (a rod, a capillary in ordinary light), then edges of either sign: a glass
    # capillary whose lumen focuses light has dark outer edges with a bright lumen and halo, and
    # smoothed to the coarse scale its walls may be brighter than the background.
    for signed in (True, False):
        resp = np.zeros_like(smooth)
        for th in np.arange(12) * math.pi / 12:
            ex, ey = math.cos(th), math.sin(th)
            g = (gx * ex + gy * ey).astype(np.float32)
            ahead = cv2.warpAffine(g, np.array([[1, 0, -rc * ex], [0, 1, -rc * ey]]), (wc, hc))
            behind = cv2.warpAffine(g, np.array([[1, 0, rc * ex], [0, 1, rc * ey]]), (wc, hc))
            pair = np.maximum(behind, 0) * np.maximum(-ahead, 0) if signed else np.abs(behind * ahead)
            np.maximum(resp, np.sqrt(pair), out=resp)
        resp *= ok
        strongest = max(strongest, float(resp.max()) / per_um)
        if float(resp.max()) / per_um < 2e-3:
            continue
        # The band is the strongest elongated blob at the highest level that shows one: a compact
        # dark thing (a dust speck about the tube's size) answers a wall pair in every direction
        # and may outshine a faint or blurred tube, which then appears only at a lower level.
        for level in (max(fr * float(resp.max()), 2e-3 * per_um) for fr in (0.35, 0.15, 0.06)):
            best = _elongated_blob(resp, level, uc, vc, r_px, rc, biggest)
            if best is not None:
                break
        if best is not None:
            break
    if strongest < 2e-3:
        raise _no_tube(
            geom, f"no pair of walls {2 * r_px:.0f} px apart (strongest {strongest:.4f}/um, need 0.002)"
        )
    if best is None:
        raise _no_tube(
            geom,
            f"the wall-pair features are not a band at least {4 * r_px:.0f} px long, at most {4 * r_px:.0f} "
            f"px wide and 2.5 times longer than wide (largest: {biggest[0]:.0f} x {biggest[1]:.0f} px)",
        )
    k = np.array([geom.kx, geom.ky])
    return best[1] * k, best[2] * k / np.linalg.norm(best[2] * k)


def _elongated_blob(
    resp: NDArray[np.floating[Any]],
    level: float,
    uc: NDArray[np.floating[Any]],
    vc: NDArray[np.floating[Any]],
    r_px: float,
    rc: float,
    biggest: list[float],
) -> tuple[float, F64, F64] | None:
    """The strongest blob of ``resp >= level`` shaped like a band (at least 4 radii long, at most 4
    wide, 2.5 times longer than wide): ``(total response, centre px, unit direction px)``.
    ``biggest`` is raised to the longest blob's ``[length, width]`` seen (for the error)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats((resp >= level).astype(np.uint8))
    best: tuple[float, F64, F64] | None = None
    for lab in (lab for lab in range(1, n) if stats[lab, cv2.CC_STAT_AREA] >= 2 * rc):
        vi, ui = np.nonzero(labels == lab)
        w = resp[vi, ui].astype(np.float64)
        pts = np.column_stack([uc[ui], vc[vi]])
        centre = (w[:, None] * pts).sum(0) / w.sum()
        d = pts - centre
        evals, evecs = np.linalg.eigh((w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / w.sum())
        length, width = 4 * math.sqrt(max(evals[1], 0.0)), 4 * math.sqrt(max(evals[0], 0.0))
        if (length, width) > tuple(biggest):
            biggest[:] = [length, width]
        if length >= max(4 * r_px, 2.5 * width) and width <= 4 * r_px and (best is None or w.sum() > best[0]):
            best = (float(w.sum()), centre, evecs[:, 1])
    return best


class TubeStrip:
    """Cross-sections perpendicular (in um) to the line ``p + s t`` (um), every ~1 px along it across
    the roi: darkness profiles ``dark`` (rows, samples at ``x``), symmetry centres ``c`` (um, NaN for
    rows outside the roi or excluded), sharpness and integrated darkness ``mass`` per row."""

    def __init__(
        self, img: F32, geom: TubeGeometry, p: F64, t: F64, radius: float, search: float, step: int
    ) -> None:
        self.img, self.geom, self.p, self.t, self.radius = img, geom, p, t, radius
        self.nrm = np.array([-t[1], t[0]])
        k = min(geom.kx, geom.ky)
        self.h = 0.5 * k
        half = round(3.0 * radius / self.h)
        self.x: F64 = np.arange(-half, half + 1, dtype=np.float64) * self.h
        u0, v0, u1, v1 = geom.box
        lo, hi = _clip_line(geom.px(p), geom.px(t), (u0, v0, u1 - 1, v1 - 1))
        if hi - lo < 4 * radius:
            raise _no_tube(geom, "the band found runs out of the roi at once")
        self.s = np.arange(lo, hi, k * step)
        self.valid = _rows_inside(geom, p + self.s[:, None] * t, self.x[-1] * self.nrm, 2.0)
        cu = (p[0] + self.s * t[0])[:, None] + (self.x * self.nrm[0])[None, :]
        cv = (p[1] + self.s * t[1])[:, None] + (self.x * self.nrm[1])[None, :]
        uu, vv = (cu / geom.kx).astype(np.float32), (cv / geom.ky).astype(np.float32)
        vals = cv2.remap(img, uu, vv, cv2.INTER_CUBIC, None, cv2.BORDER_REPLICATE)
        # The background of each row: a straight line through the levels at its two ends, each
        # level a running median along the tube over two diameters of rows. The median keeps a
        # step (a row's end crossing the sphere's limb) and drops a dip shorter than a diameter
        # (a dust speck at the end), which would make the row look brighter than its background.
        m = max(4, round(0.2 * radius / self.h))
        width = 4.0 * radius / (k * step)
        left = _running_median(vals[:, :m].mean(axis=1), self.valid, width)
        right = _running_median(vals[:, -m:].mean(axis=1), self.valid, width)
        xl, xr = float(self.x[:m].mean()), float(self.x[-m:].mean())
        slope = ((right - left) / (xr - xl)).astype(np.float32)
        bg = left.astype(np.float32)[:, None] + slope[:, None] * (self.x - xl).astype(np.float32)[None, :]
        self.dark: F32 = (1.0 - vals / np.maximum(bg, np.float32(1e-6))).astype(np.float32)
        # How much tube each row holds. A rod, or a capillary whose lumen is about as bright as
        # the background, is a dark band: its integrated darkness, unbiased by blur. A glass
        # capillary whose lumen focuses light is darker than the background only at its walls
        # and brighter between them (and blurred, a bright band): its contrast of either sign,
        # the rms over the tube's width less that of the row's outer parts (noise and clutter).
        signed = _smooth(self.dark.sum(axis=1).astype(np.float64) * self.h, self.valid, 2.0)
        inner, outer = np.abs(self.x) <= 1.2 * radius, np.abs(self.x) >= 1.6 * radius
        power = np.mean(self.dark[:, inner] ** 2, axis=1) - np.mean(self.dark[:, outer] ** 2, axis=1)
        contrast = _smooth(np.sqrt(np.maximum(power, 0.0)) * 2.4 * radius, self.valid, 2.0)
        typical = (
            (float(np.quantile(signed[self.valid], 0.8)), float(np.quantile(contrast[self.valid], 0.8)))
            if self.valid.any()
            else (0.0, 0.0)
        )
        self.dark_band = typical[0] >= 0.5 * typical[1]
        self.mass = signed if self.dark_band else contrast
        self.sharp = _template_sharpness(self.dark, self.valid, self.h, 5)
        self.c = np.full(len(self.s), np.nan)
        crisp = self.valid & (self.sharp >= 0.3 * self.sharp[self.valid].max(initial=0.0))
        blurred = self.valid & ~crisp  # smoothed across a little first: less noise, same symmetry
        self.c[crisp] = _symmetry_centre(self.dark[crisp], self.h, search)
        if blurred.any():  # none when every valid row is crisp (or none is valid)
            soft = cv2.GaussianBlur(self.dark[blurred], (0, 0), sigmaX=0.05 * radius / self.h, sigmaY=1e-6)
            self.c[blurred] = _symmetry_centre(soft, self.h, search)
        # the rows on the tube: the longest valid run at least 0.3 of the typical darkness
        self.level = float(np.quantile(self.mass[self.valid], 0.8)) if self.valid.any() else 0.0
        on = self.valid & (self.mass >= 0.3 * self.level)
        edges = np.flatnonzero(np.diff(np.r_[0, on.astype(np.int8), 0]))
        runs = list(zip(edges[::2], edges[1::2], strict=True))
        if self.level <= 0 or not runs:
            raise _no_tube(geom, "no dark band along the line found")
        self.a, self.b = max(runs, key=lambda r: r[1] - r[0])
        if (self.b - self.a) * k * step < 4 * radius:
            raise _no_tube(geom, f"the dark band is only {(self.b - self.a) * step} px long")

    def fit(self) -> tuple[F64, F64]:
        """Weighted straight line through the run's centres; returns the new ``(p, t)`` (um)."""
        sel = np.zeros(len(self.s), bool)
        sel[self.a : self.b] = True
        sel &= (self.mass >= 0.5 * self.level) & np.isfinite(self.c)
        if sel.sum() < 10:
            raise _no_tube(self.geom, f"only {sel.sum()} cross-sections of the band are dark enough to use")
        s, c = self.s, np.where(sel, self.c, 0.0)
        info = np.maximum(self.sharp, 1e-12)
        w, inl = np.where(sel, info, 0.0), sel.copy()
        for it in range(6):
            sw = w.sum()
            s_ref = float((w * s).sum() / sw)
            ds = s - s_ref
            swd = float((w * ds * ds).sum())
            slope, off = float((w * ds * c).sum()) / swd, float((w * c).sum()) / sw
            r = c - off - slope * ds
            rc = r / np.sqrt(np.clip(1.0 - w * (1.0 / sw + ds * ds / swd), 0.05, 1.0))  # leverage
            if it == 5:
                break
            var = np.maximum(_smooth(np.where(inl, rc * rc * info, 0.0), inl, 12.0) / info, 1e-10)
            inl = sel & (r * r < 16.0 * var)
            w = np.where(inl, 1.0 / var, 0.0)
        # covariance of (offset, slope): the sandwich from the residuals, correlations between rows
        # summed with Bartlett weights, but never below the model's (rows independent, var as fitted)
        uv = np.column_stack([w * rc, w * ds * rc])
        meat = uv.T @ uv
        for lag in range(1, _LAGS):
            cross = uv[lag:].T @ uv[:-lag]
            meat += (1.0 - lag / _LAGS) * (cross + cross.T)
        bread = np.diag([1.0 / sw, 1.0 / swd])
        self.cov, self.bread = bread @ meat @ bread, bread
        self.w, self.inl, self.s_ref, self.r = w, inl, s_ref, r
        t = self.t + slope * self.nrm
        return self.p + s_ref * self.t + off * self.nrm, t / np.linalg.norm(t)

    def observe(self, p: F64, t: F64, hint: tuple[float, float] | None) -> TubeObservation:
        """The observation, on the final line ``p + s t`` (um)."""
        geom, ds, box = self.geom, float(self.s[1] - self.s[0]), self.geom.box
        ends = []
        for i, step in ((self.a, -1), (self.b - 1, 1)):  # the band visibly ends: background beyond
            j = np.arange(i + step, i + step * int(2 * self.radius / ds), step)
            j = j[(j >= 0) & (j < len(self.s))]
            j = j[: len(j) if self.valid[j].all() else int(np.argmin(self.valid[j]))]
            ends.append(len(j) >= 3 and float(self.mass[j].min()) < 0.15 * self.level)
        along_hint = None if hint is None else float(geom.px(self.t) @ np.asarray(hint, dtype=np.float64))
        if not self.dark_band and along_hint:
            # Seen by its edges, a capillary whose dark walls and bright lumen cancel fades away
            # where it is blurred, and there it seems to end: only the end the hint says is the tip
            # counts as one (the sharp walls are checked against the tube's diameter below).
            ends = [ends[0] and along_hint > 0, ends[1] and along_hint < 0]
        if all(ends):
            raise MeasurementError(
                f"tube: the dark band found in the roi {box} ends inside it at both ends "
                f"({(self.b - self.a) * ds / min(geom.kx, geom.ky):.0f} px long): not a tube leaving the frame"
            )
        if not any(ends) and hint is None:
            raise MeasurementError(
                f"tube: no tip visible in the roi {box} (the band runs out of it at both ends) "
                "and no direction_hint given to orient it"
            )
        sign = 1 if (ends[0] if any(ends) else (along_hint or 0.0) >= 0) else -1
        order = np.arange(self.a, self.b)[::sign]
        mass = self.mass[order]
        s_tip = None
        if any(ends):  # the tip: half of the plateau reached 2-5 radii into the tube
            plateau = mass[(np.abs(self.s[order] - self.s[order[0]]) > 2 * self.radius)][
                : int(3 * self.radius / ds)
            ]
            level = float(np.median(plateau)) if len(plateau) else self.level
            k = int(np.argmax(mass >= 0.5 * level))
            frac = 0.0 if k == 0 else float((0.5 * level - mass[k - 1]) / (mass[k] - mass[k - 1]) - 1.0)
            s_tip = float(self.s[order[k]] + frac * sign * ds)
            order = order[int(np.argmax(mass >= 0.85 * level)) :]
        s0 = float(self.s[order[0]]) if s_tip is None else s_tip
        along = sign * (self.s[order] - s0)  # um from the tip, towards the body
        t_out, px_per_um = sign * t, float(np.linalg.norm(geom.px(t)))
        centre, extent = _sharp_centre(along, _smooth(self.sharp, self.valid, 3.0)[order], box, px_per_um)

        def on_line(q: F64) -> F64:
            return p + float((q - p) @ t) * t

        point = on_line(self.p + (s0 + sign * centre) * self.t)
        d_px = geom.px(t_out) / px_per_um
        n_px = geom.px(self.nrm)
        perp = abs(float(d_px[0] * n_px[1] - d_px[1] * n_px[0]))  # px per um of cross-section
        g = np.array([1.0, s0 + sign * centre - self.s_ref])
        sig_um = math.sqrt(max(float(g @ self.cov @ g), float(g @ self.bread @ g)))
        t2 = geom.px(t_out + math.sqrt(max(float(self.cov[1, 1]), float(self.bread[1, 1]))) * self.nrm)
        ang = abs(math.remainder(math.atan2(t2[1], t2[0]) - math.atan2(d_px[1], d_px[0]), 2 * math.pi))
        mids = self.p + self.s[:, None] * self.t + np.nan_to_num(self.c)[:, None] * self.nrm
        centroid = on_line((self.w[:, None] * mids).sum(0) / self.w.sum())
        rows = order[(along >= extent[0]) & (along <= extent[1])]
        soft = cv2.GaussianBlur(self.dark, (0, 0), sigmaX=1.0, sigmaY=1.5)[rows].astype(np.float64)
        left, right = _outer_edges((soft[:, 2:] - soft[:, :-2]) / (2 * self.h), self.x[1:-1])
        base = self.p + self.s[rows, None] * self.t
        walls = np.vstack([base + left[:, None] * self.nrm, base + right[:, None] * self.nrm])
        if len(rows) == 0:
            raise MeasurementError(
                f"tube: no row of the sharp stretch in the roi {box} to measure its walls on"
            )
        width_um = float(np.median(right - left))
        off_um = float(np.median(right + left)) / 2
        # Never silently wrong: the sharp walls must be those of this tube, about its centreline.
        diameter = 2 * self.radius
        if not (abs(width_um - diameter) <= WIDTH_TOLERANCE * diameter and abs(off_um) <= 0.15 * self.radius):
            at = geom.px(point)
            raise MeasurementError(
                f"tube: the sharp band at ({at[0]:.0f}, {at[1]:.0f}) px is {width_um:.1f} um wide with its "
                f"middle {off_um:+.1f} um off the centreline found, not a {diameter:g} um tube about its axis "
                f"(width within {WIDTH_TOLERANCE:.0%}, middle within {0.15 * self.radius:.1f} um): another "
                "structure, or tube_diameter_um is not this tube's"
            )
        rms = math.sqrt(float((self.w * self.r**2).sum() / self.w.sum()))
        return TubeObservation(
            point_px=_pair(geom.px(point)),
            direction_px=_pair(d_px),
            centreline_point_px=_pair(geom.px(centroid)),
            tip_px=None if s_tip is None else _pair(geom.px(on_line(self.p + s_tip * self.t))),
            wall_points_px=geom.px(walls),
            midpoints_px=geom.px(mids[self.inl]),
            midpoint_sigma_px=perp / np.sqrt(self.w[self.inl]),
            sharpness_profile=np.column_stack([along * px_per_um, self.sharp[order]]),
            width_px=width_um * perp,
            width_um=width_um,
            offset_sigma_px=sig_um * perp,
            angle_sigma_deg=math.degrees(ang),
            sharp_extent_px=(extent[0] * px_per_um, extent[1] * px_per_um),
            rms_px=rms * perp,
        )


def _pair(a: F64) -> tuple[float, float]:
    return float(a[0]), float(a[1])


def _clip_line(p: F64, t: F64, box: tuple[float, float, float, float]) -> tuple[float, float]:
    """Parameter interval (units of ``t``) of the line ``p + s t`` inside the closed box (px)."""
    lo, hi = -math.inf, math.inf
    for i, (a, b) in enumerate(((box[0], box[2]), (box[1], box[3]))):
        if abs(t[i]) < 1e-12:
            if not a <= p[i] <= b:
                return 0.0, 0.0
            continue
        s1, s2 = sorted(((a - p[i]) / t[i], (b - p[i]) / t[i]))
        lo, hi = max(lo, s1), min(hi, s2)
    return lo, hi


def _rows_inside(geom: TubeGeometry, centre_um: F64, half_um: F64, margin: float) -> NDArray[np.bool_]:
    """Rows (segments ``centre +- half``, um) lying in the roi and clear of the excluded circle."""
    a, b = geom.px(centre_um - half_um), geom.px(centre_um + half_um)
    u0, v0, u1, v1 = geom.box
    ok = np.ones(len(a), bool)
    for e in (a, b):
        ok &= (e[:, 0] >= u0 + margin) & (e[:, 0] <= u1 - 1 - margin)
        ok &= (e[:, 1] >= v0 + margin) & (e[:, 1] <= v1 - 1 - margin)
    if geom.circle is not None:
        (cu, cv), r = geom.circle
        d = b - a
        q = np.clip(((cu - a[:, 0]) * d[:, 0] + (cv - a[:, 1]) * d[:, 1]) / (d * d).sum(1), 0.0, 1.0)
        ok &= np.hypot(a[:, 0] + q * d[:, 0] - cu, a[:, 1] + q * d[:, 1] - cv) >= r + margin
    return ok


def _running_median(y: F32 | F64, valid: NDArray[np.bool_], width: float) -> F64:
    """Median of ``y`` over a window of ``width`` rows centred on each valid row, narrowed near the
    ends of its valid run so that it stays centred (a one-sided window on a ramp of the background
    would lag behind it): a step or a ramp is kept, a dip or a spike narrower than ``width / 2`` is
    dropped. Invalid rows keep ``y``."""
    out = np.asarray(y, dtype=np.float64).copy()
    half = max(1, int(width // 2))
    idx = np.arange(len(out))
    # distance from each row to the nearest invalid row (or the strip's end) on either side
    bad = np.flatnonzero(~valid)
    left = idx - np.r_[-1, bad][np.searchsorted(np.r_[-1, bad], idx, side="right") - 1]
    right = np.r_[bad, len(out)][np.searchsorted(np.r_[bad, len(out)], idx, side="left")] - idx
    reach = np.where(valid, np.minimum(np.minimum(left, right) - 1, half), -1)
    full = reach == half
    if full.any():
        windows = np.lib.stride_tricks.sliding_window_view(np.pad(out, half), 2 * half + 1)
        out[full] = np.median(windows[full], axis=1)
    for i in np.flatnonzero((reach > 0) & ~full):  # the few rows near a run's ends
        out[i] = np.median(np.asarray(y, dtype=np.float64)[i - reach[i] : i + reach[i] + 1])
    return out


def _smooth(y: F64, mask: NDArray[np.bool_], sigma: float) -> F64:
    """Gaussian smoothing of ``y`` over the rows where ``mask`` holds (normalised by their weight)."""
    k = np.exp(-0.5 * (np.arange(-int(3 * sigma), int(3 * sigma) + 1) / sigma) ** 2)
    num = np.convolve(np.where(mask, y, 0.0), k, mode="same")
    den = np.convolve(mask.astype(np.float64), k, mode="same")
    out: F64 = np.where(den > 1e-9, num / np.maximum(den, 1e-9), 0.0)
    return out


def _template_sharpness(dark: F32, valid: NDArray[np.bool_], h: float, k: int) -> F64:
    """Per row, the gradient energy (1/um) of a low-noise template of its profile: the mean of the
    valid rows within ``k`` of it, mirror-averaged about the middle."""
    d = np.where(valid[:, None], dark, np.float32(0.0))
    num = cv2.boxFilter(d, -1, (1, 2 * k + 1), normalize=False, borderType=cv2.BORDER_CONSTANT)
    m = valid.astype(np.float32)[:, None]
    cnt = cv2.boxFilter(m, -1, (1, 2 * k + 1), normalize=False, borderType=cv2.BORDER_CONSTANT)
    tmpl = num / np.maximum(cnt, np.float32(1.0))
    tmpl = 0.5 * (tmpl + tmpl[:, ::-1])
    g = (tmpl[:, 2:] - tmpl[:, :-2]) / np.float32(2 * h)
    out: F64 = np.einsum("ij,ij->i", g, g).astype(np.float64) * h
    return out


def _vertex(y0: F64, y1: F64, y2: F64) -> F64:
    """Offset (samples, within +-1) of the vertex of the parabola through three equally spaced values."""
    den = y0 - 2 * y1 + y2
    out: F64 = np.clip(np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0), -1, 1)
    return out


def _symmetry_centre(dark: F32, h: float, search: float) -> F64:
    """Per row, the offset (um) about which the profile is most nearly mirror-symmetric: the peak of
    its autoconvolution within ``search`` of the middle, refined by a parabola over 3 samples."""
    n = dark.shape[1]
    if len(dark) == 0:  # no row to look at (OpenCV's dft gives None for an empty array)
        return np.empty(0)
    buf = np.zeros((len(dark), cv2.getOptimalDFTSize(2 * n - 1)), np.float32)
    buf[:, :n] = dark
    spec = cv2.dft(buf, flags=cv2.DFT_ROWS)
    auto = cv2.idft(cv2.mulSpectrums(spec, spec, cv2.DFT_ROWS), flags=cv2.DFT_ROWS | cv2.DFT_REAL_OUTPUT)
    kk = max(2, int(search / (h / 2)))
    win = auto[:, n - 1 - kk : n + kk].astype(np.float64)  # sample j: centre at (j - kk) h / 2
    i = np.clip(np.argmax(win, axis=1), 1, 2 * kk - 1)
    r = np.arange(len(dark))
    out: F64 = (i - kk + _vertex(win[r, i - 1], win[r, i], win[r, i + 1])) * (h / 2)
    return out


def _sharp_centre(along: F64, prof: F64, box: Box, px_per_um: float) -> tuple[float, tuple[float, float]]:
    """Centre (midpoint of the half-height crossings) and extent (um) of the sharpness peak."""
    m = int(np.argmax(prof))
    floor, peak = float(prof.min()), float(prof[m])
    half = floor + 0.5 * (peak - floor)
    below = np.flatnonzero(prof < half)
    lo, hi = below[below < m], below[below > m]
    where = f"{along[m] * px_per_um:.0f} px from the tip"
    if len(lo) == 0:
        raise StretchOutOfView(
            f"no sharp stretch on the tube in the roi {box}: the sharpness is highest {where} and does not "
            "fall to half towards the tip (focus at or in front of the tip, or the sharp stretch too close to it)",
            "tip",
        )
    if len(hi) == 0:
        raise StretchOutOfView(
            f"no sharp stretch on the tube in the roi {box}: the sharpness rises up to where the tube "
            f"leaves the roi ({along[-1] * px_per_um:.0f} px from the tip)",
            "edge",
        )
    if peak < 2.0 * max(floor, 1e-12):
        raise MeasurementError(
            f"no sharp stretch on the tube in the roi {box}: the sharpness varies only from {floor:.3g} to "
            f"{peak:.3g} along it (peak {where}; need a factor 2)"
        )
    i, j = int(lo[-1]), int(hi[0])
    x_lo = along[i] + (half - prof[i]) / (prof[i + 1] - prof[i]) * (along[i + 1] - along[i])
    x_hi = along[j - 1] + (half - prof[j - 1]) / (prof[j] - prof[j - 1]) * (along[j] - along[j - 1])
    return 0.5 * float(x_lo + x_hi), (float(x_lo), float(x_hi))


def _outer_edges(grad: F64, x: F64) -> tuple[F64, F64]:
    """Per row, the outer wall edges (um): the strongest rise in darkness left of the middle and the
    strongest fall right of it, each refined by a parabola over 3 samples."""
    mid, r = len(x) // 2, np.arange(len(grad))
    out = []
    for g, off in ((grad[:, :mid], 0), (-grad[:, mid + 1 :], mid + 1)):
        i = np.clip(np.argmax(g, axis=1), 1, g.shape[1] - 2)
        out.append(x[0] + (i + off + _vertex(g[r, i - 1], g[r, i], g[r, i + 1])) * (x[1] - x[0]))
    return out[0], out[1]
