"""Locate the tube's tip to a few hundredths of a pixel in one frame focused on it.

The tube images as a band with dark walls (``tube.py``). Where the band ends, every cross-section is
cut off by the same blurred step along the axis: near the end the darkness is, to the accuracy of a
blur that is Gaussian and the same along and across,

    dark(a, x) = Phi((a - a0) / sigma(a)) * (D0 * G_sigma(a))(x)

with ``a`` the position along the axis and ``x`` across it (um, image plane), ``D0`` the sharp
cross-section, and the blur ``sigma`` varying along the axis because the tube is inclined to the
optical axis (``sigma^2`` is quadratic in ``a``: diffraction in quadrature with a defocus linear in
depth). ``a0`` is the tip. Any model-free reading of the band's integrated darkness puts its half level
exactly at ``a0`` (blur conserves the integral), but the profile is not antisymmetric about it once the
blur changes along the axis (focus a little off the tip), so a constant-blur erf fit moves by
~0.014 px per um of defocus, and the integral alone leaves most of the information, the sharp walls,
unused (~0.035 px of scatter per frame on the simulator).

Method. (1) The centreline and a rough tip, as ``find_tube`` does (its coarse blob, then two passes of
mirror-symmetry centres and a weighted line), but without asking for a sharp stretch behind the tip:
``find_tube`` refuses frames focused on the tip, which are the ones wanted here. (2) A patch of
cross-sections perpendicular (in um) to the line, every 0.25 px along from ``-7`` to ``+9`` um about the
rough tip and every 0.5 px across over ``+-(R_o + 6.5)`` um, sampled bicubically and normalised by a
plane fitted to the background (the rows ahead of the tip and the bands outside ``R_o + 4`` um,
outliers dropped). (3) The integrated darkness over ``+-(R_o + 3.5)`` um fitted with a step
``M0 Phi((a - a0)/(s + s1 (a - a0))) + c``: ``contrast``, ``profile`` and the starting point.
(4) The whole patch fitted with the model above by variable projection in the Fourier domain across
the axis: each row's DFT is ``Phi((a - a0)/sigma(a)) exp(-2 pi^2 sigma(a)^2 xi^2) D0^(xi)`` with
``D0^(xi)`` free per frequency (solved in closed form for each trial of the nonlinear parameters), and
``a0`` and the three coefficients of ``sigma(a)^2`` are fitted by nonlinear least squares; frequencies above
``min(0.5 / sigma, 0.4 / k)`` carry no signal and are left out; at ``xi = 0`` a constant darkness offset
is fitted too. Nothing about the cross-section is assumed but its constancy along the axis and a
Gaussian blur; with the blur the same over the fitted rows, the transfer function's shape cancels.
``along_sigma_px`` propagates the pixels' noise (the background's, measured about a plane, scaled by
each pixel's signal as shot noise is) to ``a0`` through the fit's first-order sensitivity, the DFT and
the bicubic weights; ``across_sigma_px`` is the centreline fit's at the tip.

On the simulator (``tests/test_vision_tip.py``), over a grid of tip moves with focus within 1.5 um of
the tip: scatter ~0.02 px along and ~0.007 px across at 8 bit (noise: the estimates agree); noise-free,
bias and scatter ~0.001 px, the bias moving by < 0.001 px per um of defocus. ~45 ms a frame.

Dependency: step (1) uses ``tube.py``'s building blocks ``coarse_axis`` and ``TubeStrip`` (the very
code of ``find_tube``), since ``find_tube`` itself raises on a frame whose sharpest stretch is at
the tip.

Conventions as in ``tube.py``: images ``(H, W)``, pixel centres at integers; geometry in um
(``x = u k_x``, ``y = v k_y``), results in px; along-axis positions px from the tip towards the body.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from microalign.engine import MeasurementError
from microalign.plugins.vision.tube import TubeGeometry, TubeStrip, centreline

__all__ = ["TipObservation", "locate_tip"]

F64 = NDArray[np.float64]
Box = tuple[int, int, int, int]
Circle = tuple[tuple[float, float], float]

_BEHIND_UM, _AHEAD_UM = 7.0, 9.0
"""The patch spans this much before the rough tip (off the tube) and after it (on the tube), um."""
_INTEGRATE_UM = 3.5
"""Darkness is integrated (and Fourier-transformed) over ``+-(R_o + this)`` across the axis, um."""
_BACKGROUND_UM = (4.0, 6.5)
"""The background bands lie between ``R_o +`` these across the axis, um."""
_AHEAD_BG_UM = 3.0
"""Rows more than this ahead of the rough tip are background too, um."""
_MIN_CONTRAST = 0.02
"""Least mean darkness across the tube's outer width at the plateau for a tip to count as seen."""


@dataclass(frozen=True)
class TipObservation:
    """The tube's tip in one frame focused on it; points ``(u, v)`` px."""

    tip_px: tuple[float, float]  # sub-pixel: where the tube ends, on its centreline
    direction_px: tuple[float, float]  # unit (du, dv) along the centreline, tip -> body
    along_sigma_px: float  # 1-sigma of tip_px along the axis
    across_sigma_px: float  # 1-sigma of tip_px across (from the centreline fit)
    profile: F64  # (K, 2): along-axis position px from the tip, band darkness (mean over 2 R_o)
    contrast: float  # the profile's plateau: mean darkness over the tube's outer width


def locate_tip(
    image: NDArray[np.generic],
    *,
    scale_um_per_px: tuple[float, float] = (0.31, 0.31),
    outer_diameter_um: float = 17.0,
    roi: Box | None = None,
    exclude_circle: Circle | None = None,
    direction_hint: tuple[float, float] | None = None,
) -> TipObservation:
    """Find the tube's tip in ``image`` (``(H, W)`` uint8/uint16/float, transmitted light, focused on
    the tip; the tube darker than the background).

    ``roi``: half-open box ``(u0, v0, u1, v1)`` px to search; ``exclude_circle``: ``((cu, cv), r)`` px,
    pixels inside are ignored (the sphere). ``direction_hint`` ``(du, dv)``: roughly tip -> body; it
    picks the tip when the band seems to end at both ends, and a visible end contradicting it is
    refused. Raises MeasurementError when no tube is found, when no end of it (or both, without a hint)
    is visible in the roi, when the tip's neighbourhood leaves the roi or enters the excluded circle,
    or when the end's step is too faint or its fit fails."""
    strip, p, t = centreline(image, scale_um_per_px, outer_diameter_um, roi, exclude_circle, who="locate_tip")
    img32, geom, radius = strip.img, strip.geom, strip.radius
    sign, s_rough = _rough_tip(strip, direction_hint)
    t_out = sign * t  # tip -> body, unit in um
    rough = p + float((strip.p + s_rough * strip.t - p) @ t) * t
    patch = _Patch(img32, geom, rough, t_out, radius)
    step = patch.step_fit()
    if abs(step.a0) > 0.5 * min(_BEHIND_UM, _AHEAD_UM):  # the rough tip was far off: centre on it
        rough = rough + step.a0 * t_out
        patch = _Patch(img32, geom, rough, t_out, radius)
        step = patch.step_fit()
    a0, a0_sigma = patch.model_fit(step)
    tip = rough + a0 * t_out

    px_per_um = float(np.linalg.norm(geom.px(t_out)))
    d_px = geom.px(t_out) / px_per_um
    n_px = geom.px(strip.nrm)
    perp = abs(float(d_px[0] * n_px[1] - d_px[1] * n_px[0]))  # px per um of cross-section
    g = np.array([1.0, float((tip - strip.p) @ strip.t) - strip.s_ref])
    across_um = math.sqrt(max(float(g @ strip.cov @ g), float(g @ strip.bread @ g)))
    dark_mean = (patch.mass - step.c) / (2.0 * radius)
    return TipObservation(
        tip_px=_pair(geom.px(tip)),
        direction_px=_pair(d_px),
        along_sigma_px=a0_sigma * px_per_um,
        across_sigma_px=across_um * perp,
        profile=np.column_stack([(patch.a - a0) * px_per_um, dark_mean]),
        contrast=step.m0 / (2.0 * radius),
    )


def _pair(a: F64) -> tuple[float, float]:
    return float(a[0]), float(a[1])


def _ncdf(x: F64) -> F64:
    """The standard normal CDF, elementwise (the fits' residuals call it on every trial)."""
    from scipy.special import erf

    out: F64 = 0.5 * (1.0 + erf(x / math.sqrt(2.0)))
    return out


def _rough_tip(strip: TubeStrip, hint: tuple[float, float] | None) -> tuple[int, float]:
    """Which end of the band is the tip (``+1``: its low-``s`` end, so ``strip.t`` points to the body)
    and where the band's darkness reaches half its plateau there (``strip`` coordinate, um)."""
    geom, ds, box = strip.geom, float(strip.s[1] - strip.s[0]), strip.geom.box
    ends = []
    for i, step in ((strip.a, -1), (strip.b - 1, 1)):  # the band visibly ends: background beyond
        j = np.arange(i + step, i + step * int(2 * strip.radius / ds), step)
        j = j[(j >= 0) & (j < len(strip.s))]
        j = j[: len(j) if strip.valid[j].all() else int(np.argmin(strip.valid[j]))]
        ends.append(len(j) >= 3 and float(strip.mass[j].min()) < 0.15 * strip.level)
    along_hint = None if hint is None else float(geom.px(strip.t) @ np.asarray(hint, dtype=np.float64))
    if not any(ends):
        raise MeasurementError(
            f"tip: no end of the tube visible in the roi {box} (the band runs out of it at both ends, "
            "or its end is too close to the roi's edge or the excluded circle)"
        )
    if all(ends):
        if along_hint is None or along_hint == 0.0:
            raise MeasurementError(
                f"tip: the dark band found in the roi {box} ends inside it at both ends and no "
                "direction_hint says which end is the tip"
            )
        sign = 1 if along_hint > 0 else -1
    else:
        sign = 1 if ends[0] else -1
        if along_hint is not None and sign * along_hint < 0:
            raise MeasurementError(
                f"tip: the only visible end of the tube in the roi {box} is on the side direction_hint "
                "says the body goes"
            )
    order = np.arange(strip.a, strip.b)[::sign]
    mass = strip.mass[order]
    far = np.abs(strip.s[order] - strip.s[order[0]]) > 2 * strip.radius
    plateau = mass[far][: int(3 * strip.radius / ds)]
    level = float(np.median(plateau)) if len(plateau) else strip.level
    k = int(np.argmax(mass >= 0.5 * level))
    frac = 0.0 if k == 0 else float((0.5 * level - mass[k - 1]) / (mass[k] - mass[k - 1]) - 1.0)
    return sign, float(strip.s[order[k]] + frac * sign * ds)


@dataclass(frozen=True)
class _Step:
    """The integrated darkness's step ``m0 Phi((a - a0)/(s + s1 (a - a0))) + c`` (um)."""

    m0: float
    a0: float
    s: float
    c: float
    s1: float


def _least_squares(
    res: Callable[[F64], F64], q0: F64, eps: F64, evaluations: int = 30
) -> tuple[F64, F64, F64, bool]:
    """Least squares by scipy's trust-region reflective solver, its region scaled by the Jacobian's
    columns (the parameters mix um, um^2 and darkness). The Jacobian is by forward differences of
    fixed steps ``eps`` (the residuals are closed-form solves, too involved to differentiate by hand),
    not scipy's steps relative to ``|q|``, which degenerate for a parameter near zero (the step's
    position, the blur's slope) and have changed between scipy releases. Returns the parameters, the
    residuals, the Jacobian there and whether the step test (``xtol``) was met within
    ``evaluations`` evaluations of ``res`` (the finite differences not counted)."""
    from scipy.optimize import least_squares

    last: list[tuple[F64, F64]] = []  # least_squares linearises where it has just evaluated

    def residuals(q: F64) -> F64:
        r = res(q)
        last[:] = [(q.copy(), r)]
        return r

    def jacobian(q: F64) -> F64:
        r = last[0][1] if last and np.array_equal(last[0][0], q) else res(q)
        return np.column_stack([(res(q + e) - r) / h for e, h in zip(np.diag(eps), eps, strict=True)])

    sol = least_squares(
        residuals,
        q0.astype(np.float64),
        jac=jacobian,
        method="trf",
        x_scale="jac",
        xtol=1e-8,
        ftol=None,
        gtol=None,
        max_nfev=evaluations,
    )
    return sol.x, sol.fun, sol.jac, bool(sol.status > 0)


class _Patch:
    """The normalised darkness (rows ``a`` along ``t``, columns ``x`` across, um) around ``base``."""

    def __init__(
        self, img: NDArray[np.float32], geom: TubeGeometry, base: F64, t: F64, radius: float
    ) -> None:
        k = min(geom.kx, geom.ky)
        self.geom, self.radius, self.k = geom, radius, k
        self.ha, self.hx = 0.25 * k, 0.5 * k
        steps = np.arange(round(-_BEHIND_UM / self.ha), round(_AHEAD_UM / self.ha) + 1, dtype=np.float64)
        self.a: F64 = steps * self.ha
        half = round((radius + _BACKGROUND_UM[1]) / self.hx)
        self.x: F64 = np.arange(-half, half + 1, dtype=np.float64) * self.hx
        nrm = np.array([-t[1], t[0]])
        pts = base[None, None, :] + self.a[:, None, None] * t + self.x[None, :, None] * nrm
        uu, vv = pts[..., 0] / geom.kx, pts[..., 1] / geom.ky
        self._check_inside(uu, vv)
        vals = cv2.remap(
            img, uu.astype(np.float32), vv.astype(np.float32), cv2.INTER_CUBIC, None, cv2.BORDER_REPLICATE
        ).astype(np.float64)
        aa, xx = np.meshgrid(self.a, self.x, indexing="ij")
        bg_mask = (np.abs(xx) >= radius + _BACKGROUND_UM[0]) | (aa <= -_AHEAD_BG_UM)
        design = np.column_stack([np.ones(int(bg_mask.sum())), aa[bg_mask], xx[bg_mask]])
        y, keep = vals[bg_mask], np.ones(int(bg_mask.sum()), bool)
        for _ in range(3):  # a plane, robustly: specks and stray edges in the background are dropped
            coef = np.linalg.lstsq(design[keep], y[keep], rcond=None)[0]
            r = y - design @ coef
            mad = float(np.median(np.abs(r[keep] - np.median(r[keep]))))
            keep = np.abs(r) <= 4.0 * 1.4826 * max(mad, 1e-9)
        bg = coef[0] + coef[1] * aa + coef[2] * xx
        if float(bg.min()) <= 0:
            raise MeasurementError("tip: the background around the tip is not brighter than black")
        self.img, self.uu, self.vv, self.bg, self.level = img, uu, vv, bg, float(bg.mean())
        self.noise_var = self._background_noise(base, t, nrm)
        self.dark: F64 = 1.0 - vals / bg
        self.cols = np.abs(self.x) <= radius + _INTEGRATE_UM
        self.mass: F64 = self.dark[:, self.cols].sum(axis=1) * self.hx

    def _background_noise(self, base: F64, t: F64, nrm: F64) -> float:
        """Variance (image units^2) of the raw background pixels of the patch about a plane (robust)."""
        u_lo, v_lo = math.floor(float(self.uu.min())), math.floor(float(self.vv.min()))
        u_hi, v_hi = math.ceil(float(self.uu.max())), math.ceil(float(self.vv.max()))
        vi, ui = np.mgrid[v_lo : v_hi + 1, u_lo : u_hi + 1]
        rel = np.stack([ui * self.geom.kx, vi * self.geom.ky], axis=-1) - base
        a, x = rel @ t, rel @ nrm
        inside = (a >= self.a[0]) & (a <= self.a[-1]) & (np.abs(x) <= self.x[-1])
        sel = inside & ((np.abs(x) >= self.radius + _BACKGROUND_UM[0]) | (a <= -_AHEAD_BG_UM))
        y = self.img[vi[sel], ui[sel]].astype(np.float64)
        design = np.column_stack([np.ones(len(y)), ui[sel], vi[sel]]).astype(np.float64)
        if len(y) < 50:
            raise MeasurementError(f"tip: only {len(y)} background pixels around the tip")
        r = y - design @ np.linalg.lstsq(design, y, rcond=None)[0]
        return float((1.4826 * np.median(np.abs(r - np.median(r)))) ** 2)

    def _check_inside(self, uu: F64, vv: F64) -> None:
        u0, v0, u1, v1 = self.geom.box
        if uu.min() < u0 + 2 or vv.min() < v0 + 2 or uu.max() > u1 - 3 or vv.max() > v1 - 3:
            raise MeasurementError(
                f"tip: its neighbourhood (+-{self.radius + _BACKGROUND_UM[1]:.0f} um across, {_BEHIND_UM:.0f} "
                f"um ahead, {_AHEAD_UM:.0f} um along the tube) leaves the roi {self.geom.box}"
            )
        if self.geom.circle is not None:
            (cu, cv), r = self.geom.circle
            closest = float(np.sqrt((uu - cu) ** 2 + (vv - cv) ** 2).min())
            if closest < r:
                raise MeasurementError(
                    f"tip: its neighbourhood comes within {closest:.0f} px of the excluded circle's centre "
                    f"(radius {r:.0f} px): the tip is too close to it"
                )

    def step_fit(self) -> _Step:
        """The integrated darkness fitted with a step whose blur changes linearly along the axis."""
        a, m = self.a, self.mass
        if float(np.median(m[-len(m) // 4 :])) < _MIN_CONTRAST * 2 * self.radius:
            raise MeasurementError(
                "tip: no tube end in the patch: the band past the rough tip is only "
                f"{float(np.median(m[-len(m) // 4 :])) / (2 * self.radius):.3f} dark on average "
                f"(need {_MIN_CONTRAST})"
            )

        def res(q: F64) -> F64:
            sig = np.maximum(q[2] + q[4] * (a - q[1]), 0.05)
            out: F64 = q[0] * _ncdf((a - q[1]) / sig) + q[3] - m
            return out

        top = float(np.median(m[a > 2.0]))
        q0 = np.array([top, 0.0, 0.5, float(np.median(m[a < -_AHEAD_BG_UM])), 0.0])
        eps = np.array([1e-5, 1e-5, 1e-5, 1e-5, 1e-6])
        q, _, _, done = _least_squares(res, q0, eps)
        step = _Step(float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(q[4]))
        contrast = step.m0 / (2 * self.radius)
        if not done or not (-_BEHIND_UM < step.a0 < _AHEAD_UM) or not 0.02 < step.s < 3.0:
            raise MeasurementError(
                f"tip: the fit of the band's end did not settle (step at {step.a0:.2f} um, blur "
                f"{step.s:.2f} um)"
            )
        if contrast < _MIN_CONTRAST:
            raise MeasurementError(
                f"tip: the band's end is too faint (contrast {contrast:.3f}, need {_MIN_CONTRAST})"
            )
        return step

    def model_fit(self, step: _Step) -> tuple[float, float]:
        """``a0`` (um along ``t``) and its 1-sigma from the whole patch (variable projection across)."""
        sig0 = max(step.s, 0.1)
        lo, hi = step.a0 - max(2.5, 5 * sig0), step.a0 + max(3.5, 7 * sig0)
        rows = (self.a >= lo) & (self.a <= hi)
        a = self.a[rows]
        spec = np.fft.rfft(self.dark[rows][:, self.cols], axis=1) * self.hx
        xi = np.fft.rfftfreq(int(self.cols.sum()), self.hx)
        keep = xi <= min(0.5 / sig0, 0.4 / self.k)
        spec, xi2 = spec[:, keep], (xi[keep] ** 2)[None, 1:]
        f0, fr, fi = spec[:, 0].real, spec[:, 1:].real, spec[:, 1:].imag
        n = len(a)

        def res(q: F64) -> F64:
            u = a - q[0]
            var = np.maximum(q[1] + q[2] * u + q[3] * u * u, 1e-4)
            h0 = _ncdf(u / np.sqrt(var))
            h = h0[:, None] * np.exp(-2.0 * math.pi**2 * var[:, None] * xi2)
            hh = (h * h).sum(axis=0)
            dr, di = (h * fr).sum(axis=0) / hh, (h * fi).sum(axis=0) / hh  # D0^(xi), in closed form
            design = np.column_stack([h0, np.ones(n)])
            out: F64 = np.concatenate(
                [
                    f0 - design @ np.linalg.lstsq(design, f0, rcond=None)[0],
                    (fr - h * dr).ravel(),
                    (fi - h * di).ravel(),
                ]
            )
            return out

        q0 = np.array([step.a0, step.s**2, 2 * step.s * step.s1, 0.0])
        eps = np.array([1e-5, 1e-6, 1e-6, 1e-6])
        q, _, jac, done = _least_squares(res, q0, eps)
        if not done or abs(q[0] - step.a0) > 1.0 or q[1] <= 0:
            raise MeasurementError(
                f"tip: the model fit of the band's end did not settle (step at {q[0]:.2f} um, from "
                f"{step.a0:.2f}; blur^2 {q[1]:.3f} um^2)"
            )
        # a0's sensitivity to the residuals (first order, r = P(theta) y), mapped back onto the darkness
        # samples through the DFT, then onto the pixels through the bicubic weights: var = sum g^2 var_p
        gamma = (np.linalg.pinv(jac.T @ jac) @ jac.T)[0]
        w = fr.shape[1]
        g0, gr, gi = gamma[:n], gamma[n : n + n * w].reshape(n, w), gamma[n + n * w :].reshape(n, w)
        cols = int(self.cols.sum())
        ang = 2.0 * math.pi * np.outer(np.arange(1, w + 1), np.arange(cols)) / cols
        g = self.hx * (g0[:, None] + gr @ np.cos(ang) - gi @ np.sin(ang))  # d a0 / d dark, (n, cols)
        return float(q[0]), math.sqrt(self._pixel_variance(g, rows))

    def _pixel_variance(self, g: F64, rows: NDArray[np.bool_]) -> float:
        """Variance of ``sum g * dark`` over the samples ``rows`` x ``self.cols``, from the pixels' noise:
        the background's (measured) scaled by each pixel's signal (shot noise)."""
        uu, vv = self.uu[rows][:, self.cols].ravel(), self.vv[rows][:, self.cols].ravel()
        gs = (g / self.bg[rows][:, self.cols]).ravel()  # d a0 / d sample value
        iu, iv = np.floor(uu).astype(np.intp), np.floor(vv).astype(np.intp)
        wu, wv = _cubic_weights(uu - iu), _cubic_weights(vv - iv)
        u_lo, v_lo = int(iu.min()) - 1, int(iv.min()) - 1
        width, height = int(iu.max()) + 3 - u_lo, int(iv.max()) + 3 - v_lo
        acc = np.zeros(width * height)
        for dv in range(4):
            for du in range(4):
                flat = (iv + dv - 1 - v_lo) * width + (iu + du - 1 - u_lo)
                acc += np.bincount(flat, weights=gs * wv[:, dv] * wu[:, du], minlength=width * height)
        pix = self.img[v_lo : v_lo + height, u_lo : u_lo + width].astype(np.float64).ravel()
        var_p = self.noise_var * np.maximum(pix, 0.0) / self.level
        return float((acc * acc * var_p).sum())


def _cubic_weights(f: F64) -> F64:
    """OpenCV's bicubic weights (A = -0.75) of the samples at offsets -1, 0, 1, 2 for fractions ``f``."""
    x = np.stack([1.0 + f, f, 1.0 - f, 2.0 - f], axis=1)
    a = -0.75
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    far = ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    out: F64 = np.where(x <= 1.0, near, far)
    return out
