"""Ellipse fits: Halir-Flusser direct, refined by orthogonal distances, with RANSAC (see fit.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine import FitError
from microalign.plugins.vision.lsq import (
    MAX_RADIUS,
    RANK_TOL,
    as_points,
    check_inliers,
    consensus,
    covariance,
    distinct_samples,
    levenberg_marquardt,
    normalise,
    sigma2,
)

F64 = NDArray[np.float64]

EllipseMethod = Literal["direct", "geometric"]


@dataclass(frozen=True)
class EllipseFit:
    """An ellipse: centre, half axes ``(a, b)`` with ``a >= b``, and the angle of the ``a`` axis
    measured from +x towards +y (in image coordinates ``(u, v)``, from +u towards +v), in
    ``(-90, 90]`` degrees."""

    center: tuple[float, float]
    half_axes: tuple[float, float]
    angle_deg: float
    residuals: F64  # (N,) signed orthogonal point-to-ellipse distances (positive outside)
    inliers: NDArray[np.bool_]
    rms: float
    center_sigma: tuple[float, float]
    method: str  # "direct" (Halir-Flusser) or "geometric"
    half_axes_sigma: tuple[float, float] = (math.inf, math.inf)
    angle_sigma_deg: float = math.inf  # large for a near-circle, where the angle is undefined
    iterations: int = 0


def _direct_ellipse(q: F64) -> F64:
    """Halir & Flusser (1998) direct least squares: the conic ``(A..F)`` minimising
    ``sum (A x^2 + B xy + C y^2 + D x + E y + F)^2`` subject to ``4AC - B^2 = 1``."""
    d1 = np.column_stack([q[:, 0] ** 2, q[:, 0] * q[:, 1], q[:, 1] ** 2])
    d2 = np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))])
    sv = np.linalg.svd(np.hstack([d1, d2]), compute_uv=False)
    if sv[4] <= RANK_TOL * sv[0]:
        raise FitError(f"ellipse fit: the {len(q)} points do not determine a conic (fewer than 5 distinct)")
    s1, s2, s3 = d1.T @ d1, d1.T @ d2, d2.T @ d2
    t = -np.linalg.solve(s3, s2.T)
    m = s1 + s2 @ t
    m = np.array([m[2] / 2, -m[1], m[0] / 2])  # C1^-1 M, C1 the constraint's 3x3 block
    _, vec = np.linalg.eig(m)
    vec = np.real(vec)
    cond = 4 * vec[0] * vec[2] - vec[1] ** 2
    if not np.any(cond > 0):
        raise FitError("ellipse fit: the best conic through the points is not an ellipse")
    a1 = vec[:, int(np.argmax(cond))]
    return np.concatenate([a1, t @ a1])


def _conic_to_params(conic: F64) -> F64:
    """``(cx, cy, a, b, theta)`` of a conic, ``a >= b``, or FitError if it is not a real ellipse."""
    a, b, c, d, e, f = conic
    if not 4 * a * c - b * b > 0:
        raise FitError("ellipse fit: the fitted conic is not an ellipse (4AC - B^2 <= 0)")
    centre = np.linalg.solve(np.array([[2 * a, b], [b, 2 * c]]), -np.array([d, e]))
    f0 = f + (d * centre[0] + e * centre[1]) / 2  # the conic's value at the centre
    lam, vec = np.linalg.eigh(np.array([[a, b / 2], [b / 2, c]]) * (-np.sign(f0)))
    if not (f0 != 0 and lam[0] > 0):
        raise FitError("ellipse fit: the fitted conic is an imaginary or point ellipse")
    axes = np.sqrt(abs(f0) / lam)  # lam ascending, so axes[0] is the major half axis
    return np.array([centre[0], centre[1], axes[0], axes[1], math.atan2(vec[1, 0], vec[0, 0])])


def _ellipse_residuals(q: F64, params: F64) -> tuple[F64, F64] | None:
    """Signed orthogonal distances to the ellipse and their Jacobian ``(N, 5)`` in
    ``(cx, cy, a, b, theta)``; ``None`` for a non-positive axis.

    The closest point follows Eberly ("Distance from a point to an ellipse"): in the first
    quadrant of the ellipse's frame with ``e0 >= e1`` it is ``x_i = e_i^2 y_i / (t + e_i^2)`` where
    ``t`` solves ``sum (e_i y_i / (t + e_i^2))^2 = 1``, found by Newton's method from below, with
    Eberly's special cases on the axes. By the envelope theorem the derivative of the distance is
    ``-n . dX/dparam`` at the fixed closest point ``X``, ``n`` the outward unit normal there."""
    cx, cy, a, b, th = params
    if not (a > 0 and b > 0):
        return None
    ct, st = math.cos(th), math.sin(th)
    dx, dy = q[:, 0] - cx, q[:, 1] - cy
    u, v = ct * dx + st * dy, -st * dx + ct * dy
    swap = a < b
    e0, e1 = (b, a) if swap else (a, b)
    y0, y1 = (np.abs(v), np.abs(u)) if swap else (np.abs(u), np.abs(v))
    z0, z1 = y0 / e0, y1 / e1
    r0 = (e0 / e1) ** 2
    n0 = r0 * z0
    # a point on the major axis inside the evolute has its closest point off the axis (Eberly)
    inner = (y1 == 0) & (e0 * y0 < e0 * e0 - e1 * e1)
    # F(s) = (n0 / (s + r0))^2 + (z1 / (s + 1))^2 - 1 is convex and decreasing for s > -1, and
    # both starting values are where one term alone is 1, so F >= 0: Newton from there climbs
    # monotonically to the root without overshooting (no bisection needed)
    s = np.where(inner, 0.0, np.maximum(z1 - 1, n0 - r0))
    z1s = np.where(inner, 1.0, z1)
    for _ in range(100):
        # a zero numerator makes its term vanish: keep its denominator away from 0
        d0, d1 = np.where(n0 > 0, s + r0, 1.0), np.where(z1s > 0, s + 1, 1.0)
        t0, t1 = n0 / d0, z1s / d1
        f = t0 * t0 + t1 * t1 - 1
        step = f / (2 * (t0 * t0 / d0 + t1 * t1 / d1))
        step = np.where(inner | (f <= 0), 0.0, step)
        s = s + step
        if np.all(np.abs(step) <= 1e-15 * (1 + np.abs(s))):
            break
    x0 = r0 * y0 / np.where(y0 > 0, s + r0, 1.0)
    x1 = y1 / np.where(y1 > 0, s + 1, 1.0)
    xde0 = np.where(inner, e0 * y0 / np.where(inner, e0 * e0 - e1 * e1, 1.0), 0.0)
    x0 = np.where(inner, e0 * xde0, x0)
    x1 = np.where(inner, e1 * np.sqrt(np.maximum(1 - xde0 * xde0, 0.0)), x1)
    x1 = np.where((y0 == 0) & (y1 == 0), e1, x1)  # the centre: the nearest points end the minor axis
    if swap:
        y0, y1, x0, x1 = y1, y0, x1, x0
    xu, xv = np.copysign(x0, u), np.copysign(x1, v)
    dist = np.hypot(u - xu, v - xv)
    sign = np.where((u / a) ** 2 + (v / b) ** 2 >= 1, 1.0, -1.0)
    nu, nv = xu / (a * a), xv / (b * b)
    nn = np.hypot(nu, nv)
    nu, nv = nu / nn, nv / nn
    jac = np.column_stack(
        [
            -(ct * nu - st * nv),  # n in the points' frame is R n_local
            -(st * nu + ct * nv),
            -nu * xu / a,
            -nv * xv / b,
            nu * xv - nv * xu,
        ]
    )
    return sign * dist, jac


def _ransac_ellipse(
    q: F64,
    thr: float,
    iterations: int,
    seed: int,
    major: tuple[float, float] | None = None,
    ratio: tuple[float, float] | None = None,
) -> NDArray[np.bool_]:
    """Inliers of the best 5-point conic that is an ellipse (with its major half-axis in ``major``,
    in ``q``'s units, and its axis ratio ``b / a`` in ``ratio``, if given), by Sampson distance."""
    idx = distinct_samples(np.random.default_rng(seed), len(q), 5, iterations)
    s = q[idx]
    rows = np.stack([s[..., 0] ** 2, s[..., 0] * s[..., 1], s[..., 1] ** 2, s[..., 0], s[..., 1]], axis=-1)
    rows = np.concatenate([rows, np.ones((*s.shape[:2], 1))], axis=-1)
    conics = np.linalg.svd(rows)[2][:, -1, :]  # (H, 6): null vectors of the 5x6 systems
    a, b, c, d, e, f = (conics[:, i : i + 1] for i in range(6))
    x, y = q[:, 0], q[:, 1]
    val = a * x * x + b * x * y + c * y * y + d * x + e * y + f  # Sampson distances, (H, N)
    grad = np.hypot(2 * a * x + b * y + d, b * x + 2 * c * y + e)
    good = (4 * a * c - b * b > 0) & np.all(grad > 0, axis=1, keepdims=True)
    if major is not None or ratio is not None:
        good &= _shape_in(conics, major, ratio)[:, None]
    res = np.where(good, val / np.where(grad > 0, grad, 1.0), np.inf)
    best: NDArray[np.bool_] = np.abs(res[consensus(res, thr)]) < thr
    return best


def _shape_in(
    conics: F64, major: tuple[float, float] | None, ratio: tuple[float, float] | None
) -> NDArray[np.bool_]:
    """For ``(H, 6)`` conics, whether each is an ellipse with its major half-axis in ``major`` and
    its axis ratio (minor / major) in ``ratio`` (either ``None``: not checked): about its centre
    ``x0`` the conic is ``x^T M x = -F'``, half-axes ``sqrt(-F' / lambda_i(M))`` (a conic and its
    negative are one curve: each is signed so that ``M`` is positive first)."""
    a, b, c, d, e, f = (conics * np.where(conics[:, :1] + conics[:, 2:3] < 0, -1.0, 1.0)).T  # M positive
    det = a * c - b * b / 4
    with np.errstate(divide="ignore", invalid="ignore"):
        x0 = (b * e / 4 - c * d / 2) / det
        y0 = (b * d / 4 - a * e / 2) / det
        g = f + (d * x0 + e * y0) / 2  # the constant term about the centre
        mean, half_gap = (a + c) / 2, np.hypot((a - c) / 2, b / 2)
        smallest = mean - half_gap  # the smaller eigenvalue of M: along the major axis
        semi = np.sqrt(-g / smallest)
        aspect = np.sqrt(smallest / (mean + half_gap))  # b / a = sqrt(lambda_min / lambda_max)
    ok: NDArray[np.bool_] = (det > 0) & np.isfinite(semi)
    if major is not None:
        ok &= (semi >= major[0]) & (semi <= major[1])
    if ratio is not None:
        ok &= (aspect >= ratio[0]) & (aspect <= ratio[1])
    return ok


def _sampson(q: F64, conic: F64) -> F64:
    """First-order distances ``Q(p) / |grad Q(p)|`` to a conic (0 where both vanish)."""
    a, b, c, d, e, f = conic
    x, y = q[:, 0], q[:, 1]
    val = a * x * x + b * x * y + c * y * y + d * x + e * y + f
    grad = np.hypot(2 * a * x + b * y + d, b * x + 2 * c * y + e)
    out: F64 = np.divide(val, grad, out=np.where(val == 0, 0.0, np.inf), where=grad > 0)
    return out


def _check_is_ellipse(q: F64, conic: F64, params: F64) -> None:
    """Direct fits return an ellipse whatever the data: reject it when the points are an open
    curve. The unconstrained algebraic conic (null vector of the design matrix) is compared: if
    it is not an ellipse and fits at less than half the ellipse's RMS Sampson distance, the data
    are a hyperbola, parabola or line pair. Noisy short elliptic arcs, whose free conic may be a
    hyperbola by chance, fit both about equally and pass."""
    if params[2] > MAX_RADIUS:
        raise FitError(
            f"ellipse fit: the points lie on an open curve (half axis {params[2]:.3g} x their spread)"
        )
    x, y = q[:, 0], q[:, 1]
    design = np.column_stack([x * x, x * y, y * y, x, y, np.ones(len(q))])
    free = np.linalg.svd(design, full_matrices=False)[2][-1]
    if 4 * free[0] * free[2] - free[1] ** 2 > 0:
        return
    rms_free = float(np.sqrt(np.mean(_sampson(q, free) ** 2)))
    rms_ellipse = float(np.sqrt(np.mean(_sampson(q, conic) ** 2)))
    if rms_free < 0.5 * rms_ellipse:
        raise FitError(
            f"ellipse fit: the points lie on a hyperbola, parabola or line pair, not an ellipse "
            f"(that conic fits {rms_ellipse / max(rms_free, 1e-300):.3g}x better than the best ellipse)"
        )


def _fit_ellipse_once(q: F64, method: str) -> tuple[F64, int]:
    """``(cx, cy, a, b, theta)`` in the frame of ``q``, fitted after centring and scaling it."""
    qq, mean, scale = normalise(q, "ellipse")
    conic = _direct_ellipse(qq)
    params = _conic_to_params(conic)
    _check_is_ellipse(qq, conic, params)
    iterations = 0
    try:
        if method == "geometric":
            params, iterations = levenberg_marquardt(
                lambda x: _ellipse_residuals(qq, x), params, max_iter=500
            )
    except FitError as e:
        # seen on arcs under ~60 deg: the orthogonal least-squares optimum drifts to an open curve
        raise FitError(
            f"ellipse fit: {e}; the arc is probably too short to determine an ellipse: use more of "
            "the rim, fit a circle, or use method='direct' (biased on short arcs)"
        ) from e
    return np.array(
        [*(mean + scale * params[:2]), scale * params[2], scale * params[3], params[4]]
    ), iterations


def fit_ellipse(
    points: ArrayLike,
    *,
    method: EllipseMethod = "geometric",
    ransac_threshold: float | None = None,
    ransac_iterations: int = 300,
    seed: int = 0,
    min_inlier_fraction: float = 0.2,
    major_half_axis_range: tuple[float, float] | None = None,
    axis_ratio_range: tuple[float, float] | None = None,
) -> EllipseFit:
    """Fit an ellipse to ``(N, 2)`` points, ``N >= 5``.

    ``"direct"``: Halir-Flusser on normalised points (biased towards small eccentric ellipses on
    short arcs; docs/method.md). ``"geometric"``: Levenberg-Marquardt on the orthogonal distances,
    parametrised by centre, half axes and angle, seeded with the direct fit. RANSAC as in
    :func:`fit_circle`, over 5-point conics, scored by Sampson distance ``Q(p) / |grad Q(p)|``.

    ``major_half_axis_range`` ``(lo, hi)`` (points' units): what is known of the size. A circle
    seen from any side is an ellipse whose major half-axis is its radius; RANSAC then draws only
    ellipses of that size (four times ``ransac_iterations`` of them: most samples are dropped),
    and a fitted one outside it is a FitError saying what was fitted.

    ``axis_ratio_range`` ``(lo, hi)``: what is known of the view. A circle whose normal is
    ``tilt`` from the line of sight is seen foreshortened to ``b / a = cos(tilt)``; RANSAC then
    draws only ellipses of such a shape, and a fitted one of another is a FitError.
    """
    p = as_points(points, 5, "ellipse")
    q, mean, scale = normalise(p, "ellipse")
    inliers = np.ones(len(q), dtype=bool)
    if ransac_threshold is not None:
        if not ransac_threshold > 0:
            raise FitError(f"ellipse fit: ransac_threshold must be positive, got {ransac_threshold}")
        thr = ransac_threshold / scale
        major = (
            None
            if major_half_axis_range is None
            else (
                major_half_axis_range[0] / scale,
                major_half_axis_range[1] / scale,
            )
        )
        # with a known size most 5-point samples give another size and are dropped: draw 4x more
        known = major is not None or axis_ratio_range is not None
        draws = 4 * ransac_iterations if known else ransac_iterations
        inliers = _ransac_ellipse(q, thr, draws, seed, major, axis_ratio_range)
        for _ in range(2):
            check_inliers(inliers, 5, min_inlier_fraction, "ellipse")
            params, _ = _fit_ellipse_once(q[inliers], method)
            out = _ellipse_residuals(q, params)
            if out is None:
                raise FitError("ellipse fit: RANSAC refit gave a degenerate ellipse")
            inliers = np.abs(out[0]) < thr
        check_inliers(inliers, 5, min_inlier_fraction, "ellipse")
    params, iterations = _fit_ellipse_once(q[inliers], method)
    out = _ellipse_residuals(q, params)
    if out is None:
        raise FitError("ellipse fit: the fitted ellipse is degenerate")
    res, jac = out[0], out[1][inliers]
    cov = covariance(jac, sigma2(res[inliers], 5))
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    cx, cy, a, b, th = params
    if a < b:  # keep a >= b: the same ellipse with the axes' roles and the angle swapped
        a, b, th, sig = b, a, th + math.pi / 2, sig[[0, 1, 3, 2, 4]]
    if major_half_axis_range is not None and not (
        major_half_axis_range[0] <= scale * a <= major_half_axis_range[1]
    ):
        raise FitError(
            f"ellipse fit: half-axes {scale * a:.4g} x {scale * b:.4g} at ({mean[0] + scale * cx:.4g}, "
            f"{mean[1] + scale * cy:.4g}), the major one outside the expected {major_half_axis_range[0]:.4g} "
            f".. {major_half_axis_range[1]:.4g} ({int(inliers.sum())} of {len(q)} points): not the ring expected"
        )
    if axis_ratio_range is not None and not axis_ratio_range[0] <= b / a <= axis_ratio_range[1]:
        raise FitError(
            f"ellipse fit: half-axes {scale * a:.4g} x {scale * b:.4g} at ({mean[0] + scale * cx:.4g}, "
            f"{mean[1] + scale * cy:.4g}), axis ratio {b / a:.3f} outside the expected "
            f"{axis_ratio_range[0]:.3f} .. {axis_ratio_range[1]:.3f} ({int(inliers.sum())} of {len(q)} "
            "points): not a circle seen from the side expected"
        )
    angle = math.degrees(th) % 180.0
    angle = angle - 180.0 if angle > 90.0 else angle
    return EllipseFit(
        center=(float(mean[0] + scale * cx), float(mean[1] + scale * cy)),
        half_axes=(float(scale * a), float(scale * b)),
        angle_deg=float(angle),
        residuals=res * scale,
        inliers=inliers,
        rms=float(np.sqrt(np.mean(res[inliers] ** 2)) * scale),
        center_sigma=(float(sig[0] * scale), float(sig[1] * scale)),
        method=method,
        half_axes_sigma=(float(sig[2] * scale), float(sig[3] * scale)),
        angle_sigma_deg=float(math.degrees(sig[4])),
        iterations=iterations,
    )
