"""One camera's calibration from known manipulator moves (docs/method.md, "Calibration").

Frames and units: manipulator positions ``p`` are um in the manipulator frame M; image positions
``(u, v)`` are px; focus-stage readings ``f`` are um along the camera's own optical axis. The
camera has the rotation ``^M R_c = [n o a]`` (columns in M, ``a = n x o``, det +1) and the pixel
scales ``k_x, k_y`` (um/px).

The model (orthographic; the tube tip at manipulator position ``p_i``)::

    u_i = u0' + n.p_i / k_x            v_i = v0' + o.p_i / k_y          (px)
    f_i = f0  + a.p_i                   (um; optional: the focus reading at best focus on the tip)

``(u0', v0')`` is the image of the manipulator origin and ``f0`` its focus reading.

The solution, in three stages:

1. Linear least squares (LS) for the affine rows ``u = c_u + r_u.(p - pbar)``,
   ``v = c_v + r_v.(p - pbar)`` (and ``f = c_f + r_f.(p - pbar)``), with the positions centred on
   their mean ``pbar`` and scaled by their RMS distance from it, so the 4-column design matrix is
   well conditioned whatever the manipulator's offset and the size of the moves. The centred
   displacements must have rank 3 (three non-coplanar moves), else :class:`FitError`.
2. ``r_u = n / k_x`` and ``r_v = o / k_y`` give ``k_x = 1/|r_u|``, ``k_y = 1/|r_v|`` and the start
   rotation: the nearest proper rotation (SVD polar factor) of ``[n o n x o]``. The raw rows are
   not perpendicular in noisy data; :attr:`CameraCalibration.orthogonality_deg` says by how much.
3. Nonlinear least squares (scipy's trust-region reflective solver, analytic Jacobian, the scales
   bounded > 0) over the constrained model: the rotation ``R = R0 exp([w]_x)`` (``w`` a small
   rotation in the camera's own frame: ``w_1`` about n, ``w_2`` about o, ``w_3`` about a), the two
   scales and the centroid offsets ``c_u, c_v (, c_f)``; 7 parameters (8 with focus). This is the
   true least-squares solution with ``R`` a rotation, not a projection of an unconstrained one.

Weighting (with focus readings): pixels and focus readings have different units and errors
(a located point is good to a fraction of a pixel, a best-focus reading to a fraction of the
depth of field, usually far worse in um). For independent Gaussian errors the maximum-likelihood
fit minimises ``sum (du^2 + dv^2) / sigma_px^2 + sum df^2 / sigma_f^2``. Each sigma is the one
given (``point_sigma_px``, ``focus_sigma_um``) or is estimated from the residuals by variance
component estimation: ``sigma_c^2 = RSS_c / r_c`` with ``r_c = sum (1 - h_ii)`` over channel c,
``h_ii`` the diagonal of the weighted fit's hat matrix (the redundancy numbers), iterated to a
fixed point. A noisy focus channel therefore gets a small weight and cannot spoil the axes the
pixels fix well; a precise one sharpens the optical axis ``a`` (the tilts ``w_1, w_2``). A
naive nearest rotation of ``[n o r_f]`` would weight a 1 um focus error like a 1 um lateral one.

Uncertainty: the parameter covariance is ``C = (J^T W J)^-1`` at the solution (``J`` the
Jacobian of the predictions, ``W = diag(1/sigma^2)``); without focus and without
``point_sigma_px`` this is ``s^2 (J^T J)^-1`` with ``s^2 = RSS / (2N - 7)``. From it:

- ``rotation_sigma_deg``: the 1-sigma of ``w_1, w_2, w_3`` (small rotations about n, o, a);
- ``axis_sigma_deg``: for each axis the RMS angle by which it is wrong,
  ``sigma_n = sqrt(C_w2 + C_w3)``, ``sigma_o = sqrt(C_w1 + C_w3)``, ``sigma_a = sqrt(C_w1 + C_w2)``
  (the square root of the trace of the axis's 2x2 covariance, like ``PoseMeasurement.uncertainty_deg``);
- ``scale_sigma_pct``: ``100 sigma(k) / k``.

:func:`solve_two_moves` is the paper's two-move method, ``[k_x n, k_y o] = [m1 m2] [d1 d2]^-1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine import FitError, MeasurementError
from microalign.plugins.geometry.camera import CameraModel, nearest_rotation

__all__ = [
    "MIN_POINTS",
    "CameraCalibration",
    "TwoMoveCalibration",
    "solve_camera",
    "solve_two_moves",
]

MIN_POINTS = 4
"""Fewest positions :func:`solve_camera` accepts: four give the three displacements that span 3-D."""

_RANK_TOL = 1e-9
"""Singular values of the centred, scaled displacements below this fraction of the largest
count as zero: the moves do not span that direction."""
_MAX_EVALUATIONS = 60
"""Budget of residual evaluations for one constrained fit (it takes about five from the linear start)."""
_MAX_WEIGHT_ITER = 30
_MAX_FOCUS_WEIGHT = 1e6
"""Cap on ``sigma_px / sigma_f`` (px per um) when a channel's residuals are (nearly) zero."""

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """One camera's calibration solved from known moves (see the module docstring for the model).

    - ``camera``: rotation ``[n o a]`` (a proper rotation, the constrained LS solution) and
      ``(k_x, k_y)`` um/px; ``principal_point_px`` is None (the model never needs it);
    - ``offset_px``: ``(u0', v0')`` px, the image of the manipulator origin;
    - ``residuals_px``: (N, 2) observed minus predicted ``(u, v)``, px;
    - ``rms_px``: ``sqrt(mean(residuals_px^2))`` over all 2N coordinates, px per coordinate;
    - ``axis_sigma_deg``: RMS angular error of ``n, o, a`` (deg, 1 sigma);
    - ``rotation_sigma_deg``: 1-sigma of the small rotations about ``n, o, a`` (deg): what
      :func:`~microalign.plugins.geometry.budget.error_budget` takes as ``axis_sigma_deg``;
    - ``scale_sigma_pct``: 1-sigma of ``k_x, k_y`` in percent;
    - ``points``: N;
    - ``orthogonality_deg``: largest departure from perpendicular (deg) of two raw LS rows
      (``r_u, r_v`` and, with focus, ``r_f``) before the projection onto a rotation;
    - ``sigma_px``: the point sigma used (given, or estimated from the residuals), px;
    - ``focus_offset_um``: ``f0`` (um), None without focus readings;
    - ``focus_residuals_um``: (N,) observed minus predicted focus readings, None without them;
    - ``focus_sigma_um``: the focus sigma used (given or estimated), None without focus;
    - ``covariance``: (P, P) parameter covariance, P = 7 or 8, in the order
      ``w_1, w_2, w_3`` (rad), ``k_x, k_y`` (um/px), ``c_u, c_v`` (px) (, ``c_f`` um);
    - ``note``: how it was solved, in words.
    """

    camera: CameraModel
    offset_px: tuple[float, float]
    residuals_px: Array
    rms_px: float
    axis_sigma_deg: tuple[float, float, float]
    rotation_sigma_deg: tuple[float, float, float]
    scale_sigma_pct: tuple[float, float]
    points: int
    orthogonality_deg: float
    sigma_px: float
    focus_offset_um: float | None
    focus_residuals_um: Array | None
    focus_sigma_um: float | None
    covariance: Array
    note: str


@dataclass(frozen=True, eq=False)
class TwoMoveCalibration:
    """The paper's two-move calibration: ``camera`` (rotation ``[n o n x o]`` projected onto the
    nearest rotation, scales ``|k_x n|, |k_y o|``), ``orthogonality_deg`` (how far the solved
    ``n`` and ``o`` were from perpendicular before the projection, deg) and a ``note``."""

    camera: CameraModel
    orthogonality_deg: float
    note: str


def _rodrigues(w: Array) -> Array:
    """``exp([w]_x)``, (3, 3), for a rotation vector ``w`` (3,) in rad."""
    theta = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:
        series: Array = np.eye(3) + k + 0.5 * (k @ k)
        return series
    out: Array = np.eye(3) + (math.sin(theta) / theta) * k + ((1.0 - math.cos(theta)) / theta**2) * (k @ k)
    return out


def _angle_deg(a: Array, b: Array) -> float:
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def _perpendicular_defect_deg(rows: list[Array]) -> float:
    """Largest ``|90 deg - angle|`` between two of ``rows`` (each (3,), non-zero)."""
    unit = [r / np.linalg.norm(r) for r in rows]
    worst = 0.0
    for i in range(len(unit)):
        for j in range(i + 1, len(unit)):
            worst = max(worst, math.degrees(math.asin(min(1.0, abs(float(unit[i] @ unit[j]))))))
    return worst


def _inputs(
    name: str, positions_um: ArrayLike, image_px: ArrayLike, focus_um: ArrayLike | None
) -> tuple[Array, Array, Array | None]:
    p = np.array(positions_um, dtype=np.float64)
    uv = np.array(image_px, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"camera {name!r}: positions_um must be (N, 3) manipulator positions, got {p.shape}")
    if uv.shape != (p.shape[0], 2):
        raise ValueError(
            f"camera {name!r}: image_px must be (N, 2) = ({p.shape[0]}, 2) image positions, got {uv.shape}"
        )
    f = None
    if focus_um is not None:
        f = np.array(focus_um, dtype=np.float64)
        if f.shape != (p.shape[0],):
            raise ValueError(
                f"camera {name!r}: focus_um must be (N,) = ({p.shape[0]},) focus readings, got {f.shape}"
            )
    for what, arr in (("positions_um", p), ("image_px", uv), ("focus_um", f)):
        if arr is not None and not np.all(np.isfinite(arr)):
            raise MeasurementError(f"camera {name!r}: {what} holds a non-finite value")
    if p.shape[0] < MIN_POINTS:
        raise FitError(
            f"camera {name!r}: {p.shape[0]} positions given, a calibration needs at least {MIN_POINTS} "
            "(three non-coplanar displacements from a first position)"
        )
    return p, uv, f


def _check_rank(name: str, centred: Array) -> float:
    """The RMS distance of the centred positions (um); FitError unless they span 3-D."""
    scale = math.sqrt(float(np.mean(np.sum(centred**2, axis=1))))
    sv = np.linalg.svd(centred / scale, compute_uv=False) if scale > 0 else np.zeros(3)
    rank = int(np.sum(sv > _RANK_TOL * sv[0])) if sv[0] > 0 else 0
    if rank < 3:
        shape = {0: "all positions coincide", 1: "the moves are collinear", 2: "the moves are coplanar"}[rank]
        raise FitError(
            f"camera {name!r}: the manipulator displacements have rank {rank} (singular values "
            f"{', '.join(f'{s:.3g}' for s in sv)} relative): {shape}: give at least three non-coplanar "
            "displacements"
        )
    return scale


@dataclass(frozen=True)
class _State:
    rot: Array  # (3, 3)
    k: Array  # (2,) um/px
    c: Array  # (2,) or (3,) centroid offsets: px, px (, um)


def _predict(state: _State, q_src: Array, focus: bool) -> tuple[Array, Array]:
    """Predictions (M,) stacked ``[u (N), v (N), (f (N))]`` and their Jacobian (M, P) with respect
    to ``[w (3), k (2), c (2|3)]``, for centred positions ``q_src`` (N, 3) in M."""
    q = q_src @ state.rot  # (N, 3): camera-frame coordinates R^T (p - pbar)
    n_pts = q.shape[0]
    kx, ky = float(state.k[0]), float(state.k[1])
    zero = np.zeros(n_pts)
    # d(e_j . R^T p)/dw = e_j x q for R = R0 exp([w]_x)
    e1xq = np.column_stack([zero, -q[:, 2], q[:, 1]])
    e2xq = np.column_stack([q[:, 2], zero, -q[:, 0]])
    e3xq = np.column_stack([-q[:, 1], q[:, 0], zero])
    n_par = 8 if focus else 7
    ju = np.zeros((n_pts, n_par))
    ju[:, 0:3] = e1xq / kx
    ju[:, 3] = -q[:, 0] / kx**2
    ju[:, 5] = 1.0
    jv = np.zeros((n_pts, n_par))
    jv[:, 0:3] = e2xq / ky
    jv[:, 4] = -q[:, 1] / ky**2
    jv[:, 6] = 1.0
    preds = [state.c[0] + q[:, 0] / kx, state.c[1] + q[:, 1] / ky]
    jacs = [ju, jv]
    if focus:
        jf = np.zeros((n_pts, n_par))
        jf[:, 0:3] = e3xq
        jf[:, 7] = 1.0
        preds.append(state.c[2] + q[:, 2])
        jacs.append(jf)
    return np.concatenate(preds), np.vstack(jacs)


def _right_jacobian(w: Array) -> Array:
    """``J_r(w)`` with ``exp([w + dw]_x) = exp([w]_x) exp([J_r(w) dw]_x)`` to first order: maps a
    change of the solver's rotation vector onto the small rotation in the camera's frame that
    :func:`_predict` differentiates by."""
    theta = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:
        series: Array = np.eye(3) - 0.5 * k + (k @ k) / 6.0
        return series
    out: Array = (
        np.eye(3)
        - ((1.0 - math.cos(theta)) / theta**2) * k
        + ((theta - math.sin(theta)) / theta**3) * (k @ k)
    )
    return out


def _constrained_fit(
    name: str, state: _State, centred: Array, obs: Array, weights: Array, focus: bool
) -> tuple[_State, Array, Array]:
    """Minimise ``sum (weights (obs - pred))^2`` from ``state`` over ``x = [w, k, c]`` with
    ``R = state.rot exp([w]_x)``; returns the state, the weighted Jacobian and the unweighted
    residuals at the solution.

    scipy's trust-region reflective solver, scaled by the Jacobian's columns (radians, um/px and
    px side by side), the scales bounded > 0 as the old step halving kept them. Only the step test
    stops it: a step, taken or refused, below ``1e-15 |x|`` (``|x|`` is mostly the offsets, px).
    That is the rounding floor: near the minimum the steps shrink to rounding and refused ones
    shrink the trust region until they pass it, so the fit goes to rounding as before. The
    Jacobian returned is :func:`_predict`'s at the solution, in the small rotation about the
    solved axes, so the covariance keeps its meaning."""
    from scipy.optimize import least_squares

    n_par = len(state.c) + 5

    def at(x: Array) -> _State:
        return _State(rot=state.rot @ _rodrigues(x[0:3]), k=x[3:5], c=x[5:])

    def residuals(x: Array) -> Array:
        out: Array = weights * (obs - _predict(at(x), centred, focus)[0])
        return out

    def jacobian(x: Array) -> Array:
        jac = _predict(at(x), centred, focus)[1]
        jac[:, 0:3] = jac[:, 0:3] @ _right_jacobian(x[0:3])
        out: Array = -weights[:, None] * jac
        return out

    lower = np.full(n_par, -np.inf)
    lower[3:5] = 0.0  # the scales k_x, k_y (um/px) are positive
    x0 = np.concatenate([np.zeros(3), state.k, state.c])
    sol = least_squares(
        residuals,
        x0,
        jac=jacobian,
        bounds=(lower, np.inf),
        method="trf",
        x_scale="jac",
        xtol=1e-15,
        ftol=None,
        gtol=None,
        max_nfev=_MAX_EVALUATIONS,
    )
    if sol.status <= 0:
        raise FitError(
            f"camera {name!r}: the constrained fit did not converge in {_MAX_EVALUATIONS} evaluations; "
            "the moves or image positions are inconsistent with one orthographic camera"
        )
    solved = at(sol.x)
    pred, jac = _predict(solved, centred, focus)
    return solved, jac * weights[:, None], obs - pred


def _hat_diagonal(jw: Array) -> Array:
    """Diagonal of ``J (J^T J)^-1 J^T`` (M,) for a full-column-rank ``jw`` (M, P)."""
    col = np.linalg.norm(jw, axis=0)
    u, _, _ = np.linalg.svd(jw / col, full_matrices=False)
    out: Array = np.sum(u**2, axis=1)
    return out


def solve_camera(
    name: str,
    positions_um: ArrayLike,
    image_px: ArrayLike,
    *,
    focus_um: ArrayLike | None = None,
    point_sigma_px: float | None = None,
    focus_sigma_um: float | None = None,
) -> CameraCalibration:
    """Camera ``name``'s rotation, scales and offsets from N >= 4 known tip positions.

    ``positions_um`` (N, 3): the manipulator readings (um, M) of the tube tip; ``image_px``
    (N, 2): its image positions ``(u, v)`` px; ``focus_um`` (N,), optional: the focus-stage
    reading (um) at best focus on the tip, modelled as ``f = f0 + a.p``. ``point_sigma_px`` /
    ``focus_sigma_um``: the 1-sigma error of one image coordinate / one focus reading, if known;
    otherwise estimated from the residuals. Model, weighting and uncertainties: see the module
    docstring.

    Raises FitError for fewer than 4 positions (with the count), displacements of rank < 3
    (with the rank: the moves are coplanar), an image that does not move along u or v or whose
    axes come out parallel, focus readings running against ``a = n x o``, or no convergence.
    ValueError for wrong shapes or a negative sigma; MeasurementError for non-finite data.
    """
    for what, sig in (("point_sigma_px", point_sigma_px), ("focus_sigma_um", focus_sigma_um)):
        if sig is not None and not (math.isfinite(sig) and sig > 0):
            raise ValueError(f"camera {name!r}: {what} must be a finite number > 0, got {sig!r}")
    p, uv, f = _inputs(name, positions_um, image_px, focus_um)
    focus = f is not None
    n_pts = p.shape[0]
    centre = p.mean(axis=0)
    centred = p - centre
    spread = _check_rank(name, centred)

    # 1. linear LS for the affine rows, in centred and scaled coordinates
    obs_cols = [uv[:, 0], uv[:, 1]] + ([f] if f is not None else [])
    y = np.column_stack(obs_cols)
    design = np.column_stack([centred / spread, np.ones(n_pts)])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    rows = [coef[0:3, j] / spread for j in range(y.shape[1])]
    lin_res = y - design @ coef
    for axis, row, col in zip("uv", rows[:2], y.T, strict=False):
        # the image motion the row predicts over the moves, against the rounding of the data
        if not float(np.linalg.norm(row)) * spread > 1e-9 * max(1.0, float(np.max(np.abs(col)))):
            raise FitError(
                f"camera {name!r}: the image does not move along {axis} when the manipulator does: "
                "no scale can be solved (is the tip in view, the right camera named?)"
            )
    orthogonality = _perpendicular_defect_deg(rows)

    # 2. scales and the start rotation from the raw rows
    k0 = np.array([1.0 / np.linalg.norm(rows[0]), 1.0 / np.linalg.norm(rows[1])])
    n0, o0 = rows[0] * k0[0], rows[1] * k0[1]
    normal = np.cross(n0, o0)
    if not np.linalg.norm(normal) > 1e-6:
        raise FitError(
            f"camera {name!r}: the solved image axes n and o are parallel: the image positions do not "
            "follow the moves as one camera"
        )
    a0 = normal / np.linalg.norm(normal)
    focus_note = ""
    if f is not None:
        if not float(rows[2] @ a0) > 0:
            raise FitError(
                f"camera {name!r}: the focus readings decrease along the optical axis a = n x o (the "
                f"focus row is {_angle_deg(rows[2], -a0):.1f} deg from -a): the model is f = f0 + a.p; "
                "negate the focus readings"
            )
        focus_note = f"; focus row |r_f| = {float(np.linalg.norm(rows[2])):.4f} (1 expected)"
    rot0, _ = nearest_rotation(np.column_stack([n0, o0, a0]))
    state = _State(rot=rot0, k=k0, c=np.array(coef[3, :], dtype=np.float64))

    # 3. constrained least squares, with the focus rows weighted by ratio = sigma_px / sigma_f
    obs = np.concatenate(obs_cols)
    px_rows = np.arange(len(obs)) < 2 * n_pts
    est_px = est_f = 0.0
    if focus and n_pts > 4:  # the linear fit's residuals give the first weights
        est_px = math.sqrt(float(np.sum(lin_res[:, :2] ** 2)) / (2 * (n_pts - 4)))
        est_f = math.sqrt(float(np.sum(lin_res[:, 2] ** 2)) / (n_pts - 4))
    ratio = _ratio(point_sigma_px or est_px, focus_sigma_um or est_f, float(np.mean(k0))) if focus else 0.0
    weights = np.where(px_rows, 1.0, ratio)
    state, jw, res = _constrained_fit(name, state, centred, obs, weights, focus)
    if focus:
        # variance components: refit with the sigmas the residuals give, to a fixed point
        for _ in range(_MAX_WEIGHT_ITER if point_sigma_px is None or focus_sigma_um is None else 0):
            h = _hat_diagonal(jw)
            est_px = _component_sigma(res[px_rows], h[px_rows])
            est_f = _component_sigma(res[~px_rows], h[~px_rows])
            new = _ratio(point_sigma_px or est_px, focus_sigma_um or est_f, float(np.mean(state.k)))
            if abs(math.log(new / ratio)) < 1e-8:
                break
            ratio = new
            weights = np.where(px_rows, 1.0, ratio)
            state, jw, res = _constrained_fit(name, state, centred, obs, weights, focus)

    # the covariance of the weighted problem: sigma_px^2 (J_w^T J_w)^-1
    col = np.linalg.norm(jw, axis=0)
    sv = np.linalg.svd(jw / col, compute_uv=False)
    if not sv[-1] > 1e-12 * sv[0]:
        raise FitError(
            f"camera {name!r}: the calibration parameters are not determined by the data (condition "
            f"number {sv[0] / max(sv[-1], 1e-300):.3g})"
        )
    dof = len(obs) - jw.shape[1]
    if point_sigma_px is not None:
        sig_px, how_px = point_sigma_px, "given"
    else:
        how_px = "estimated from the residuals"
        # without focus the redundancy of the pixel channel is simply 2N - 7
        sig_px = math.sqrt(float(np.sum(res**2)) / dof) if not focus else est_px
    scaled_inv = np.linalg.inv((jw / col).T @ (jw / col))
    cov: Array = sig_px**2 * scaled_inv / np.outer(col, col)
    sig_f: float | None = None
    if focus:
        # the sigma the final weights stand for (equal to est_f unless the ratio was clamped)
        sig_f = focus_sigma_um if focus_sigma_um is not None else sig_px / ratio

    rot, _ = nearest_rotation(state.rot)  # removes rounding drift of the repeated updates
    kx, ky = float(state.k[0]), float(state.k[1])
    var_w = np.clip(np.diag(cov)[0:3], 0.0, None)
    rot_sigma = tuple(math.degrees(math.sqrt(x)) for x in var_w)
    axis_sigma = (
        math.degrees(math.sqrt(var_w[1] + var_w[2])),
        math.degrees(math.sqrt(var_w[0] + var_w[2])),
        math.degrees(math.sqrt(var_w[0] + var_w[1])),
    )
    scale_sigma = (
        100.0 * math.sqrt(max(float(cov[3, 3]), 0.0)) / kx,
        100.0 * math.sqrt(max(float(cov[4, 4]), 0.0)) / ky,
    )
    offset = (
        float(state.c[0] - rot[:, 0] @ centre / kx),
        float(state.c[1] - rot[:, 1] @ centre / ky),
    )
    residuals = np.column_stack([res[:n_pts], res[n_pts : 2 * n_pts]])
    focus_res = res[2 * n_pts :].copy() if focus else None
    focus_offset = float(state.c[2] - rot[:, 2] @ centre) if focus else None
    for arr in (residuals, cov, focus_res):
        if arr is not None:
            arr.setflags(write=False)
    rms = math.sqrt(float(np.mean(residuals**2)))
    note = (
        f"{n_pts} positions, {len(obs)} observations, {jw.shape[1]} parameters ({dof} degrees of freedom); "
        f"constrained least squares from the nearest rotation of the least-squares rows, which were "
        f"{orthogonality:.3f} deg from perpendicular; point sigma {sig_px:.3g} px ({how_px})"
    )
    if focus:
        how_f = "given" if focus_sigma_um is not None else "estimated from the residuals"
        note += f"; focus sigma {sig_f:.3g} um ({how_f}){focus_note}"
    return CameraCalibration(
        camera=CameraModel(name, rot, (kx, ky)),
        offset_px=offset,
        residuals_px=residuals,
        rms_px=rms,
        axis_sigma_deg=axis_sigma,
        rotation_sigma_deg=(rot_sigma[0], rot_sigma[1], rot_sigma[2]),
        scale_sigma_pct=scale_sigma,
        points=n_pts,
        orthogonality_deg=orthogonality,
        sigma_px=sig_px,
        focus_offset_um=focus_offset,
        focus_residuals_um=focus_res,
        focus_sigma_um=sig_f,
        covariance=cov,
        note=note,
    )


def _component_sigma(res: Array, hat: Array) -> float:
    """``sqrt(RSS / redundancy)`` of one channel; 0 when it has (almost) no redundancy."""
    redundancy = float(np.sum(1.0 - hat))
    if redundancy < 0.5:
        return 0.0
    return math.sqrt(float(np.sum(res**2)) / redundancy)


def _ratio(sigma_px: float, sigma_f: float, k_mean: float) -> float:
    """The focus rows' weight relative to the pixel rows, ``sigma_px / sigma_f`` (px/um).

    When neither sigma is known (exact data, or no redundancy) a focus reading counts as good as
    one pixel's width (``sigma_f = k sigma_px``). The ratio is clamped to
    ``[1/_MAX_FOCUS_WEIGHT, _MAX_FOCUS_WEIGHT]`` so that an exact channel cannot make the
    weighted problem singular."""
    if sigma_px == 0 and sigma_f == 0:
        return 1.0 / k_mean
    if sigma_f == 0:
        return _MAX_FOCUS_WEIGHT
    return min(max(sigma_px / sigma_f, 1.0 / _MAX_FOCUS_WEIGHT), _MAX_FOCUS_WEIGHT)


def solve_two_moves(
    m1: ArrayLike, m2: ArrayLike, d1: ArrayLike, d2: ArrayLike, *, name: str = "camera"
) -> TwoMoveCalibration:
    """The paper's calibration (via its Ref. 16): two known manipulator steps ``m1, m2`` (3,) um
    in M, made in the focal plane, and the tip's image displacements ``d1, d2`` (2,) px.

    Orthographic imaging of an in-plane step gives ``m = k_x du n + k_y dv o`` (Eq. 1), so
    ``[m1 m2] = [k_x n, k_y o] [d1 d2]`` and ``[k_x n, k_y o] = [m1 m2] [d1 d2]^-1`` (3x2);
    ``k_x, k_y`` are its column norms, ``a = n x o``, and ``[n o a]`` is replaced by its nearest
    rotation. The steps and displacements are scaled to unit size before the solve.

    Nothing here can tell whether the steps really were in the focal plane: a component along
    ``a`` tilts ``n, o`` towards ``a`` and stretches the scales without a trace in the data (the
    departure of ``n, o`` from perpendicular is at most a hint). :func:`solve_camera` with three
    non-coplanar moves has no such blind spot. FitError when the two steps or the two image
    displacements are parallel (or zero).
    """
    ms = [np.array(m, dtype=np.float64) for m in (m1, m2)]
    ds = [np.array(d, dtype=np.float64) for d in (d1, d2)]
    if any(m.shape != (3,) for m in ms) or any(d.shape != (2,) for d in ds):
        raise ValueError(f"camera {name!r}: steps m1, m2 must be (3,) um and displacements d1, d2 (2,) px")
    if not all(np.all(np.isfinite(x)) for x in (*ms, *ds)):
        raise MeasurementError(f"camera {name!r}: a step or an image displacement is not finite")
    mm = np.column_stack(ms)
    dd = np.column_stack(ds)
    m_scale = float(np.max(np.abs(mm)))
    d_scale = float(np.max(np.abs(dd)))
    for what, arr, sc in (("steps m1, m2", mm, m_scale), ("image displacements d1, d2", dd, d_scale)):
        unit = arr / sc if sc > 0 else arr
        norms = np.linalg.norm(unit, axis=0)
        if not (
            np.all(norms > 0) and np.linalg.svd(unit, compute_uv=False)[-1] > 1e-9 * float(np.max(norms))
        ):
            raise FitError(
                f"camera {name!r}: the {what} are parallel or zero: two independent moves are needed"
            )
    # [k_x n, k_y o] = (mm / m_scale) (dd / d_scale)^-1 * (m_scale / d_scale)
    b: Array = np.asarray(np.linalg.solve((dd / d_scale).T, (mm / m_scale).T).T * (m_scale / d_scale))
    kx, ky = float(np.linalg.norm(b[:, 0])), float(np.linalg.norm(b[:, 1]))
    n, o = b[:, 0] / kx, b[:, 1] / ky
    normal = np.cross(n, o)
    a = normal / np.linalg.norm(normal)
    orth = _perpendicular_defect_deg([n, o])
    rot, turned = nearest_rotation(np.column_stack([n, o, a]))
    note = (
        f"two moves: n and o were {orth:.3f} deg from perpendicular; the nearest rotation turns an "
        f"axis by up to {turned:.3f} deg; valid only if both steps were in the focal plane"
    )
    return TwoMoveCalibration(camera=CameraModel(name, rot, (kx, ky)), orthogonality_deg=orth, note=note)
