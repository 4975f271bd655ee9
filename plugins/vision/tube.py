"""Find the glass tube in one transmitted-light frame: its centreline and the centre of its sharp stretch.

The tube images as a band with two dark walls around a brighter lumen; the outer edge of each wall is
the silhouette, ``R_o`` from the axis's image. Only a short stretch is sharp (the depth of field is a
few um and the tube is inclined to the optical axis); the rest is blurred more and more with distance
along the axis, but the blur is symmetric across the axis, so every cross-section of the band is
mirror-symmetric about the axis's image, sharp or not.

Method: (1) coarse: on a downsampled frame, a wall-pair response (a rise in darkness ``R_o`` on one
side of a pixel and a fall ``R_o`` on the other, in the best of 12 directions) marks the band's
middle; the largest elongated blob gives a first line. (2) fine, three passes: cross-sections
perpendicular to the current line every ~1 px along it (sampled by bicubic interpolation, each
normalised by a straight background through its two ends), the mirror-symmetry centre of each
(peak of the profile's autoconvolution, parabola-refined), and a weighted straight-line fit of those
centres over the whole visible length (weights 1/local scatter, outliers rejected). (3) the
sharpness of each cross-section (its gradient energy) along the axis; the sharp stretch's centre is
the midpoint of the half-height crossings of its peak, projected onto the fitted centreline.

Conventions: images are arrays ``(H, W)``, rows ``v``, columns ``u``; pixel centres at integers,
``(0, 0)`` the centre of the top-left pixel. Pixels need not be square: geometry is done in um
(``x = u k_x``, ``y = v k_y``) and reported in px. Cross-sections are perpendicular in um.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from microalign.engine.errors import MeasurementError

__all__ = ["TubeObservation", "find_tube"]

F64 = NDArray[np.float64]
_STEP = 0.5
_K = 8
_MASS = 0.5
_METHOD = "auto"
_WMODEL = False
_LAGS = _K + 4
"""Sampling step across the cross-sections, px."""
Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class TubeObservation:
    """One frame's tube. Points are ``(u, v)`` px; positions along the axis are px from the tip,
    positive towards the body; ``direction_px`` points from the tip towards the body."""

    point_px: tuple[float, float]
    """Centre of the sharp stretch, on the fitted centreline."""
    direction_px: tuple[float, float]
    """Unit ``(du, dv)`` along the centreline, tip -> body."""
    centreline_point_px: tuple[float, float]
    """Weighted centroid of the midpoints used, on the fitted centreline."""
    tip_px: tuple[float, float] | None
    """Where the band ends inside the roi (half of its darkness), on the centreline; None if unseen."""
    wall_points_px: F64
    """``(N, 2)``: sub-pixel outer wall edges (both walls) of the cross-sections in the sharp stretch."""
    midpoints_px: F64
    """``(M, 2)``: mirror-symmetry centres of the cross-sections the centreline was fitted to."""
    sharpness_profile: F64
    """``(K, 2)``: (position along the axis, px from the tip; gradient energy of the cross-section)."""
    width_px: float
    """Outer width (between the outer wall edges) perpendicular to the centreline, px, sharp stretch."""
    width_um: float
    offset_sigma_px: float
    """1-sigma of ``point_px`` perpendicular to the centreline, px."""
    angle_sigma_deg: float
    sharp_extent_px: tuple[float, float]
    """Along-axis interval (px from the tip) where the sharpness exceeds half its peak height."""
    rms_px: float
    """Weighted rms of the midpoints about the centreline (perpendicular, px)."""


@dataclass(frozen=True)
class _Geom:
    kx: float
    ky: float
    box: Box
    circle: tuple[tuple[float, float], float] | None

    def px(self, xy: F64) -> F64:
        return np.asarray(xy, dtype=np.float64) / np.array([self.kx, self.ky])

    def um(self, uv: F64) -> F64:
        return np.asarray(uv, dtype=np.float64) * np.array([self.kx, self.ky])

    def inside(self, u: F64, v: F64, margin: float) -> NDArray[np.bool_]:
        """Samples whose interpolation support lies in the roi and outside the excluded circle."""
        u0, v0, u1, v1 = self.box
        ok = (u >= u0 + margin) & (u <= u1 - 1 - margin) & (v >= v0 + margin) & (v <= v1 - 1 - margin)
        if self.circle is not None:
            (cu, cv), r = self.circle
            ok &= (u - cu) ** 2 + (v - cv) ** 2 >= (r + margin) ** 2
        return ok


def find_tube(
    image: NDArray[np.generic],
    *,
    scale_um_per_px: tuple[float, float] = (0.31, 0.31),
    outer_diameter_um: float = 17.0,
    roi: Box | None = None,
    exclude_circle: tuple[tuple[float, float], float] | None = None,
    direction_hint: tuple[float, float] | None = None,
) -> TubeObservation:
    """Find the tube in ``image`` (``(H, W)`` uint8/uint16/float, transmitted light, tube darker).

    ``roi``: half-open box ``(u0, v0, u1, v1)`` px to search; ``exclude_circle``: ``((cu, cv), r)``
    px, pixels inside are ignored. ``direction_hint`` ``(du, dv)``: only used to orient the result
    when no tip is visible in the roi. Raises MeasurementError when no tube is found, when the tube
    shows no sharp stretch (focus in front of the tip, or the stretch within about its half-width of
    the tip or of the roi's edge), or when the band ends inside the roi at both ends."""
    img = np.asarray(image)
    if img.ndim != 2 or img.shape[0] < 16 or img.shape[1] < 16:
        raise MeasurementError(f"find_tube needs a 2-D image of at least 16 x 16 px, got shape {img.shape}")
    img32 = img.astype(np.float32)
    kx, ky = (float(k) for k in scale_um_per_px)
    h_img, w_img = img.shape
    box = (0, 0, w_img, h_img) if roi is None else roi
    box = (max(0, box[0]), max(0, box[1]), min(w_img, box[2]), min(h_img, box[3]))
    geom = _Geom(kx, ky, box, exclude_circle)
    radius = outer_diameter_um / 2.0
    p, t = _coarse_axis(img32, geom, radius)
    search: float | None = 0.5 * radius  # the first pass searches, the later ones refine
    for _ in range(3):
        st = _Strip(img32, geom, p, t, radius, search)
        p, t = st.fit()
        search = None
    return st.observe(p, t, direction_hint)


def _no_tube(geom: _Geom, why: str) -> MeasurementError:
    return MeasurementError(f"no tube found in the roi {geom.box}: {why}")


def _coarse_axis(img: NDArray[np.float32], geom: _Geom, radius: float) -> tuple[F64, F64]:
    """First line (point, unit direction; um) through the middle of the largest wall-pair blob."""
    u0, v0, u1, v1 = geom.box
    r_px = radius / math.sqrt(geom.kx * geom.ky)
    f = max(1, int(r_px // 6))
    hc, wc = (v1 - v0) // f, (u1 - u0) // f
    rc = r_px / f
    if min(hc, wc) < 2 * rc + 4:
        raise _no_tube(geom, f"the roi is smaller than the tube ({2 * r_px:.0f} px wide)")
    crop = img[v0 : v0 + hc * f, u0 : u0 + wc * f]
    small = cv2.resize(crop, (wc, hc), interpolation=cv2.INTER_AREA).astype(np.float32)
    uc = u0 + f * np.arange(wc) + (f - 1) / 2.0
    vc = v0 + f * np.arange(hc) + (f - 1) / 2.0
    valid = geom.inside(uc[None, :], vc[:, None], float(f)).astype(np.float32)
    if valid.sum() < 4 * rc * rc:
        raise _no_tube(geom, "almost all of it is excluded")
    dark = np.where(valid > 0, 1.0 - small / float(np.median(small[valid > 0])), 0.0).astype(np.float32)
    sc = max(1.0, rc / 3.0)
    num = cv2.GaussianBlur(dark, (0, 0), sc)
    smooth = num / np.maximum(cv2.GaussianBlur(valid, (0, 0), sc), 1e-3)
    gy, gx = np.gradient(smooth)
    k = 2 * math.ceil(2 * sc) + 1
    ok = cv2.erode(valid, np.ones((k, k), np.uint8))
    gx, gy = gx * ok, gy * ok
    resp = np.zeros_like(smooth)
    for th in np.arange(12) * math.pi / 12:
        ex, ey = math.cos(th), math.sin(th)
        g = (gx * ex + gy * ey).astype(np.float32)
        ahead = cv2.warpAffine(g, np.float32([[1, 0, -rc * ex], [0, 1, -rc * ey]]), (wc, hc))
        behind = cv2.warpAffine(g, np.float32([[1, 0, rc * ex], [0, 1, rc * ey]]), (wc, hc))
        np.maximum(resp, np.sqrt(np.maximum(behind, 0) * np.maximum(-ahead, 0)), out=resp)
    resp *= ok
    peak = float(resp.max()) / (f * math.sqrt(geom.kx * geom.ky))  # darkness per um
    if peak < 2e-3:
        raise _no_tube(geom, f"no pair of dark walls {2 * r_px:.0f} px apart (strongest response {peak:.4f}/um)")
    n, labels, _, _ = cv2.connectedComponentsWithStats((resp >= 0.35 * resp.max()).astype(np.uint8))
    best: tuple[float, F64, F64] | None = None
    sizes = []
    for lab in range(1, n):
        vi, ui = np.nonzero(labels == lab)
        w = resp[vi, ui].astype(np.float64)
        pts = np.column_stack([uc[ui], vc[vi]])
        centre = (w[:, None] * pts).sum(0) / w.sum()
        d = pts - centre
        evals, evecs = np.linalg.eigh((w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / w.sum())
        length, width = 4 * math.sqrt(max(evals[1], 0.0)), 4 * math.sqrt(max(evals[0], 0.0))
        sizes.append((length, width))
        if length >= max(4 * r_px, 2.5 * width) and width <= 4 * r_px and (best is None or w.sum() > best[0]):
            best = (float(w.sum()), centre, evecs[:, 1])
    if best is None:
        biggest = max(sizes, default=(0.0, 0.0))
        raise _no_tube(
            geom,
            f"the wall-pair features are not a band at least {4 * r_px:.0f} px long, at most "
            f"{4 * r_px:.0f} px wide and 2.5 times longer than wide (largest: {biggest[0]:.0f} x {biggest[1]:.0f} px)",
        )
    t = geom.um(best[2])
    return geom.um(best[1]), t / np.linalg.norm(t)


class _Strip:
    """Cross-sections of the frame perpendicular (in um) to the line ``p + s t``, every ~1 px along it
    across the whole roi; their symmetry centres and sharpness; the line fitted to the centres."""

    def __init__(
        self, img: NDArray[np.float32], geom: _Geom, p: F64, t: F64, radius: float, search: float | None
    ) -> None:
        self.geom, self.p, self.t, self.radius = geom, p, t, radius
        self.nrm = np.array([-t[1], t[0]])
        k = min(geom.kx, geom.ky)
        self.h = _STEP * k
        half = int(round(3.0 * radius / self.h))
        self.x = np.arange(-half, half + 1) * self.h
        u0, v0, u1, v1 = geom.box
        lo, hi = _clip_line(geom.px(p), geom.px(t), (u0, v0, u1 - 1, v1 - 1))
        if hi - lo < 4 * radius:
            raise _no_tube(geom, "the band found runs out of the roi at once")
        self.s = np.arange(lo, hi, k)
        self.valid = _rows_inside(geom, p + self.s[:, None] * t, self.x[-1] * self.nrm, 2.0)
        cu = (p[0] + self.s * t[0])[:, None] + (self.x * self.nrm[0])[None, :]
        cv = (p[1] + self.s * t[1])[:, None] + (self.x * self.nrm[1])[None, :]
        uu, vv = (cu / geom.kx).astype(np.float32), (cv / geom.ky).astype(np.float32)
        vals = cv2.remap(img, uu, vv, cv2.INTER_CUBIC, None, cv2.BORDER_REPLICATE)
        m = max(4, int(round(0.2 * radius / self.h)))
        ends = np.r_[0:m, len(self.x) - m : len(self.x)]
        pinv = np.linalg.pinv(np.column_stack([np.ones(2 * m), self.x[ends]])).astype(np.float32)
        coef = vals[:, ends] @ pinv.T
        bg = coef[:, :1] + coef[:, 1:] * self.x[None, :].astype(np.float32)
        self.dark = 1.0 - vals / np.maximum(bg, np.float32(1e-6))
        self.grad = (self.dark[:, 2:] - self.dark[:, :-2]) / np.float32(2 * self.h)  # at x[1:-1]
        self.mass = _smooth(self.dark.sum(axis=1).astype(np.float64) * self.h, self.valid, 2.0)
        tmpl = _template(self.dark, self.valid, _K)
        tgrad = (tmpl[:, 2:] - tmpl[:, :-2]) / np.float32(2 * self.h)
        self.sharp = np.einsum("ij,ij->i", tgrad, tgrad).astype(np.float64) * self.h
        if search is not None or _METHOD == "auto":
            srch = 0.2 * radius if search is None else search
            self.c = np.full(len(self.s), np.nan)
            crisp = self.valid & (self.sharp >= 0.3 * self.sharp[self.valid].max(initial=0.0))
            blurred = self.valid & ~crisp
            self.c[crisp] = _symmetry_centre(self.dark[crisp], self.h, srch)
            soft = cv2.GaussianBlur(self.dark[blurred], (0, 0), sigmaX=0.05 * radius / self.h, sigmaY=1e-6)
            self.c[blurred] = _symmetry_centre(soft, self.h, srch)
        else:  # Gauss-Newton against the template, which is symmetric about 0 and has noise of its own:
            # c = -<D, T'>/<D', T'> (both unbiased, the row's noise being independent of the template's)
            num = np.einsum("ij,ij->i", self.dark[:, 1:-1], tgrad).astype(np.float64)
            den = np.einsum("ij,ij->i", self.grad, tgrad).astype(np.float64)
            ok = self.valid & (den > 0.25 * self.sharp / self.h)
            self.c = np.where(ok, -num / np.where(ok, den, 1.0), np.nan)
        self._find_run()

    def _find_run(self) -> None:
        """The rows on the tube: the longest valid run whose darkness is at least 0.3 of its typical."""
        level = np.quantile(self.mass[self.valid], 0.8) if self.valid.any() else 0.0
        on = self.valid & (self.mass >= 0.3 * level)
        edges = np.flatnonzero(np.diff(np.r_[0, on.astype(np.int8), 0]))
        runs = list(zip(edges[::2], edges[1::2], strict=True))
        if level <= 0 or not runs:
            raise _no_tube(self.geom, "no dark band along the line found")
        self.a, self.b = max(runs, key=lambda r: r[1] - r[0])
        if (self.b - self.a) * (self.s[1] - self.s[0]) < 4 * self.radius:
            raise _no_tube(self.geom, f"the band is only {self.b - self.a} px long")
        self.level = float(level)

    def fit(self) -> tuple[F64, F64]:
        """Weighted straight line through the centres of the run's rows; returns the new (p, t)."""
        sel = np.zeros(len(self.s), bool)
        sel[self.a : self.b] = True
        sel &= (self.mass >= _MASS * self.level) & np.isfinite(self.c)
        s, c = self.s, np.where(sel, self.c, 0.0)
        w = np.where(sel, self.sharp, 0.0)
        inl = sel.copy()
        for it in range(6):
            sw = w.sum()
            s_ref = float((w * s).sum() / sw)
            ds = s - s_ref
            slope = float((w * ds * c).sum() / (w * ds * ds).sum())
            off = float((w * c).sum() / sw)
            r = c - off - slope * ds
            # residuals corrected for the leverage of their own row (the sharp rows fix the line)
            lev = w * (1.0 / sw + ds * ds / (w * ds * ds).sum())
            rc = r / np.sqrt(np.clip(1.0 - lev, 0.05, 1.0))
            if it == 5:
                break
            # variance ~ kappa / sharpness (information of the row), kappa from the nearby residuals
            info = np.maximum(self.sharp, 1e-12) if _WMODEL else np.ones_like(self.sharp)
            var = np.maximum(_smooth(np.where(inl, rc * rc * info, 0.0), inl, 12.0) / info, 1e-10)
            inl = sel & (r * r < 16.0 * var)
            w = np.where(inl, 1.0 / var, 0.0)
        # covariance of (offset, slope) from the residuals themselves, allowing for correlation
        # between rows up to the template's reach (a truncated Newey-West sum)
        uv = np.column_stack([w * rc, w * ds * rc])
        meat = uv.T @ uv
        for lag in range(1, _LAGS):
            cross = uv[lag:].T @ uv[:-lag]
            meat += cross + cross.T
        bread = np.diag([1.0 / w.sum(), 1.0 / (w * ds * ds).sum()])
        self.cov = bread @ meat @ bread
        self.w, self.inl, self.s_ref, self.r = w, inl, s_ref, r
        t = self.t + slope * self.nrm
        return self.p + s_ref * self.t + off * self.nrm, t / np.linalg.norm(t)

    def observe(self, p: F64, t: F64, hint: tuple[float, float] | None) -> TubeObservation:
        geom, ds = self.geom, float(self.s[1] - self.s[0])
        ends = []
        for i, step in ((self.a, -1), (self.b - 1, 1)):  # the band visibly ends: background beyond
            j = np.arange(i + step, i + step * int(2 * self.radius / ds), step)
            j = j[(j >= 0) & (j < len(self.s))]
            j = j[: int(np.argmin(self.valid[j])) if not self.valid[j].all() else len(j)]
            ends.append(len(j) >= 3 and float(self.mass[j].min()) < 0.15 * self.level)
        if all(ends):
            raise MeasurementError(
                f"tube: the dark band found in the roi {geom.box} ends inside it at both ends "
                f"(s = {self.s[self.a]:.0f}..{self.s[self.b - 1]:.0f} um along it): not a tube leaving the frame"
            )
        if ends[0] or ends[1]:
            sign = 1.0 if ends[0] else -1.0
        elif hint is not None:
            sign = 1.0 if float(np.dot(geom.px(self.t), hint)) >= 0 else -1.0
        else:
            raise MeasurementError(
                f"tube: no tip visible in the roi {geom.box} (the band runs out of it at both ends) "
                "and no direction_hint given to orient it"
            )
        order = np.arange(self.a, self.b)[:: int(sign)]
        s_tip = None
        if ends[0] or ends[1]:
            near = order[(np.abs(self.s[order] - self.s[order[0]]) > 2 * self.radius)]
            plateau = float(np.median(self.mass[near[: int(3 * self.radius / ds)]])) if len(near) else self.level
            k = int(np.argmax(self.mass[order] >= 0.5 * plateau))
            if k > 0:
                m0, m1 = self.mass[order[k - 1]], self.mass[order[k]]
                frac = (0.5 * plateau - m0) / (m1 - m0)
                s_tip = float(self.s[order[k - 1]] + frac * (self.s[order[k]] - self.s[order[k - 1]]))
            else:
                s_tip = float(self.s[order[0]])
            first = int(np.argmax(self.mass[order] >= 0.85 * plateau))
            order = order[first:]
        s0 = s_tip if s_tip is not None else float(self.s[order[0]])
        along = sign * (self.s[order] - s0)  # um from the tip, towards the body
        prof = _smooth(self.sharp, self.valid, 3.0)[order]
        s_c, extent = _sharp_centre(along, prof, geom.box)
        s_c_strip = s0 + sign * s_c
        # results in um, then px
        t_out = sign * t
        q = self.p + s_c_strip * self.t
        point = p + float(np.dot(q - p, t)) * t
        t_px = geom.px(t_out)
        px_per_um = float(np.linalg.norm(t_px))
        d_px = t_px / px_per_um
        n_px = geom.px(self.nrm)
        perp = abs(float(d_px[0] * n_px[1] - d_px[1] * n_px[0]))
        dsc = s_c_strip - self.s_ref
        sig_um = math.sqrt(max(float(np.array([1.0, dsc]) @ self.cov @ np.array([1.0, dsc])), 0.0))
        dth = math.sqrt(max(float(self.cov[1, 1]), 0.0))
        a0 = math.atan2(t_px[1], t_px[0])
        t2 = geom.px(t_out + dth * self.nrm)
        ang = abs(math.remainder(math.atan2(t2[1], t2[0]) - a0, 2 * math.pi))
        mids = self.p + self.s[:, None] * self.t + self.c[:, None] * self.nrm
        centroid = (self.w[:, None] * mids).sum(0) / self.w.sum()
        centroid = p + float(np.dot(centroid - p, t)) * t
        rows = order[(along >= extent[0]) & (along <= extent[1])]
        left, right = _outer_edges(self.grad[rows].astype(np.float64), self.x[1:-1])
        base = self.p + self.s[rows, None] * self.t
        walls = np.vstack([base + left[:, None] * self.nrm, base + right[:, None] * self.nrm])
        width_um = float(np.median(right - left))
        tip = None if s_tip is None else geom.px(p + float(np.dot(self.p + s_tip * self.t - p, t)) * t)
        rms = math.sqrt(float((self.w * self.r**2)[self.inl].sum() / self.w[self.inl].sum()))
        return TubeObservation(
            point_px=_pair(geom.px(point)),
            direction_px=_pair(d_px),
            centreline_point_px=_pair(geom.px(centroid)),
            tip_px=None if tip is None else _pair(tip),
            wall_points_px=geom.px(walls),
            midpoints_px=geom.px(mids[self.inl]),
            sharpness_profile=np.column_stack([along * px_per_um, self.sharp[order]]),
            width_px=width_um * perp,
            width_um=width_um,
            offset_sigma_px=sig_um * perp,
            angle_sigma_deg=math.degrees(ang),
            sharp_extent_px=(extent[0] * px_per_um, extent[1] * px_per_um),
            rms_px=rms * perp,
        )


def _rows_inside(geom: _Geom, centre_um: F64, half_um: F64, margin: float) -> NDArray[np.bool_]:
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
        near = a + q[:, None] * d
        ok &= np.hypot(near[:, 0] - cu, near[:, 1] - cv) >= r + margin
    return ok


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


def _smooth(y: F64, mask: NDArray[np.bool_], sigma: float, *, density: bool = True) -> F64:
    """Gaussian smoothing of ``y`` over the rows where ``mask`` holds (normalised by their weight)."""
    k = np.exp(-0.5 * (np.arange(-int(3 * sigma), int(3 * sigma) + 1) / sigma) ** 2)
    m = mask.astype(np.float64)
    num = np.convolve(np.where(mask, y, 0.0), k, mode="same")
    den = np.convolve(m, k, mode="same") if density else np.full_like(m, k.sum())
    out: F64 = np.where(den > 1e-9, num / np.maximum(den, 1e-9), 0.0)
    return out


def _symmetry_centre(dark: NDArray[np.float32], h: float, search: float) -> F64:
    """Per row, the offset (um) about which the profile is most nearly mirror-symmetric: the peak of
    its autoconvolution within ``search`` of the middle, refined by a parabola over 3 samples."""
    n = dark.shape[1]
    buf = np.zeros((len(dark), cv2.getOptimalDFTSize(2 * n - 1)), np.float32)
    buf[:, :n] = dark
    spec = cv2.dft(buf, flags=cv2.DFT_ROWS)
    auto = cv2.idft(cv2.mulSpectrums(spec, spec, cv2.DFT_ROWS), flags=cv2.DFT_ROWS | cv2.DFT_REAL_OUTPUT)
    mid = n - 1  # index of 2c = 0 (sample offsets -L + k h/2)
    kk = max(2, int(search / (h / 2)))
    win = auto[:, mid - kk : mid + kk + 1].astype(np.float64)
    i = np.clip(np.argmax(win, axis=1), 1, 2 * kk - 1)
    rows = np.arange(len(dark))
    y0, y1, y2 = win[rows, i - 1], win[rows, i], win[rows, i + 1]
    den = y0 - 2 * y1 + y2
    frac = np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
    out: F64 = (i - kk + np.clip(frac, -1, 1)) * (h / 2)
    return out


def _template(dark: NDArray[np.float32], valid: NDArray[np.bool_], k: int) -> NDArray[np.float32]:
    """Per row, a low-noise template of its profile: the mean of the other valid rows within ``k``
    of it, mirror-averaged about the middle (so symmetric about 0, and independent of the row's noise)."""
    d = np.where(valid[:, None], dark, np.float32(0.0))
    box = (1, 2 * k + 1)
    num = cv2.boxFilter(d, -1, box, normalize=False, borderType=cv2.BORDER_CONSTANT) - d
    m = valid.astype(np.float32)[:, None]
    cnt = cv2.boxFilter(m, -1, box, normalize=False, borderType=cv2.BORDER_CONSTANT) - m
    tmpl = num / np.maximum(cnt, np.float32(1.0))
    out: NDArray[np.float32] = 0.5 * (tmpl + tmpl[:, ::-1])
    return out


def _sharp_centre(along: F64, prof: F64, box: Box) -> tuple[float, tuple[float, float]]:
    """Centre (midpoint of the half-height crossings) and extent of the sharpness peak along the axis."""
    m = int(np.argmax(prof))
    floor, peak = float(prof.min()), float(prof[m])
    half = floor + 0.5 * (peak - floor)
    below = np.flatnonzero(prof < half)
    lo, hi = below[below < m], below[below > m]
    if len(lo) == 0:
        raise MeasurementError(
            f"no sharp stretch on the tube in the roi {box}: the sharpness is highest "
            f"{along[m]:.0f} um from the tip and does not fall to half towards it (focus at or in front "
            "of the tip, or the sharp stretch too close to it)"
        )
    if len(hi) == 0:
        raise MeasurementError(
            f"no sharp stretch on the tube in the roi {box}: the sharpness rises up to where the tube "
            f"leaves the roi ({along[-1]:.0f} um from the tip)"
        )
    if peak < 2.0 * max(floor, 1e-12):
        raise MeasurementError(
            f"no sharp stretch on the tube in the roi {box}: the sharpness along it varies only from "
            f"{floor:.3g} to {peak:.3g} (less than 2x)"
        )
    i, j = int(lo[-1]), int(hi[0])
    x_lo = along[i] + (half - prof[i]) / (prof[i + 1] - prof[i]) * (along[i + 1] - along[i])
    x_hi = along[j - 1] + (half - prof[j - 1]) / (prof[j] - prof[j - 1]) * (along[j] - along[j - 1])
    return 0.5 * (x_lo + x_hi), (float(x_lo), float(x_hi))


def _outer_edges(grad: F64, x: F64) -> tuple[F64, F64]:
    """Per row, the outer wall edges (um): the strongest rise in darkness left of the middle and the
    strongest fall right of it, each refined by a parabola over 3 samples."""
    mid = len(x) // 2
    out = []
    for g, off in ((grad[:, :mid], 0), (-grad[:, mid + 1 :], mid + 1)):
        i = np.clip(np.argmax(g, axis=1), 1, g.shape[1] - 2)
        r = np.arange(len(g))
        y0, y1, y2 = g[r, i - 1], g[r, i], g[r, i + 1]
        den = y0 - 2 * y1 + y2
        frac = np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
        out.append(x[0] + (i + off + np.clip(frac, -1, 1)) * (x[1] - x[0]))
    return out[0], out[1]
