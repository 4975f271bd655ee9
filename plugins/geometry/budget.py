"""The error budget of a two-camera pose measurement (docs/method.md, "The paper's figures,
corrected and recomputed" and "Sensitivities").

Inputs are those of Eqs. 1-5: two calibrated cameras (L, R) and the measured image vectors
``d_c = (du, dv)`` px (from the start point's image to the end point's, as
:func:`~microalign.plugins.geometry.pose.measure_pose` takes them). Every figure is the angle,
in degrees, between the nominal direction ``v0`` (Eqs. 1-5 with the nominal cameras and image
vectors) and a perturbed measurement ``v``:

- ``worst_case_deg``: ``+-e_px`` on each of the four components ``(du_L, dv_L, du_R, dv_R)``,
  the largest over the 16 sign combinations (the paper's error analysis, generalised);
- Monte-Carlo over ``samples`` draws of ``numpy.random.default_rng(seed)``, each with
    * point noise: each image vector is the difference of two located points, each with a
      Gaussian error of ``sigma_px`` per coordinate, so ``sqrt(2) sigma_px`` on each component
      (as :func:`~microalign.plugins.geometry.pose.monte_carlo_error_deg`);
    * rotation error: camera c measures with ``R_c exp([w]_x)`` instead of ``R_c``, where
      ``w = (w_n, w_o, w_a)`` are small rotations (rad) about the camera's own axes n, o, a,
      independent and Gaussian with the 1-sigma ``axis_sigma_deg`` (a float for all three, or
      per camera a float or ``(about n, about o, about a)``). With one sigma ``s`` for all three
      the rotation angle ``|w|`` has RMS ``sqrt(3) s`` and each axis of the camera turns by an
      RMS ``sqrt(2) s``. :attr:`CameraCalibration.rotation_sigma_deg
      <microalign.plugins.geometry.calibrate.CameraCalibration.rotation_sigma_deg>` is exactly
      this per-camera triple (its correlations are dropped);
    * scale error: ``k -> k (1 + s z / 100)``, ``z`` standard normal, independently per axis and
      camera, with ``s = scale_sigma_pct`` (a float for all, or per camera a float or
      ``(s_kx, s_ky)``);
  ``monte_carlo_*`` use all three, ``points_only_mean_deg`` the point noise alone (calibration
  exact) and ``calibration_only_mean_deg`` the calibration errors alone (points exact). The
  three runs share their random draws, so they differ only by what is switched on.

Each perturbed direction is oriented like :func:`measure_pose`'s (its image in the perturbed
camera L points along ``d_L``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine import MeasurementError
from microalign.plugins.geometry.camera import CameraModel, angle_between_deg
from microalign.plugins.geometry.pose import measure_pose, worst_case_error_deg

__all__ = ["AxisSigma", "ErrorBudget", "ScaleSigma", "error_budget", "shifted_error_deg"]

Array = NDArray[np.float64]

CameraAxisSigma = float | tuple[float, float, float]
AxisSigma = float | tuple[CameraAxisSigma, CameraAxisSigma]
"""Rotation error, deg (1 sigma per small rotation about n, o, a): one value for everything, or
per camera (L, R) a float or a ``(about n, about o, about a)`` triple."""

CameraScaleSigma = float | tuple[float, float]
ScaleSigma = float | tuple[CameraScaleSigma, CameraScaleSigma]
"""Scale error, percent (1 sigma): one value for everything, or per camera (L, R) a float or
``(sigma k_x, sigma k_y)``."""


@dataclass(frozen=True)
class ErrorBudget:
    """What limits a pose measurement, in degrees of pose error (see the module docstring).

    - ``worst_case_deg``: largest error over the 16 sign combinations of ``+-e_px`` on the four
      image-vector components; ``e_px`` the shift used;
    - ``monte_carlo_mean_deg``, ``monte_carlo_p95_deg``, ``monte_carlo_max_deg``: mean, 95th
      percentile and largest error with point noise and calibration errors together;
    - ``points_only_mean_deg``: mean error from the point noise alone;
    - ``calibration_only_mean_deg``: mean error from the rotation and scale errors alone;
    - ``samples``: Monte-Carlo draws per run.
    """

    worst_case_deg: float
    e_px: float
    monte_carlo_mean_deg: float
    monte_carlo_p95_deg: float
    monte_carlo_max_deg: float
    points_only_mean_deg: float
    calibration_only_mean_deg: float
    samples: int


def _per_camera(value: object, width: int, what: str, names: tuple[str, str]) -> Array:
    """A (2, width) array of non-negative sigmas from a float or a per-camera pair."""
    if isinstance(value, (int, float)):
        rows: list[object] = [value, value]
    elif isinstance(value, (tuple, list)) and len(value) == 2:
        rows = list(value)
    else:
        raise ValueError(
            f"{what}: give one number, or one per camera (L, R), each a number or {width} numbers; "
            f"got {value!r}"
        )
    out = np.zeros((2, width))
    for i, (name, row) in enumerate(zip(names, rows, strict=True)):
        if isinstance(row, (int, float)):
            out[i] = float(row)
        elif isinstance(row, (tuple, list)) and len(row) == width:
            out[i] = [float(x) for x in row]
        else:
            raise ValueError(f"{what}: camera {name!r}: expected a number or {width} numbers, got {row!r}")
        if not np.all(np.isfinite(out[i]) & (out[i] >= 0)):
            raise ValueError(f"{what}: camera {name!r}: sigmas must be finite and >= 0, got {row!r}")
    return out


def _rodrigues_batch(w: Array) -> Array:
    """``exp([w]_x)`` for rotation vectors ``w`` (S, 3) rad: (S, 3, 3)."""
    theta = np.linalg.norm(w, axis=1)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    s1 = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    s2 = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    k = np.zeros((w.shape[0], 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    out: Array = np.eye(3) + s1[:, None, None] * k + s2[:, None, None] * (k @ k)
    return out


def _directions(rot: Array, scale: Array, d: Array) -> Array:
    """Eqs. 1-5 for S samples at once: ``rot`` (S, 2, 3, 3) camera rotations (L, R), ``scale``
    (S, 2, 2) um/px, ``d`` (S, 2, 2) image vectors px; unit directions (S, 3), oriented by camera
    L's image vector."""
    n, o, a = rot[..., :, 0], rot[..., :, 1], rot[..., :, 2]  # (S, 2, 3)
    w = (scale[..., 0:1] * d[..., 0:1]) * n + (scale[..., 1:2] * d[..., 1:2]) * o
    normals = np.cross(w, a)
    u = np.cross(normals[:, 0], normals[:, 1])
    norm = np.linalg.norm(u, axis=1, keepdims=True)
    if not np.all(norm > 0):
        raise MeasurementError("error_budget: a perturbed measurement has coinciding planes")
    v = u / norm
    img_l = np.stack(
        [np.sum(v * n[:, 0], axis=1) / scale[:, 0, 0], np.sum(v * o[:, 0], axis=1) / scale[:, 0, 1]], axis=1
    )
    sign = np.where(np.sum(img_l * d[:, 0], axis=1) < 0, -1.0, 1.0)
    out: Array = v * sign[:, None]
    return out


def _angles_deg(v: Array, nominal: Array) -> Array:
    out: Array = np.degrees(np.arctan2(np.linalg.norm(np.cross(v, nominal), axis=1), v @ nominal))
    return out


def shifted_error_deg(
    cameras: tuple[CameraModel, CameraModel],
    image_vectors_px: tuple[ArrayLike, ArrayLike],
    shift_px: tuple[float, float, float, float] = (4.0, 4.0, 4.0, 4.0),
) -> float:
    """The angle (deg) between the direction measured from ``image_vectors_px`` and from the
    same with ``shift_px = (du_L, dv_L, du_R, dv_R)`` px added (the paper's "+4 px on all four"
    example: 0.4349 deg for the paper's tube). Both measurements pass :func:`measure_pose`'s
    checks."""
    shift = np.asarray(shift_px, dtype=np.float64)
    if shift.shape != (4,):
        raise ValueError(f"shift_px must be four numbers (du_L, dv_L, du_R, dv_R), got shape {shift.shape}")
    nominal = measure_pose(cameras, image_vectors_px).vector
    d_left = np.asarray(image_vectors_px[0], dtype=np.float64) + shift[:2]
    d_right = np.asarray(image_vectors_px[1], dtype=np.float64) + shift[2:]
    return angle_between_deg(nominal, measure_pose(cameras, (d_left, d_right)).vector)


def error_budget(
    cameras: tuple[CameraModel, CameraModel],
    image_vectors_px: tuple[ArrayLike, ArrayLike],
    *,
    e_px: float = 4.0,
    sigma_px: float = 0.1,
    axis_sigma_deg: AxisSigma = 0.0,
    scale_sigma_pct: ScaleSigma = 0.0,
    samples: int = 4000,
    seed: int = 0,
) -> ErrorBudget:
    """The worst case for ``+-e_px`` and Monte-Carlo figures for point noise ``sigma_px`` (px
    per coordinate of each located point), rotation errors ``axis_sigma_deg`` and scale errors
    ``scale_sigma_pct`` (what each sigma means: the module docstring), for the direction seen as
    ``image_vectors_px = (d_L, d_R)`` by ``cameras = (L, R)``.

    The nominal measurement must pass :func:`measure_pose`'s checks (MeasurementError otherwise);
    ValueError for negative sigmas, ``e_px`` or ``samples < 1``.
    """
    if samples < 1:
        raise ValueError(f"error_budget: samples must be >= 1, got {samples}")
    if not (math.isfinite(sigma_px) and sigma_px >= 0 and math.isfinite(e_px) and e_px >= 0):
        raise ValueError(f"error_budget: sigma_px and e_px must be finite and >= 0, got {sigma_px}, {e_px}")
    names = (cameras[0].name, cameras[1].name)
    rot_sigma = np.radians(_per_camera(axis_sigma_deg, 3, "axis_sigma_deg", names))  # (2, 3)
    k_sigma = _per_camera(scale_sigma_pct, 2, "scale_sigma_pct", names) / 100.0  # (2, 2)
    nominal = measure_pose(cameras, image_vectors_px).vector
    worst = worst_case_error_deg(cameras, image_vectors_px, e_px)

    d0 = np.stack([np.asarray(v, dtype=np.float64) for v in image_vectors_px])  # (2, 2)
    rot0 = np.stack([c.rotation for c in cameras])  # (2, 3, 3)
    k0 = np.array([c.scale_um_per_px for c in cameras])  # (2, 2)
    rng = np.random.default_rng(seed)
    # drawn in this order so that the point noise equals monte_carlo_error_deg's for the same seed
    z_points = rng.standard_normal((samples, 4)).reshape(samples, 2, 2)
    z_rot = rng.standard_normal((samples, 2, 3))
    z_scale = rng.standard_normal((samples, 2, 2))

    d_noisy = d0 + math.sqrt(2.0) * sigma_px * z_points
    w = (rot_sigma * z_rot).reshape(samples * 2, 3)
    rot_noisy = rot0 @ _rodrigues_batch(w).reshape(samples, 2, 3, 3)
    k_noisy = k0 * (1.0 + k_sigma * z_scale)
    if not np.all(k_noisy > 0):
        raise ValueError(f"error_budget: scale_sigma_pct {scale_sigma_pct!r} draws scales <= 0")
    rot_exact = np.broadcast_to(rot0, (samples, 2, 3, 3))
    k_exact = np.broadcast_to(k0, (samples, 2, 2))
    d_exact = np.broadcast_to(d0, (samples, 2, 2))

    both = _angles_deg(_directions(rot_noisy, k_noisy, d_noisy), nominal)
    points = _angles_deg(_directions(rot_exact, k_exact, d_noisy), nominal)
    calibration = _angles_deg(_directions(rot_noisy, k_noisy, d_exact), nominal)
    return ErrorBudget(
        worst_case_deg=worst,
        e_px=float(e_px),
        monte_carlo_mean_deg=float(np.mean(both)),
        monte_carlo_p95_deg=float(np.percentile(both, 95)),
        monte_carlo_max_deg=float(np.max(both)),
        points_only_mean_deg=float(np.mean(points)),
        calibration_only_mean_deg=float(np.mean(calibration)),
        samples=samples,
    )
