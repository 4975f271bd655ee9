"""Circle fits: Kasa, Pratt, Taubin, Hyper and geometric (Levenberg-Marquardt), with RANSAC (see fit.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine import FitError
from microalign.plugins.vision.lsq import (
    MAX_RADIUS,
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

CircleMethod = Literal["hyper", "pratt", "taubin", "kasa", "geometric"]


@dataclass(frozen=True)
class CircleFit:
    """A circle ``|p - center| = radius``; all lengths in the points' units."""

    center: tuple[float, float]
    radius: float
    residuals: F64  # (N,) signed geometric distances |p - c| - r, for all input points
    inliers: NDArray[np.bool_]  # (N,) True for the points used in the final fit
    rms: float  # RMS residual over the inliers
    center_sigma: tuple[float, float]  # 1-sigma standard errors, cov = s^2 (J^T J)^-1
    radius_sigma: float
    method: str  # "hyper", "pratt", "taubin", "kasa" or "geometric"
    iterations: int  # Levenberg-Marquardt iterations of the final fit (0 for algebraic fits)


def _algebraic_circle(q: F64, method: str) -> tuple[F64, float]:
    """Centre and radius of ``A z + B x + C y + D = 0`` (``z = x^2 + y^2``) on normalised points.

    Minimises ``A^T M A`` (``M = Z^T Z / n``) subject to ``A^T N A = 1``; the constraint selects
    the method (Al-Sharadqah & Chernov 2009): Kasa ``A = 1``; Pratt ``B^2 + C^2 - 4AD``; Taubin
    ``4 zbar A^2 + B^2 + C^2`` (centred data); Hyper ``2 Taubin - Pratt``. With ``M = Y^2`` from
    the SVD of ``Z`` it becomes the symmetric eigenproblem ``Y^-1 N Y^-1 b = (1/eta) b``, and the
    answer is ``A = Y^-1 b`` for the smallest positive ``eta``."""
    z = np.sum(q * q, axis=1)
    zbar = float(z.mean())
    design = np.column_stack([z, q[:, 0], q[:, 1], np.ones(len(q))])
    if len(q) == 3:  # a zero row changes nothing but gives the SVD its 4th (zero) singular value
        design = np.vstack([design, np.zeros(4)])
    _, sv, vt = np.linalg.svd(design / math.sqrt(len(q)), full_matrices=False)
    if sv[3] <= 1e-12 * sv[0]:
        a = vt[3]  # the points fit a circle exactly: every method gives this null vector
    else:
        pratt = np.array([[0, 0, 0, -2], [0, 1, 0, 0], [0, 0, 1, 0], [-2, 0, 0, 0]], dtype=np.float64)
        taubin = np.diag([4 * zbar, 1.0, 1.0, 0.0])
        constraint = {
            "kasa": np.diag([1.0, 0.0, 0.0, 0.0]),
            "pratt": pratt,
            "taubin": taubin,
            "hyper": 2 * taubin - pratt,
        }[method]
        y_inv = vt.T @ np.diag(1.0 / sv) @ vt
        mu, vec = np.linalg.eigh(y_inv @ constraint @ y_inv)
        a = y_inv @ vec[:, int(np.argmax(mu))]  # largest 1/eta > 0 is the smallest positive eta
    if a[0] == 0.0:
        raise FitError("circle fit: the points are collinear (the algebraic fit is a line)")
    centre = -a[1:3] / (2 * a[0])
    disc = float(a[1] ** 2 + a[2] ** 2 - 4 * a[0] * a[3])
    radius = math.sqrt(max(disc, 0.0)) / (2 * abs(float(a[0])))
    if not radius < MAX_RADIUS:
        raise FitError(f"circle fit: the points are nearly collinear (radius {radius:.3g} x their spread)")
    return centre, radius


def _circle_residuals(q: F64, params: F64) -> tuple[F64, F64]:
    """Residuals ``|q - c| - r`` and their Jacobian ``(N, 3)`` in ``(cx, cy, r)``."""
    d = q - params[:2]
    rho = np.hypot(d[:, 0], d[:, 1])
    safe = np.where(rho > 0, rho, 1.0)  # a point at the centre has no direction: derivative 0
    jac = np.column_stack([-d[:, 0] / safe, -d[:, 1] / safe, -np.ones(len(q))])
    return rho - params[2], jac


def _fit_circle_once(q: F64, method: str) -> tuple[F64, int]:
    """``(cx, cy, r)`` in the frame of ``q``, fitted after centring and scaling ``q`` again: a
    RANSAC subset is not centred, and the Taubin and Hyper constraints assume it is."""
    qq, mean, scale = normalise(q, "circle")
    centre, radius = _algebraic_circle(qq, "hyper" if method == "geometric" else method)
    params, iterations = np.array([centre[0], centre[1], radius]), 0
    if method == "geometric":
        params, iterations = levenberg_marquardt(lambda x: _circle_residuals(qq, x), params)
    return np.array([*(mean + scale * params[:2]), scale * params[2]]), iterations


def _circumcircles(q: F64, idx: NDArray[np.intp]) -> F64:
    """``(H, 3)`` circles ``(cx, cy, r)`` through the sampled point triples (NaN if collinear)."""
    a, b, c = q[idx[:, 0]], q[idx[:, 1]] - q[idx[:, 0]], q[idx[:, 2]] - q[idx[:, 0]]
    det = 2 * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0])
    bb, cc = np.sum(b * b, axis=1), np.sum(c * c, axis=1)
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, np.nan)
    u = np.column_stack([(c[:, 1] * bb - b[:, 1] * cc) / det, (b[:, 0] * cc - c[:, 0] * bb) / det])
    return np.column_stack([a + u, np.hypot(u[:, 0], u[:, 1])])


def fit_circle(
    points: ArrayLike,
    *,
    method: CircleMethod = "geometric",
    ransac_threshold: float | None = None,
    ransac_iterations: int = 200,
    seed: int = 0,
    min_inlier_fraction: float = 0.2,
    radius_range: tuple[float, float] | None = None,
) -> CircleFit:
    """Fit a circle to ``(N, 2)`` points, ``N >= 3``.

    ``method``: ``"kasa"`` (biased low on arcs: about ``-29 s^2/R`` on 120 deg), ``"pratt"``,
    ``"taubin"``, ``"hyper"`` (essentially unbiased; same centre as Pratt) or ``"geometric"``:
    Levenberg-Marquardt on ``sum (|p - c| - r)^2`` seeded with Hyper.

    ``ransac_threshold`` (points' units): RANSAC over ``ransac_iterations`` 3-point circles drawn
    with ``np.random.default_rng(seed)``; inliers are ``|residual| < threshold``. The best
    consensus is refitted with ``method``, its inliers re-selected and refitted once more. Fails if
    fewer than 3 or fewer than ``min_inlier_fraction`` of the points are inliers.

    ``radius_range`` ``(lo, hi)`` (points' units): what is known of the circle's size. RANSAC then
    draws only circles of that size (a ring of another size nearby cannot take the consensus), and
    a fitted radius outside it is a FitError saying what was fitted.

    The sigmas always come from the geometric residuals and Jacobian at the returned circle.
    """
    p = as_points(points, 3, "circle")
    q, mean, scale = normalise(p, "circle")
    inliers = np.ones(len(q), dtype=bool)
    if ransac_threshold is not None:
        if not ransac_threshold > 0:
            raise FitError(f"circle fit: ransac_threshold must be positive, got {ransac_threshold}")
        thr = ransac_threshold / scale
        rng = np.random.default_rng(seed)
        circles = _circumcircles(q, distinct_samples(rng, len(q), 3, ransac_iterations))
        res = np.hypot(q[:, 0] - circles[:, :1], q[:, 1] - circles[:, 1:2]) - circles[:, 2:]
        if radius_range is not None:  # circles of another size are not candidates
            sized = (circles[:, 2:] * scale >= radius_range[0]) & (circles[:, 2:] * scale <= radius_range[1])
            res = np.where(sized, res, np.inf)
        inliers = np.abs(res[consensus(res, thr)]) < thr
        for _ in range(2):
            check_inliers(inliers, 3, min_inlier_fraction, "circle")
            params, _ = _fit_circle_once(q[inliers], method)
            inliers = np.abs(_circle_residuals(q, params)[0]) < thr
        check_inliers(inliers, 3, min_inlier_fraction, "circle")
    params, iterations = _fit_circle_once(q[inliers], method)
    if radius_range is not None and not radius_range[0] <= scale * params[2] <= radius_range[1]:
        raise FitError(
            f"circle fit: radius {scale * params[2]:.4g} at ({mean[0] + scale * params[0]:.4g}, "
            f"{mean[1] + scale * params[1]:.4g}), outside the expected {radius_range[0]:.4g} .. "
            f"{radius_range[1]:.4g} ({int(inliers.sum())} of {len(q)} points): not the circle expected"
        )
    res, _ = _circle_residuals(q, params)
    _, jac = _circle_residuals(q[inliers], params)
    cov = covariance(jac, sigma2(res[inliers], 3))
    sig = np.sqrt(np.diag(cov)) * scale
    return CircleFit(
        center=(float(mean[0] + scale * params[0]), float(mean[1] + scale * params[1])),
        radius=float(scale * params[2]),
        residuals=res * scale,
        inliers=inliers,
        rms=float(np.sqrt(np.mean(res[inliers] ** 2)) * scale),
        center_sigma=(float(sig[0]), float(sig[1])),
        radius_sigma=float(sig[2]),
        method=method,
        iterations=iterations,
    )
