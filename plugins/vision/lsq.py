"""Tools the circle, ellipse and line fits share: input checks, normalisation, a
Levenberg-Marquardt solver, linearised covariances and RANSAC sampling (see fit.py)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine.errors import FitError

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
            # the parameters are of unit scale (the points are normalised): a step below xtol
            # relative to max(|x|, 1) is as good as none; relative to |x| alone, a parameter at
            # zero (an angle, a centre) would never let the iteration stop
            small = bool(np.all(np.abs(dx) <= xtol * (np.abs(x) + 1.0)))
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
