"""Tools the circle, ellipse and line fits share: input checks, normalisation, a
Levenberg-Marquardt solver, linearised covariances and RANSAC sampling (see fit.py)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine import FitError

F64 = NDArray[np.float64]

RANK_TOL = 1e-10
"""Smallest/largest singular value below which a normalised system is singular."""
MAX_RADIUS = 1e8
"""A fitted radius (or half axis) this many times the points' spread means an open curve."""


def as_points(points: ArrayLike, minimum: int, what: str) -> F64:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise FitError(f"{what} fit: expected points of shape (N, 2), got {p.shape}")
    bad = int(np.count_nonzero(~np.isfinite(p).all(axis=1)))
    if bad:
        raise FitError(f"{what} fit: {bad} of {len(p)} points have non-finite coordinates")
    if len(p) < minimum:
        raise FitError(f"{what} fit needs at least {minimum} points, got {len(p)}")
    return p


def normalise(p: F64, what: str) -> tuple[F64, F64, float]:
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
    if sv[1] <= RANK_TOL * sv[0]:
        raise FitError(f"{what} fit: the {len(p)} points are collinear (rank 1 after centring)")
    return q, mean, scale


def levenberg_marquardt(
    fun: Callable[[F64], tuple[F64, F64] | None], x0: F64, *, max_iter: int = 200, xtol: float = 1e-13
) -> tuple[F64, int]:
    """Minimise ``sum(r(x)^2)``; ``fun(x)`` returns ``(r, J)`` or ``None`` for invalid ``x``.

    scipy's trust-region reflective least squares ("trf"): its trust region does the work of the
    Levenberg-Marquardt damping, scaled by the columns of ``J`` as Marquardt's was
    (``x_scale="jac"``). "trf" rather than MINPACK's "lm" because it takes a non-finite residual
    as a failed step and retries a shorter one: an invalid ``x`` (an ellipse with an axis <= 0)
    is handed to it as infinite residuals and never accepted. Only the step test stops it, as
    before: converged when a step, taken or refused (nothing left to gain within rounding), is
    shorter than ``xtol (|x| + xtol)``; the parameters are of unit scale (the points are
    normalised), so this is relative to 1. Returns ``x`` and the number of linearisations (one
    at the start, one per step taken); FitError if ``max_iter`` evaluations of ``r`` do not
    converge (an arc too short for an ellipse drifts towards an open curve)."""
    from scipy.optimize import least_squares

    first = fun(x0)
    if first is None:
        raise FitError("geometric fit: the starting point is invalid")
    m = len(first[0])
    # least_squares asks for r and J separately, J where it has just evaluated r: keep the last
    last: list[tuple[F64, F64, F64]] = [(x0.copy(), *first)]

    def evaluate(x: F64) -> tuple[F64, F64, F64]:
        if not np.array_equal(x, last[0][0]):
            out = fun(x)
            r, jac = (np.full(m, np.inf), np.zeros((m, len(x)))) if out is None else out
            last[0] = (x.copy(), r, jac)
        return last[0]

    sol = least_squares(
        lambda x: evaluate(x)[1],
        x0,
        jac=lambda x: evaluate(x)[2],
        method="trf",
        x_scale="jac",
        ftol=None,
        gtol=None,
        xtol=xtol,
        max_nfev=max_iter,
    )
    if sol.status <= 0:
        raise FitError(f"geometric fit did not converge in {max_iter} evaluations")
    x: F64 = sol.x
    return x, int(sol.njev)


def sigma2(res: F64, n_params: int) -> float:
    dof = len(res) - n_params
    return float(res @ res) / dof if dof > 0 else math.inf


def covariance(jac: F64, s2: float) -> F64:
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


def distinct_samples(rng: np.random.Generator, n: int, k: int, iterations: int) -> NDArray[np.intp]:
    """``(iterations, k)`` indices into ``range(n)``, distinct within each row, uniformly drawn."""
    out = np.empty((iterations, k), dtype=np.intp)
    for j in range(k):
        d = rng.integers(0, n - j, size=iterations)
        # shift past the earlier picks in ascending order: maps [0, n-j) onto the unpicked indices
        for prev in np.sort(out[:, :j], axis=1).T:
            d += d >= prev
        out[:, j] = d
    return out


def consensus(res: F64, threshold: float) -> int:
    """Index of the best hypothesis from ``(H, N)`` residuals: most inliers, then least inlier
    sum of squares. Non-finite residuals (degenerate samples) count as outliers."""
    inl = np.abs(res) < threshold
    count = inl.sum(axis=1)
    sse = np.where(inl, np.nan_to_num(res, nan=0.0, posinf=0.0, neginf=0.0) ** 2, 0.0).sum(axis=1)
    return int(np.lexsort((sse, -count))[0])


def check_inliers(mask: NDArray[np.bool_], minimum: int, fraction: float, what: str) -> None:
    k, n = int(mask.sum()), len(mask)
    if k < minimum or k < fraction * n:
        raise FitError(
            f"{what} RANSAC: only {k} of {n} points lie within the threshold "
            f"(need at least {minimum} and {fraction:.0%}); raise ransac_threshold or clean the points"
        )
