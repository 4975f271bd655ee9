"""Line fits: weighted total least squares, with RANSAC (see fit.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine import FitError
from microalign.plugins.vision.lsq import as_points, check_inliers, consensus, distinct_samples

F64 = NDArray[np.float64]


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
    p = as_points(points, 2, "line")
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
        idx = distinct_samples(np.random.default_rng(seed), len(p), 2, ransac_iterations)
        a, b = q[idx[:, 0]], q[idx[:, 1]] - q[idx[:, 0]]
        length = np.hypot(b[:, 0], b[:, 1])
        length = np.where(length > 1e-12, length, np.nan)  # coincident pair: no line
        res = ((q[:, 1] - a[:, 1:]) * b[:, :1] - (q[:, 0] - a[:, :1]) * b[:, 1:]) / length[:, None]
        res = np.where(np.isfinite(res) & (w > 0), res, np.inf)
        inliers = np.abs(res[consensus(res, thr)]) < thr
        for _ in range(2):
            check_inliers(inliers, 2, min_inlier_fraction, "line")
            ci, ui, si = _tls_line(p[inliers], w[inliers])
            if si == 0.0:
                raise FitError("line RANSAC: the consensus points coincide")
            dist = (p - ci) @ np.array([-ui[1], ui[0]])
            inliers = (np.abs(dist) < ransac_threshold) & (w > 0)
        check_inliers(inliers, 2, min_inlier_fraction, "line")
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
