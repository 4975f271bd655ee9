"""Focus measures on a frame, and a frame-counting search for the sharpest focus position.

Images are row-major ``(v, u)`` arrays (``H, W``); a region of interest is the half-open pixel box
``(u0, v0, u1, v1)``. Positions are focus-stage readings in um.

The search's model of a focus curve (a sharp edge): the defocus blur is
``sigma(z)^2 = s0^2 + beta^2 (z - z0)^2``, and a gradient measure of a blurred edge goes as
``1 / sigma``, so

    T(z) = A / sqrt(1 + ((z - z0) / w)^2) + B,        w = s0 / beta,

with ``B`` a noise floor: a peak of full width ``2 sqrt(3) w`` with long ``1/|z - z0|`` tails.
``1 / (T - B)^2`` is a parabola in ``z``; the search fits the whole model instead of trusting
the best frame.

Optics of another point-spread family (a defocus disc, a Gaussian core with a halo, a flat top
across the depth of field) give curves of other shapes, on which the edge model places the peak
off by up to a few depths of field with a small stated sigma. The peak is then fitted by an even
model of its upper part, ``c0 + c2 u^2 + c4 u^4`` with ``u = z - z0``, which holds for any blur
that grows with ``|z - z0|``; it replaces the edge model where it fits the top samples closer
(:data:`EVEN_PREFERRED`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from microalign.engine import MeasurementError

__all__ = ["FocusMeasure", "FocusSample", "FocusSearch", "focus_measure", "peak_from_samples", "search_focus"]

F64 = NDArray[np.float64]
Pixels = NDArray[np.integer[Any] | np.floating[Any]]
FocusMeasure = Literal["tenengrad", "normalized_variance", "laplacian_variance", "brenner"]
_BRENNER_X = np.array([[-1.0, 0.0, 1.0]], dtype=np.float32)
MODELS = ("edge-model", "plateau-model", "even-model")
"""The peak fits whose 1-sigma a search trusts (``peak_fit``); the others are fallbacks."""
EVEN_PREFERRED = 0.8
"""The even model replaces the edge model only when it fits the peak's top this much closer
(both have four parameters): where the edge model holds, its tails carry more information."""
PLATEAU_CONFIDENCE = 0.99
"""The plateau model (one parameter more) replaces the edge model only when an F-test at this
level says the better fit is not chance: with few degrees of freedom a fifth parameter fits noise."""
RISE_NOISE = 0.03
"""Beside the best frame, a frame at most 3 % above a lower one nearer the peak is still on the
peak's slope (noise on a flat top); a larger rise is the foot of another peak."""
ONE_SIGMA_QUANTILE = 0.841344746068543
"""The normal law's quantile at +1 sigma: the upper end of the central 68.3 % interval."""
FLAT_RISE = 0.15
"""A curve whose best frame is less than 15 % above its worst has no peak worth trusting."""


def _crop(
    image: NDArray[np.generic], roi: tuple[int, int, int, int] | None, mask: NDArray[np.bool_] | None
) -> tuple[Pixels, NDArray[np.uint8] | None, float]:
    """The roi's pixels (contiguous), its mask as uint8 (or None) and the scale to ``[0, 1]``."""
    if image.ndim != 2:
        raise MeasurementError(f"focus measure: expected a 2-D grayscale image, got shape {image.shape}")
    h, w = image.shape
    if image.dtype == np.uint8:
        scale = 1.0 / 255.0
    elif image.dtype == np.uint16:
        scale = 1.0 / 65535.0
    elif image.dtype in (np.float32, np.float64):
        scale = 1.0  # float frames are taken as already in [0, 1]
    else:
        raise MeasurementError(
            f"focus measure: unsupported image dtype {image.dtype} (uint8, uint16 or float)"
        )
    u0, v0, u1, v1 = (0, 0, w, h) if roi is None else roi
    u0, u1 = max(0, min(u0, w)), max(0, min(u1, w))
    v0, v1 = max(0, min(v0, h)), max(0, min(v1, h))
    if u1 - u0 < 3 or v1 - v0 < 3:
        raise MeasurementError(
            f"focus measure: roi {roi} clipped to the {w}x{h} image is {max(u1 - u0, 0)}x{max(v1 - v0, 0)} px; "
            "it needs at least 3x3"
        )
    crop = cast(Pixels, np.ascontiguousarray(image[v0:v1, u0:u1]))
    if crop.dtype == np.float64:
        crop = crop.astype(np.float32)  # cv2's derivative filters want 8U, 16U or 32F sources
    if mask is None:
        return crop, None, scale
    if mask.shape != image.shape:
        raise MeasurementError(
            f"focus measure: mask shape {mask.shape} differs from the image's {image.shape}"
        )
    m = np.ascontiguousarray(mask[v0:v1, u0:u1], dtype=np.uint8)
    if not m.any():
        raise MeasurementError(f"focus measure: the mask selects no pixel inside roi {roi}")
    return crop, m, scale


def focus_measure(
    image: NDArray[np.generic],
    measure: FocusMeasure = "tenengrad",
    *,
    roi: tuple[int, int, int, int] | None = None,
    mask: NDArray[np.bool_] | None = None,
    smooth_px: float = 0.0,
) -> float:
    """A sharpness value of ``image`` ``(H, W)`` (uint8, uint16, or float in ``[0, 1]``).

    Intensities ``I`` are scaled to ``[0, 1]`` of the type's full range, and every value is a mean
    over the selected pixels, so it depends on neither the bit depth nor the roi's size:

    - ``"tenengrad"``: ``mean(gx^2 + gy^2)``, Sobel 3x3 gradients normalised to intensity per px;
    - ``"brenner"``: ``mean((I(u+1) - I(u-1))^2 + (I(v+1) - I(v-1))^2)``, squared 2-px differences;
    - ``"laplacian_variance"``: ``var(I(u+1) + I(u-1) + I(v+1) + I(v-1) - 4 I)``;
    - ``"normalized_variance"``: ``var(I) / mean(I)``.

    ``roi = (u0, v0, u1, v1)`` is clipped to the image; a box of less than 3x3 px is an error.
    ``mask`` ``(H, W)`` bool selects pixels inside the roi (the filters still see the whole roi).
    ``smooth_px`` > 0 blurs with a Gaussian of that sigma (px) first. Pixel noise adds its own
    variance to the gradient measures, a floor under the focus curve that lowers its contrast;
    smoothing lowers the floor but also the peak's sharpness. Laplacian-family measures amplify
    noise most and go flat on a sparse silhouette.
    """
    crop, m, scale = _crop(image, roi, mask)
    if smooth_px > 0:
        crop = cv2.GaussianBlur(crop.astype(np.float32), (0, 0), smooth_px)
    count = float(crop.size if m is None else np.count_nonzero(m))
    if measure == "normalized_variance":
        mean, std = cv2.meanStdDev(crop, mask=m)
        mu = float(mean[0, 0]) * scale
        if not mu > 0:
            raise MeasurementError(
                "focus measure: normalized_variance of a black image (mean 0) is undefined"
            )
        return float(std[0, 0] * scale) ** 2 / mu
    # 8-bit frames filter exactly into int16 (|Sobel| <= 1020), about 4x faster than float32
    depth = cv2.CV_16S if crop.dtype == np.uint8 else cv2.CV_32F
    if measure == "tenengrad":
        gx, gy = cv2.Sobel(crop, depth, 1, 0, ksize=3), cv2.Sobel(crop, depth, 0, 1, ksize=3)
        gain = scale / 8.0  # the 3x3 Sobel is 8x a unit-step-per-px gradient
    elif measure == "brenner":
        gx, gy = cv2.filter2D(crop, depth, _BRENNER_X), cv2.filter2D(crop, depth, _BRENNER_X.T)
        gain = scale
    elif measure == "laplacian_variance":
        lap = cv2.Laplacian(crop, depth, ksize=1)
        return (float(cv2.meanStdDev(lap, mask=m)[1][0, 0]) * scale) ** 2
    else:
        raise MeasurementError(f"focus measure: unknown measure {measure!r}")
    # cv2.norm accumulates in double: a float32 sum over a megapixel would lose digits
    return (cv2.norm(gx, cv2.NORM_L2SQR, mask=m) + cv2.norm(gy, cv2.NORM_L2SQR, mask=m)) * gain**2 / count


# ---------------------------------------------------------------------------------- the search


@dataclass(frozen=True)
class FocusSample:
    position_um: float
    value: float


@dataclass(frozen=True)
class FocusSearch:
    best_um: float  # the estimated peak position
    samples: tuple[FocusSample, ...]  # every frame taken, in order
    peak_fit: str  # how best_um was obtained: "edge-model", "even-model", "parabola" or "best-sample"
    converged: bool  # False if the peak is at the range's edge or the fit was rejected
    message: str  # why not converged ("" when converged)
    sigma_um: float = math.inf  # 1-sigma of best_um from the edge-model fit (inf otherwise)


@dataclass(frozen=True)
class _ModelFit:
    z0: float
    w: float
    a: float
    b: float
    sigma_z0: float
    rms: float  # relative RMS residual
    n: int  # samples fitted
    p: float = 0.0  # half-width of the flat top (the plateau variant of the edge model; 0: none)
    dof: int = 0  # degrees of freedom of the fit's residuals

    @property
    def sigma(self) -> float:
        """The 1-sigma to state for ``z0``: the Jacobian's ``sigma_z0`` widened for the few degrees
        of freedom a search stops with. The noise level is itself estimated from ``dof``
        residuals, so the error follows Student's t, not a normal law: the factor makes 1 sigma
        the t's central 68.3 % interval, as it is of a normal law (1.14 at 4 degrees, 1.32 at 2,
        1.005 at 100). With the Jacobian's sigma alone, only 53-61 % of searches on noisy curves
        ended within 1 sigma of the peak. (The search itself stops on ``sigma_z0``: where its
        next frames would add little.)"""
        from scipy.special import stdtrit  # Student's t quantile

        if self.dof < 1 or not math.isfinite(self.sigma_z0):
            return math.inf
        return self.sigma_z0 * float(stdtrit(self.dof, ONE_SIGMA_QUANTILE))

    @property
    def reach(self) -> float:
        """Half-width of the top plus a slope's width: where the position information is."""
        return self.p + self.w

    def values(self, z: F64) -> F64:
        """The (edge or plateau) model at ``z``."""
        u = np.abs(z - self.z0)
        if self.p > 0:
            u = np.sqrt(u * u + self.p * self.p) - self.p
        out: F64 = self.a / np.sqrt(1.0 + (u / self.w) ** 2) + self.b
        return out


def _linear_ab(z: F64, t: F64, z0: F64, w: F64) -> tuple[F64, F64, F64]:
    """For ``(K,)`` trial ``(z0, w)``: the weighted LS ``A, B`` and the relative residuals ``(K, N)``.
    Multiplicative noise makes ``(model - T) / T`` the residual with equal variance."""
    f = 1.0 / np.sqrt(1.0 + ((z[None, :] - z0[:, None]) / w[:, None]) ** 2)
    g, one = f / t, 1.0 / t  # rows of the weighted design matrix [f/T, 1/T] against 1
    sgg, sg1, s11 = np.sum(g * g, axis=1), g @ one, float(one @ one)
    sg, s1 = g.sum(axis=1), float(one.sum())
    det = sgg * s11 - sg1 * sg1
    det = np.where(np.abs(det) > 1e-300, det, np.nan)
    a, b = (sg * s11 - sg1 * s1) / det, (sgg * s1 - sg1 * sg) / det
    return a, b, a[:, None] * g + b[:, None] * one[None, :] - 1.0


def _fit_edge_model(
    z: F64, t: F64, lo: float, hi: float, w_max: float, plateau: _ModelFit | None = None
) -> _ModelFit | None:
    """Least-squares ``(z0, w, A, B)`` of the model with ``z0`` in ``[lo, hi]``: a grid over
    ``(z0, log w)`` (the model is linear in ``A, B``, solved exactly at each node), then
    ``scipy.optimize.least_squares`` on all four. ``None`` if there is no fit with ``A > 0``.

    With ``plateau`` (an edge-model fit to start from), the model of a flat top: the blur grows
    only slowly within ``+-p`` of focus, ``|u|`` replaced by ``sqrt(u^2 + p^2) - p`` (the edge
    model when ``p = 0``), five parameters; its ``w`` is then ``p + w``, the half-width of the
    top and a slope, where the search places its next frames."""
    from scipy.optimize import least_squares

    if len(z) < (6 if plateau else 5) or not hi > lo:
        return None
    spacing = float(np.min(np.diff(np.unique(z)))) if len(np.unique(z)) > 1 else 1.0
    w_min = max(spacing / 20, 1e-6)
    if plateau is None:
        grid_z, grid_w = np.meshgrid(np.linspace(lo, hi, 81), np.geomspace(w_min, w_max, 24), indexing="ij")
        zz, ww = grid_z.ravel(), grid_w.ravel()
        a, b, r = _linear_ab(z, t, zz, ww)
        cost = np.where(np.isfinite(a) & (a > 0), np.sum(r * r, axis=1), np.inf)
        k = int(np.argmin(cost))
        if not math.isfinite(float(cost[k])):
            return None
        starts = [np.array([zz[k], math.log(ww[k]), a[k], b[k]])]
    else:  # from the edge model, with tops of a few widths (the cost has a local minimum at p = 0)
        w0 = min(max(plateau.w, w_min), w_max)
        starts = [
            np.array([plateau.z0, math.log(w0), plateau.a, plateau.b, math.log(f * w0)]) for f in (0.5, 2, 5)
        ]
    p_max = max(float(np.ptp(z)), 1e-6)

    def residuals(q: F64) -> F64:
        u = z - q[0]
        if len(q) == 5:
            pw = math.exp(q[4])
            u = np.sqrt(u * u + pw * pw) - pw
        out: F64 = (q[2] / np.sqrt(1.0 + (u / math.exp(q[1])) ** 2) + q[3]) / t - 1.0
        return out

    def jacobian(q: F64) -> F64:
        d = z - q[0]
        w = math.exp(q[1])
        if len(q) == 5:
            pw = math.exp(q[4])
            root = np.sqrt(d * d + pw * pw)
            u, du_dz0, du_dlogp = root - pw, -d / root, pw * (pw / root - 1.0)
        else:
            u, du_dz0, du_dlogp = d, -np.ones_like(d), np.zeros_like(d)
        f = 1.0 / np.sqrt(1.0 + (u / w) ** 2)
        df_du = -(u / (w * w)) * f**3
        cols = [q[2] * df_du * du_dz0, q[2] * (u / w) ** 2 * f**3, f, np.ones_like(f)]
        if len(q) == 5:
            cols.append(q[2] * df_du * du_dlogp)
        out: F64 = np.column_stack(cols) / t[:, None]
        return out

    lower = [lo, math.log(w_min), 0.0, -np.inf] + ([math.log(1e-3 * w_min)] if plateau else [])
    upper = [hi, math.log(w_max), np.inf, np.inf] + ([math.log(p_max)] if plateau else [])
    lb, ub = np.array(lower), np.array(upper)
    inset = 1e-9 * np.where(np.isfinite(ub - lb), ub - lb, 1.0)  # least_squares starts strictly inside
    best = None
    for q0 in starts:
        sol = least_squares(
            residuals, np.clip(q0, lb + inset, ub - inset), jac=jacobian, bounds=(lb, ub), x_scale="jac"
        )
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None or not best.x[2] > 0:
        return None
    q, res, jac = best.x, best.fun, best.jac
    dof = len(z) - len(q)
    s2 = float(res @ res) / dof if dof > 0 else math.inf
    try:
        cov = np.linalg.inv(jac.T @ jac)
        sigma = math.sqrt(s2 * float(cov[0, 0])) if math.isfinite(s2) and cov[0, 0] > 0 else math.inf
    except np.linalg.LinAlgError:
        sigma = math.inf
    rms = math.sqrt(float(res @ res) / len(z))
    p = math.exp(float(q[4])) if len(q) == 5 else 0.0
    return _ModelFit(float(q[0]), math.exp(float(q[1])), float(q[2]), float(q[3]), sigma, rms, len(z), p, dof)


def _plateau_preferred(edge: _ModelFit, flat: _ModelFit) -> bool:
    """Whether the plateau fit explains the same samples significantly better (an F-test for its
    one extra parameter at :data:`PLATEAU_CONFIDENCE`)."""
    from scipy.special import fdtri  # the F distribution's quantile

    dof = flat.n - 5
    rss_edge, rss_flat = edge.n * edge.rms**2, flat.n * flat.rms**2
    if dof < 1 or not rss_flat < rss_edge:
        return False
    statistic = (rss_edge - rss_flat) / max(rss_flat / dof, 1e-300)
    return bool(statistic > fdtri(1, dof, PLATEAU_CONFIDENCE))


def _fit_even_model(z: F64, t: F64, lo: float, hi: float) -> _ModelFit | None:
    """Least-squares ``T = c0 + c2 u^2 + c4 u^4``, ``u = z - z0``, with ``z0`` in ``[lo, hi]``,
    on the samples of the peak's upper part (at least 40 % of the way from the lowest to the
    highest): a peak of any symmetric shape, flat-topped or pointed, where the blur grows with
    ``|z - z0|`` whatever the point-spread family. Linear in ``c`` for a given ``z0``: a grid over
    ``z0``, refined by golden-section search, then the 1-sigma of ``z0`` from the Jacobian.
    ``None`` with fewer than 6 samples there or no peak (``c2, c4`` not falling away)."""
    upper = t >= t.min() + 0.4 * (t.max() - t.min())
    z, t = z[upper], t[upper]
    if len(z) < 6 or not hi > lo:
        return None
    scale = max(float(np.ptp(z)), 1e-9)

    def solve(z0: float) -> tuple[float, F64, F64]:
        u = (z - z0) / scale
        design = np.column_stack([np.ones_like(u), u * u, u**4]) / t[:, None]
        c, *_ = np.linalg.lstsq(design, np.ones_like(u), rcond=None)
        res = design @ c - 1.0  # relative residuals, as for the edge model
        return float(res @ res), c, res

    grid = np.linspace(lo, hi, 121)
    costs = [solve(float(g))[0] for g in grid]
    k = int(np.argmin(costs))
    a, b = float(grid[max(k - 1, 0)]), float(grid[min(k + 1, len(grid) - 1)])
    golden = (math.sqrt(5) - 1) / 2
    for _ in range(40):
        x1, x2 = b - golden * (b - a), a + golden * (b - a)
        if solve(x1)[0] <= solve(x2)[0]:
            b = x2
        else:
            a = x1
    z0 = (a + b) / 2
    cost, c, _ = solve(z0)
    u_span = (z - z0) / scale
    top = float(c[0])
    if not (top > 0 and (c[1] < 0 or c[2] < 0) and np.all(c[1] * u_span**2 + c[2] * u_span**4 <= 0.02 * top)):
        return None  # not a peak at z0: a valley, a ramp or a flat line
    # d(residual)/d(z0) by central differences, for the 1-sigma of z0 (the c's refit each time)
    h = 1e-4 * scale
    jac = (solve(z0 + h)[2] - solve(z0 - h)[2]) / (2 * h)
    dof = len(z) - 4
    s2 = cost / dof if dof > 0 else math.inf
    # with the c's profiled out, var(z0) = s2 / |J|^2 (J taken along the profile)
    sigma = math.sqrt(s2 / float(jac @ jac)) if float(jac @ jac) > 0 and math.isfinite(s2) else math.inf
    half = float(np.ptp(z)) / 4  # a width for the search's next steps: a quarter of the upper part
    return _ModelFit(
        float(z0), max(half, 1e-6), float(c[0]), 0.0, sigma, math.sqrt(cost / len(z)), len(z), dof=dof
    )


def _parabola_log(z: F64, t: F64, i: int) -> float | None:
    """Vertex of the parabola through ``log T`` at the best sample and its two neighbours."""
    if i == 0 or i == len(z) - 1 or np.any(t[i - 1 : i + 2] <= 0):
        return None
    (x1, x2, x3), (y1, y2, y3) = z[i - 1 : i + 2], np.log(t[i - 1 : i + 2])
    if min(x2 - x1, x3 - x2) <= 1e-9 * max(1.0, abs(x2)):  # frames repeated at a clipped end
        return None
    # the parabola through three points, in closed form (polyfit warns on near-repeated x)
    c2 = ((y3 - y2) / (x3 - x2) - (y2 - y1) / (x2 - x1)) / (x3 - x1)
    if not c2 < 0:
        return None
    c1 = (y2 - y1) / (x2 - x1) - c2 * (x1 + x2)
    return float(np.clip(-c1 / (2 * c2), x1, x3))


def _peak(
    samples: Sequence[FocusSample], final: bool = False, flat_top: bool = True
) -> tuple[float, str, _ModelFit | None]:
    z = np.array([s.position_um for s in samples], dtype=np.float64)
    t = np.array([s.value for s in samples], dtype=np.float64)
    order = np.argsort(z, kind="stable")
    z, t = z[order], t[order]
    i = int(np.argmax(t))
    if len(z) < 3 or i == 0 or i == len(z) - 1 or not np.all(t > 0):
        return float(z[i]), "best-sample", None
    # only the peak between the best sample's neighbours counts: a second, weaker peak elsewhere
    # in the range must not pull the fit, so the model sees the samples of this peak's slopes,
    # from the best one down to where the curve turns up again (or the end of the scan)
    # (a rise of less than RISE_NOISE is noise on a flat top, not another peak)
    left, low = i, t[i]
    while left > 0 and t[left - 1] <= min(low * (1 + RISE_NOISE), t[i]):
        left -= 1
        low = min(low, t[left])
    right, low = i, t[i]
    while right < len(z) - 1 and t[right + 1] <= min(low * (1 + RISE_NOISE), t[i]):
        right += 1
        low = min(low, t[right])
    zs, ts = z[left : right + 1], t[left : right + 1]
    # the peak lies between the best sample's neighbours; when frames are dense about it, noise
    # may make a neighbour the best, and the final estimate may look one frame further out
    reach = 2 if final else 1
    zlo, zhi = float(z[max(i - reach, 0)]), float(z[min(i + reach, len(z) - 1)])
    fit = _fit_edge_model(zs, ts, zlo, zhi, w_max=float(zs[-1] - zs[0]))
    if fit is not None:
        # far tails pin A w and B but barely z0, and are where a neighbour's tail or the real
        # curve's departure from the model shows most: refit on the samples within 8 w if enough
        near = np.abs(zs - fit.z0) < 8 * fit.w
        if 6 <= np.count_nonzero(near) < len(zs):
            zs, ts = zs[near], ts[near]
            fit = _fit_edge_model(zs, ts, zlo, zhi, w_max=float(zs[-1] - zs[0]))
    # a flat top puts the best sample anywhere on it: a model of one may place the peak up to
    # two frames from it (and no farther: the top has a frame on each side by then)
    elo, ehi = float(z[max(i - 2, 0)]), float(z[min(i + 2, len(z) - 1)])
    if fit is not None and flat_top:
        # Optics whose blur grows slowly across the depth of field (a flat top) misfit the edge
        # model on both sides of the peak alike, and that misfit inflates its 1-sigma: the
        # plateau variant takes the place of the edge model where it fits clearly better.
        flat = _fit_edge_model(zs, ts, elo, ehi, w_max=float(zs[-1] - zs[0]), plateau=fit)
        if flat is not None and elo < flat.z0 < ehi and _plateau_preferred(fit, flat):
            return flat.z0, "plateau-model", flat
    # A point-spread family of another shape (a core with a halo) does not follow the edge
    # model: a symmetric even model of the peak's upper part then fits better. Whichever fits
    # the samples more closely places the peak.
    edge_ok = fit is not None and zlo < fit.z0 < zhi
    even = _fit_even_model(z, t, elo, ehi)
    if even is not None and elo < even.z0 < ehi:
        upper = t >= t.min() + 0.4 * (t.max() - t.min())  # the samples the even model fitted
        edge_rms = math.inf
        if fit is not None:
            edge_rms = math.sqrt(float(np.mean((fit.values(z[upper]) / t[upper] - 1.0) ** 2)))
        if not edge_ok or even.rms < EVEN_PREFERRED * edge_rms:
            return even.z0, "even-model", even
    if fit is not None and edge_ok:
        return fit.z0, "edge-model", fit
    vertex = _parabola_log(z, t, i)
    if vertex is not None:
        return vertex, "parabola", None
    return float(z[i]), "best-sample", None


def peak_from_samples(samples: Sequence[FocusSample]) -> tuple[float, str]:
    """The focus peak of a set of samples (any order) and how it was found: ``"edge-model"``
    (the module docstring's model fitted to the best sample's peak, ``z0`` strictly between its
    neighbours), ``"even-model"`` (the even model of the peak's top, for curves of other
    shapes), ``"parabola"`` (on ``log T`` through the best sample and its neighbours) or
    ``"best-sample"`` (too few samples, or the best one at the end of the scan)."""
    best, how, _ = _peak(samples)
    return best, how


def search_focus(
    measure_at: Callable[[float], float],
    center_um: float,
    half_range_um: float,
    *,
    tolerance_um: float,
    max_frames: int = 12,
    limits_um: tuple[float, float] | None = None,
) -> FocusSearch:
    """Find the position of the focus peak in ``[center - half_range, center + half_range]``
    (clipped to ``limits_um``) with at most ``max_frames`` calls of ``measure_at(z)`` (move, grab,
    measure: one frame each; ``z`` is always inside the range).

    A coarse scan of about half the frames, evenly spaced over the range, finds the best peak
    (so a weaker peak elsewhere cannot capture the search); the rest go one at a time where the
    model fit says they help most: first to either side of the estimated peak at about one model
    width ``w`` (the slopes carry the position information), then at the estimate itself. The
    search stops early once the fit's 1-sigma is below a tenth of ``tolerance_um``.

    ``converged`` is False, with a message, if the best sample is at an end of the range, the
    model fit was rejected (``peak_fit`` is then ``"parabola"`` or ``"best-sample"``), or its
    1-sigma exceeds ``tolerance_um``.
    """
    if max_frames < 3:
        raise MeasurementError(f"focus search needs max_frames >= 3, got {max_frames}")
    if not (half_range_um > 0 and tolerance_um > 0):
        raise MeasurementError(
            f"focus search: half_range_um ({half_range_um}) and tolerance_um ({tolerance_um}) must be positive"
        )
    lo, hi = center_um - half_range_um, center_um + half_range_um
    if limits_um is not None:
        lo, hi = max(lo, limits_um[0]), min(hi, limits_um[1])
    if not hi > lo:
        raise MeasurementError(
            f"focus search: the range {center_um} +- {half_range_um} um lies outside the limits {limits_um}"
        )
    samples: list[FocusSample] = []

    def take(z: float) -> None:
        z = float(min(max(z, lo), hi))
        samples.append(FocusSample(z, float(measure_at(z))))

    n_coarse = min(max(3, max_frames // 2 + 1), max_frames)
    # the coarse frames sit at the centres of equal cells, not on the ends: an end frame sees
    # only one side of the range, and the peak is never more than half a cell from a frame
    spacing = (hi - lo) / n_coarse
    for z in np.linspace(lo + spacing / 2, hi - spacing / 2, n_coarse):
        take(float(z))
    edge_step = spacing / 2
    while len(samples) < max_frames:
        # frames go where the edge model says: the plateau variant, fitted to a curve that is
        # still mostly tails, widens the steps and leaves one slope of a sharp peak unsampled
        best, how, fit = _peak(samples, flat_top=False)
        if how == "best-sample" and best in (lo, hi):
            # the peak is beyond the end, or between it and the next frame: look inside, closer
            # each time, until the frames say which (or the step is below the tolerance)
            if edge_step < tolerance_um:
                break
            take(best - edge_step if best == hi else best + edge_step)
            edge_step /= 2
            continue
        if fit is not None and fit.n >= 7 and fit.sigma_z0 < tolerance_um / 10:
            # trust the sigma only with 3 degrees of freedom and frames on both slopes of the
            # peak: tails alone fit the model closely yet place z0 by its shape, not by data
            dz = np.array([s.position_um for s in samples]) - best
            near = np.abs(dz) < 2 * fit.reach
            if np.any(near & (dz < 0)) and np.any(near & (dz > 0)):
                break
        w = fit.reach if fit is not None else spacing / 4
        step = min(max(w, 2 * tolerance_um), spacing / 2)
        z_all = np.array([s.position_um for s in samples])
        # the slopes on both sides of the estimate first (they carry the position), then its top;
        # a candidate next to an earlier frame adds little, so take the first one clear of them
        cands = np.clip(best + step * np.array([-1.0, 1.0, 0.0, -0.5, 0.5, -0.25, 0.25]), lo, hi)
        gaps = np.min(np.abs(cands[:, None] - z_all[None, :]), axis=1)
        clear = np.flatnonzero(gaps >= step / 3)
        z_next = float(cands[clear[0]] if clear.size else cands[int(np.argmax(gaps))])
        take(z_next)
    best, how, fit = _peak(samples)
    if how not in MODELS:
        best, how, fit = _peak(samples, final=True)
    return _result(samples, best, how, fit, lo, hi, tolerance_um)


def _result(
    samples: list[FocusSample], best: float, how: str, fit: _ModelFit | None, lo: float, hi: float, tol: float
) -> FocusSearch:
    message = ""
    values = [s.value for s in samples]
    low = min(values)
    rise = (max(values) - low) / low if low > 0 else math.inf
    if rise < FLAT_RISE:
        message = (
            f"the focus curve is flat: its highest frame is only {100 * rise:.1f} % above its lowest "
            "(this measure sees no change of focus in this region)"
        )
    elif how == "best-sample" and best in (
        samples[0].position_um,
        max(s.position_um for s in samples),
        min(s.position_um for s in samples),
    ):
        message = f"the sharpest frame is at the end of the range ({best:.2f} um): widen or move the range"
    elif how not in MODELS:
        end = min(best - lo, hi - best)
        message = (
            f"the edge model was rejected, {how} estimate {end:.2f} um from the end of the range "
            "(near the end, the peak may lie outside it)"
        )
    elif fit is not None and fit.sigma > tol:
        message = f"the peak is uncertain to {fit.sigma:.2f} um (1 sigma), more than the tolerance {tol} um"
    return FocusSearch(
        best_um=best,
        samples=tuple(samples),
        peak_fit=how,
        converged=not message,
        message=message,
        sigma_um=fit.sigma if fit is not None else math.inf,
    )
