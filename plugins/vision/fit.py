"""Circle, ellipse and line fits to 2-D points, with honest uncertainties and optional RANSAC.

Points are an ``(N, 2)`` array of ``(x, y)`` in any one unit (px, or um after scaling edge points
by ``(k_x, k_y)``: METHOD.md says to fit round objects in um). Every fit first moves the points to
their centroid and divides by their RMS distance from it, so that far-shifted or tiny-scale data
are solved at unit scale, then checks the rank of what it solves. Results come back in the
points' units.

Uncertainties are the usual linearised ones: with the geometric residuals ``d`` and their
Jacobian ``J`` with respect to the parameters at the solution, ``cov = s^2 (J^T J)^-1`` with
``s^2 = sum(d^2) / (n - p)``. They assume independent, equal noise on the points and are
``inf`` when ``n == p`` (nothing is left to estimate the noise from).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine.errors import FitError

__all__ = ["CircleFit", "EllipseFit", "LineFit", "fit_circle", "fit_ellipse", "fit_line"]

F64 = NDArray[np.float64]
CircleMethod = Literal["hyper", "pratt", "taubin", "kasa", "geometric"]
EllipseMethod = Literal["direct", "geometric"]

_RANK_TOL = 1e-10  # smallest/largest singular value below which a normalised system is singular
_MAX_RADIUS = 1e8  # a fitted radius this many times the points' spread means "a line, not a circle"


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


@dataclass(frozen=True)
class LineFit:
    """A line through ``point`` along the unit vector ``direction``."""

    point: tuple[float, float]  # weighted centroid of the inliers
    direction: tuple[float, float]  # unit vector (sign arbitrary)
    residuals: F64  # (N,) signed perpendicular distances, positive to the left of `direction`
    inliers: NDArray[np.bool_]
    rms: float  # weighted RMS residual over the inliers
    angle_sigma_deg: float
    offset_sigma: float  # of the line's perpendicular position at `point`


# ---------------------------------------------------------------------------------- shared tools


def _as_points(points: ArrayLike, minimum: int, what: str) -> F64:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise FitError(f"{what} fit: expected points of shape (N, 2), got {p.shape}")
    bad = int(np.count_nonzero(~np.isfinite(p).all(axis=1)))
    if bad:
        raise FitError(f"{what} fit: {bad} of {len(p)} points have non-finite coordinates")
    if len(p) < minimum:
        raise FitError(f"{what} fit needs at least {minimum} points, got {len(p)}")
    return p


def _normalise(p: F64, what: str) -> tuple[F64, F64, float]:
    """``(q, mean, scale)`` with ``q = (p - mean) / scale`` of unit RMS radius, after checking the
    points span two dimensions (a circle or ellipse needs that; lines check for themselves)."""
    mean = p.mean(axis=0)
    d = p - mean
    scale = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    # coincidence is relative to the coordinates' magnitude: far-shifted points lose digits
    if scale <= 1e-12 * float(np.max(np.abs(mean))) or scale == 0.0:
        raise FitError(f"{what} fit: all {len(p)} points coincide")
    q = d / scale
    sv = np.linalg.svd(q, compute_uv=False)
    if sv[1] <= _RANK_TOL * sv[0]:
        raise FitError(f"{what} fit: the {len(p)} points are collinear (rank 1 after centring)")
    return q, mean, scale


def _levenberg_marquardt(
    fun: Callable[[F64], tuple[F64, F64] | None], x0: F64, *, max_iter: int = 200, xtol: float = 1e-13
) -> tuple[F64, int]:
    """Minimise ``sum(r(x)^2)``; ``fun(x)`` returns ``(r, J)`` or ``None`` for invalid ``x``.

    Marquardt's scaling ``(J^T J + lam diag(J^T J)) dx = -J^T r``, with a floor on the diagonal
    so a parameter the data do not constrain (an ellipse's angle near a circle) cannot blow up.
    Converged when an accepted step, or a rejected one (nothing left to gain within rounding),
    is below ``xtol (|x| + xtol)``. Raises FitError if it does not converge."""
    x = x0.copy()
    first = fun(x)
    if first is None:
        raise FitError("geometric fit: the starting point is invalid")
    r, jac = first
    cost = float(r @ r)
    lam = 1e-3
    for it in range(1, max_iter + 1):
        jtj, g = jac.T @ jac, jac.T @ r
        diag = np.maximum(np.diag(jtj), 1e-12 * max(float(np.max(np.diag(jtj))), 1e-300))
        while True:
            try:
                dx = np.linalg.solve(jtj + lam * np.diag(diag), -g)
            except np.linalg.LinAlgError:
                dx = np.full_like(x, np.nan)
            small = bool(np.all(np.abs(dx) <= xtol * (np.abs(x) + xtol)))
            trial = fun(x + dx) if np.all(np.isfinite(dx)) else None
            if trial is not None and float(trial[0] @ trial[0]) <= cost:
                x, (r, jac) = x + dx, trial
                cost = float(r @ r)
                lam = max(lam / 3.0, 1e-12)
                if small:
                    return x, it
                break
            if small:
                return x, it
            lam *= 4.0
            if lam > 1e20:
                raise FitError(f"geometric fit did not converge: no downhill step after {it} iterations")
    raise FitError(f"geometric fit did not converge in {max_iter} iterations")


def _sigma2(res: F64, n_params: int) -> float:
    dof = len(res) - n_params
    return float(res @ res) / dof if dof > 0 else math.inf


def _covariance(jac: F64, s2: float) -> F64:
    """``s^2 (J^T J)^-1``, solved with the columns scaled to unit norm (the parameters have
    different units). A parameter the data do not constrain at all (the angle of an exact
    circle fitted as an ellipse) gets an infinite variance instead of a singular matrix."""
    p = jac.shape[1]
    if not math.isfinite(s2):
        return np.full((p, p), math.inf)
    norm = np.sqrt(np.sum(jac * jac, axis=0))
    free = norm <= 1e-12 * float(np.max(norm))
    d = np.where(free, 1.0, norm)
    js = jac / d
    cov = np.asarray(s2 * np.linalg.pinv(js.T @ js, rcond=1e-12, hermitian=True) / np.outer(d, d))
    cov[free, :] = cov[:, free] = 0.0
    cov[free, free] = math.inf
    return cov


def _distinct_samples(rng: np.random.Generator, n: int, k: int, iterations: int) -> NDArray[np.intp]:
    """``(iterations, k)`` indices into ``range(n)``, distinct within each row, uniformly drawn."""
    out = np.empty((iterations, k), dtype=np.intp)
    for j in range(k):
        d = rng.integers(0, n - j, size=iterations)
        # shift past the earlier picks in ascending order: maps [0, n-j) onto the unpicked indices
        for prev in np.sort(out[:, :j], axis=1).T:
            d += d >= prev
        out[:, j] = d
    return out


def _consensus(res: F64, threshold: float) -> int:
    """Index of the best hypothesis from ``(H, N)`` residuals: most inliers, then least inlier
    sum of squares. Non-finite residuals (degenerate samples) count as outliers."""
    inl = np.abs(res) < threshold
    count = inl.sum(axis=1)
    sse = np.where(inl, np.nan_to_num(res, nan=0.0, posinf=0.0, neginf=0.0) ** 2, 0.0).sum(axis=1)
    return int(np.lexsort((sse, -count))[0])


def _check_inliers(mask: NDArray[np.bool_], minimum: int, fraction: float, what: str) -> None:
    k, n = int(mask.sum()), len(mask)
    if k < minimum or k < fraction * n:
        raise FitError(
            f"{what} RANSAC: only {k} of {n} points lie within the threshold "
            f"(need at least {minimum} and {fraction:.0%}); raise ransac_threshold or clean the points"
        )


# ---------------------------------------------------------------------------------- circles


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
    if not radius < _MAX_RADIUS:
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
    qq, mean, scale = _normalise(q, "circle")
    centre, radius = _algebraic_circle(qq, "hyper" if method == "geometric" else method)
    params, iterations = np.array([centre[0], centre[1], radius]), 0
    if method == "geometric":
        params, iterations = _levenberg_marquardt(lambda x: _circle_residuals(qq, x), params)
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
) -> CircleFit:
    """Fit a circle to ``(N, 2)`` points, ``N >= 3``.

    ``method``: ``"kasa"`` (biased low on arcs: about ``-29 s^2/R`` on 120 deg), ``"pratt"``,
    ``"taubin"``, ``"hyper"`` (essentially unbiased; same centre as Pratt) or ``"geometric"``:
    Levenberg-Marquardt on ``sum (|p - c| - r)^2`` seeded with Hyper.

    ``ransac_threshold`` (points' units): RANSAC over ``ransac_iterations`` 3-point circles drawn
    with ``np.random.default_rng(seed)``; inliers are ``|residual| < threshold``. The best
    consensus is refitted with ``method``, its inliers re-selected and refitted once more. Fails if
    fewer than 3 or fewer than ``min_inlier_fraction`` of the points are inliers.

    The sigmas always come from the geometric residuals and Jacobian at the returned circle.
    """
    p = _as_points(points, 3, "circle")
    q, mean, scale = _normalise(p, "circle")
    inliers = np.ones(len(q), dtype=bool)
    if ransac_threshold is not None:
        if not ransac_threshold > 0:
            raise FitError(f"circle fit: ransac_threshold must be positive, got {ransac_threshold}")
        thr = ransac_threshold / scale
        rng = np.random.default_rng(seed)
        circles = _circumcircles(q, _distinct_samples(rng, len(q), 3, ransac_iterations))
        res = np.hypot(q[:, 0] - circles[:, :1], q[:, 1] - circles[:, 1:2]) - circles[:, 2:]
        inliers = np.abs(res[_consensus(res, thr)]) < thr
        for _ in range(2):
            _check_inliers(inliers, 3, min_inlier_fraction, "circle")
            params, _ = _fit_circle_once(q[inliers], method)
            inliers = np.abs(_circle_residuals(q, params)[0]) < thr
        _check_inliers(inliers, 3, min_inlier_fraction, "circle")
    params, iterations = _fit_circle_once(q[inliers], method)
    res, _ = _circle_residuals(q, params)
    _, jac = _circle_residuals(q[inliers], params)
    cov = _covariance(jac, _sigma2(res[inliers], 3))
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


# ---------------------------------------------------------------------------------- ellipses


def _direct_ellipse(q: F64) -> F64:
    """Halir & Flusser (1998) direct least squares: the conic ``(A..F)`` minimising
    ``sum (A x^2 + B xy + C y^2 + D x + E y + F)^2`` subject to ``4AC - B^2 = 1``."""
    d1 = np.column_stack([q[:, 0] ** 2, q[:, 0] * q[:, 1], q[:, 1] ** 2])
    d2 = np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))])
    sv = np.linalg.svd(np.hstack([d1, d2]), compute_uv=False)
    if sv[4] <= _RANK_TOL * sv[0]:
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


def _ransac_ellipse(q: F64, thr: float, iterations: int, seed: int) -> NDArray[np.bool_]:
    """Inliers of the best 5-point conic that is an ellipse, by Sampson distance."""
    idx = _distinct_samples(np.random.default_rng(seed), len(q), 5, iterations)
    s = q[idx]
    rows = np.stack([s[..., 0] ** 2, s[..., 0] * s[..., 1], s[..., 1] ** 2, s[..., 0], s[..., 1]], axis=-1)
    rows = np.concatenate([rows, np.ones((*s.shape[:2], 1))], axis=-1)
    conics = np.linalg.svd(rows)[2][:, -1, :]  # (H, 6): null vectors of the 5x6 systems
    a, b, c, d, e, f = (conics[:, i : i + 1] for i in range(6))
    x, y = q[:, 0], q[:, 1]
    val = a * x * x + b * x * y + c * y * y + d * x + e * y + f  # Sampson distances, (H, N)
    grad = np.hypot(2 * a * x + b * y + d, b * x + 2 * c * y + e)
    good = (4 * a * c - b * b > 0) & np.all(grad > 0, axis=1, keepdims=True)
    res = np.where(good, val / np.where(grad > 0, grad, 1.0), np.inf)
    best: NDArray[np.bool_] = np.abs(res[_consensus(res, thr)]) < thr
    return best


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
    if params[2] > _MAX_RADIUS:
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
    qq, mean, scale = _normalise(q, "ellipse")
    conic = _direct_ellipse(qq)
    params = _conic_to_params(conic)
    _check_is_ellipse(qq, conic, params)
    iterations = 0
    try:
        if method == "geometric":
            params, iterations = _levenberg_marquardt(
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
) -> EllipseFit:
    """Fit an ellipse to ``(N, 2)`` points, ``N >= 5``.

    ``"direct"``: Halir-Flusser on normalised points (biased towards small eccentric ellipses on
    short arcs; METHOD.md). ``"geometric"``: Levenberg-Marquardt on the orthogonal distances,
    parametrised by centre, half axes and angle, seeded with the direct fit. RANSAC as in
    :func:`fit_circle`, over 5-point conics, scored by Sampson distance ``Q(p) / |grad Q(p)|``.
    """
    p = _as_points(points, 5, "ellipse")
    q, mean, scale = _normalise(p, "ellipse")
    inliers = np.ones(len(q), dtype=bool)
    if ransac_threshold is not None:
        if not ransac_threshold > 0:
            raise FitError(f"ellipse fit: ransac_threshold must be positive, got {ransac_threshold}")
        thr = ransac_threshold / scale
        inliers = _ransac_ellipse(q, thr, ransac_iterations, seed)
        for _ in range(2):
            _check_inliers(inliers, 5, min_inlier_fraction, "ellipse")
            params, _ = _fit_ellipse_once(q[inliers], method)
            out = _ellipse_residuals(q, params)
            if out is None:
                raise FitError("ellipse fit: RANSAC refit gave a degenerate ellipse")
            inliers = np.abs(out[0]) < thr
        _check_inliers(inliers, 5, min_inlier_fraction, "ellipse")
    params, iterations = _fit_ellipse_once(q[inliers], method)
    out = _ellipse_residuals(q, params)
    if out is None:
        raise FitError("ellipse fit: the fitted ellipse is degenerate")
    res, jac = out[0], out[1][inliers]
    cov = _covariance(jac, _sigma2(res[inliers], 5))
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    cx, cy, a, b, th = params
    if a < b:  # keep a >= b: the same ellipse with the axes' roles and the angle swapped
        a, b, th, sig = b, a, th + math.pi / 2, sig[[0, 1, 3, 2, 4]]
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


# ---------------------------------------------------------------------------------- lines


def _tls_line(p: F64, w: F64) -> tuple[F64, F64, float]:
    """Weighted total least squares: centroid, unit direction (largest principal axis of the
    weighted scatter), and the spread along it (0 if the points coincide)."""
    c = (w[:, None] * p).sum(axis=0) / w.sum()
    d = p - c
    scale = float(np.sqrt((w * np.sum(d * d, axis=1)).sum() / w.sum()))
    if scale <= 1e-12 * float(np.max(np.abs(c))) or scale == 0.0:
        return c, np.array([1.0, 0.0]), 0.0
    dn = d / scale  # unit scale before the SVD, so far-shifted points keep their digits
    _, _, vt = np.linalg.svd(np.sqrt(w)[:, None] * dn, full_matrices=False)
    return c, vt[0], scale


def fit_line(
    points: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    ransac_threshold: float | None = None,
    ransac_iterations: int = 200,
    seed: int = 0,
    min_inlier_fraction: float = 0.2,
) -> LineFit:
    """Fit a line to ``(N, 2)`` points, ``N >= 2``, by (weighted) total least squares.

    ``weights`` (N,) >= 0 are relative inverse variances of the perpendicular errors. With
    along-line coordinates ``t_i`` and distances ``d_i``: ``s^2 = sum w d^2 / (n - 2)``,
    ``var(angle) = s^2 / sum w t^2``, ``var(offset at the centroid) = s^2 / sum w``.
    RANSAC as in :func:`fit_circle`, over 2-point lines.
    """
    p = _as_points(points, 2, "line")
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(p),) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise FitError(f"line fit: weights must be {len(p)} finite values >= 0, got shape {w.shape}")
    if np.count_nonzero(w) < 2:
        raise FitError(f"line fit needs at least 2 points of non-zero weight, got {np.count_nonzero(w)}")
    c, u, scale = _tls_line(p, w)
    if scale == 0.0:
        raise FitError(f"line fit: all {len(p)} points coincide")
    inliers = w > 0
    if ransac_threshold is not None:
        if not ransac_threshold > 0:
            raise FitError(f"line fit: ransac_threshold must be positive, got {ransac_threshold}")
        q = (p - c) / scale
        thr = ransac_threshold / scale
        idx = _distinct_samples(np.random.default_rng(seed), len(p), 2, ransac_iterations)
        a, b = q[idx[:, 0]], q[idx[:, 1]] - q[idx[:, 0]]
        length = np.hypot(b[:, 0], b[:, 1])
        length = np.where(length > 1e-12, length, np.nan)  # coincident pair: no line
        res = ((q[:, 1] - a[:, 1:]) * b[:, :1] - (q[:, 0] - a[:, :1]) * b[:, 1:]) / length[:, None]
        res = np.where(np.isfinite(res) & (w > 0), res, np.inf)
        inliers = np.abs(res[_consensus(res, thr)]) < thr
        for _ in range(2):
            _check_inliers(inliers, 2, min_inlier_fraction, "line")
            ci, ui, si = _tls_line(p[inliers], w[inliers])
            if si == 0.0:
                raise FitError("line RANSAC: the consensus points coincide")
            dist = (p - ci) @ np.array([-ui[1], ui[0]])
            inliers = (np.abs(dist) < ransac_threshold) & (w > 0)
        _check_inliers(inliers, 2, min_inlier_fraction, "line")
        c, u, scale = _tls_line(p[inliers], w[inliers])
        if scale == 0.0:
            raise FitError("line RANSAC: the consensus points coincide")
    normal = np.array([-u[1], u[0]])
    res = (p - c) @ normal
    t = (p[inliers] - c) @ u
    wi, ri = w[inliers], res[inliers]
    dof = int(np.count_nonzero(wi)) - 2
    s2 = float((wi * ri * ri).sum()) / dof if dof > 0 else math.inf
    stt = float((wi * t * t).sum())
    angle_sigma = math.degrees(math.sqrt(s2 / stt)) if math.isfinite(s2) else math.inf
    return LineFit(
        point=(float(c[0]), float(c[1])),
        direction=(float(u[0]), float(u[1])),
        residuals=res,
        inliers=inliers,
        rms=float(np.sqrt((wi * ri * ri).sum() / wi.sum())),
        angle_sigma_deg=angle_sigma,
        offset_sigma=math.sqrt(s2 / float(wi.sum())) if math.isfinite(s2) else math.inf,
    )
