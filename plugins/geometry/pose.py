"""A direction in M from its image vectors in two cameras (docs/method.md, Eqs. 1-5).

Each camera c sees the measured segment as an image vector ``d_c = (du, dv)`` px, taken FROM
the start point TO the end point, in the direction the result must point: for the hole from the
image of the sphere centre O1 to that of the hole centre A; for the tube from the lower
(tip-side) point to the upper (body-side) one. (The paper's ``du = u(O1) - u(A)`` runs the other
way.) Then, per camera,

    w_c = k_x du n_c + k_y dv o_c       (Eq. 1, um in M)
    N_c = w_c x a_c                     (Eqs. 2 and 4: normal of the plane through a_c and w_c)

and the segment lies in both planes, so its direction is ``v ~ N_L x N_R`` (Eqs. 3 and 5).

Sign (docs/method.md, "Sign convention"): ``v`` is oriented so that its projection onto camera L's
image, ``(n.v / k_x, o.v / k_y)`` px, has a positive dot product with ``d_L``; the same must hold
in camera R, or the cameras disagree and the measurement is refused. So is a pair of planes
closer than ``min_plane_angle_deg``: their intersection is then ill-conditioned.

Uncertainty: each image vector is the difference of two located points, each with an
independent Gaussian error of ``sigma`` px per coordinate, so each component of ``d_c`` has the
variance ``sigma_start^2 + sigma_end^2``. Linearised through the analytic Jacobian ``J`` (3x4) of
``v`` with respect to ``(du_L, dv_L, du_R, dv_R)``, ``cov = J diag(var) J^T`` (3x3, in the plane
perpendicular to ``v``), and ``uncertainty_deg = degrees(sqrt(trace(cov)))``: the RMS angle
between the measured and the true direction (small-angle; for an isotropic error this is
sqrt(2) times the 1-sigma error along one direction).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine import MeasurementError
from microalign.plugins.geometry.camera import CameraModel

__all__ = [
    "PointSigma",
    "PoseMeasurement",
    "measure_pose",
    "monte_carlo_error_deg",
    "worst_case_error_deg",
]

CameraSigma = float | tuple[float, float]
"""One camera's point error, px per coordinate: one value for both points or
``(sigma_start, sigma_end)``."""

PointSigma = float | tuple[CameraSigma, CameraSigma]
"""Point errors: one value for every point, or one :data:`CameraSigma` per camera (L, R)."""


@dataclass(frozen=True, eq=False)
class PoseMeasurement:
    """A measured direction (Eqs. 1-5) with what it was made of and how good it is.

    - ``vector``: (3,) unit, in M, oriented by the sign convention;
    - ``normals``: per camera name, the unit plane normal ``N_c = w_c x a_c / |w_c x a_c|``, (3,);
    - ``image_vectors_um``: per camera name, ``w_c`` of Eq. 1 in um, (3,);
    - ``plane_angle_deg``: angle between the two planes, in [0, 90];
    - ``uncertainty_deg``: ``degrees(sqrt(trace(covariance)))``, the RMS angular error;
    - ``covariance``: 3x3 covariance of ``vector`` (unit-free, rank 2) from the point errors.
    """

    vector: NDArray[np.float64]
    normals: dict[str, NDArray[np.float64]]
    image_vectors_um: dict[str, NDArray[np.float64]]
    plane_angle_deg: float
    uncertainty_deg: float
    covariance: NDArray[np.float64]


def _skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """``[v]_x``, (3, 3): ``[v]_x w = v x w``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _check_cameras(cameras: tuple[CameraModel, CameraModel]) -> tuple[CameraModel, CameraModel]:
    if len(cameras) != 2:
        raise ValueError(f"measure_pose needs exactly two cameras, got {len(cameras)}")
    left, right = cameras
    if left.name == right.name:
        raise ValueError(f"the two cameras must have different names (both are {left.name!r})")
    return left, right


def _image_vectors(
    cameras: tuple[CameraModel, CameraModel], image_vectors_px: tuple[ArrayLike, ArrayLike]
) -> NDArray[np.float64]:
    """The two image vectors as a (2, 2) array, rows L and R, checked finite."""
    if len(image_vectors_px) != 2:
        raise ValueError(f"expected two image vectors (one per camera), got {len(image_vectors_px)}")
    rows = []
    for cam, d in zip(cameras, image_vectors_px, strict=True):
        arr = np.asarray(d, dtype=np.float64)
        if arr.shape != (2,):
            raise ValueError(f"camera {cam.name!r}: an image vector is (du, dv), got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise MeasurementError(f"camera {cam.name!r}: the image vector {arr.tolist()} is not finite")
        rows.append(arr)
    return np.stack(rows)


def _directions(
    cameras: tuple[CameraModel, CameraModel], d_left: NDArray[np.float64], d_right: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Batch of Eqs. 1-5: image vectors (N, 2) per camera to unit directions (N, 3), each
    oriented by camera L's image vector (the agreement of R is not checked here)."""
    left, right = cameras
    n_left = np.cross(left.image_to_world(d_left), left.a)
    n_right = np.cross(right.image_to_world(d_right), right.a)
    u = np.cross(n_left, n_right)
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    if not np.all(norm > 0):
        raise MeasurementError("the two planes coincide exactly: the direction is undetermined")
    v = u / norm
    sign = np.where(np.sum(left.world_to_image(v) * d_left, axis=-1) < 0, -1.0, 1.0)
    out: NDArray[np.float64] = v * sign[:, None]
    return out


def _angles_deg(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angles (N,) in degrees between rows of ``a`` (N, 3) and ``b`` (3,), atan2 form."""
    out: NDArray[np.float64] = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), a @ b))
    return out


def _variances(point_sigma_px: PointSigma, names: tuple[str, str]) -> tuple[float, float]:
    """Per camera, the variance (px^2) of each component of the image vector."""
    per_camera: tuple[CameraSigma, CameraSigma]
    if isinstance(point_sigma_px, (int, float)):
        per_camera = (float(point_sigma_px), float(point_sigma_px))
    else:
        per_camera = point_sigma_px
    if len(per_camera) != 2:
        raise ValueError(f"point_sigma_px: give one value, or one per camera, got {point_sigma_px!r}")
    out = []
    for name, sig in zip(names, per_camera, strict=True):
        pair = (float(sig), float(sig)) if isinstance(sig, (int, float)) else (float(sig[0]), float(sig[1]))
        if not all(math.isfinite(s) and s >= 0 for s in pair):
            raise ValueError(f"camera {name!r}: point sigmas must be finite and >= 0, got {sig!r}")
        out.append(pair[0] ** 2 + pair[1] ** 2)
    return out[0], out[1]


def measure_pose(
    cameras: tuple[CameraModel, CameraModel],
    image_vectors_px: tuple[ArrayLike, ArrayLike],
    *,
    point_sigma_px: PointSigma = 0.1,
    min_plane_angle_deg: float = 5.0,
    min_length_px: float = 1.0,
) -> PoseMeasurement:
    """The direction seen as ``image_vectors_px = (d_L, d_R)`` by ``cameras = (L, R)`` (Eqs. 1-5).

    ``d_c`` is ``(du, dv)`` px from the start point's image to the end point's (see the module
    docstring for which is which). ``point_sigma_px`` is the 1-sigma error per coordinate of
    each located point: a float for all, or per camera a float or ``(sigma_start, sigma_end)``.

    Raises MeasurementError when an image vector is shorter than ``min_length_px`` (naming the
    camera), when the two planes are less than ``min_plane_angle_deg`` apart (naming the angle),
    or when the two cameras give opposite orientations (with both dot products).
    """
    left, right = _check_cameras(cameras)
    d = _image_vectors(cameras, image_vectors_px)
    var_left, var_right = _variances(point_sigma_px, (left.name, right.name))
    for cam, dc in zip(cameras, d, strict=True):
        length = float(np.hypot(dc[0], dc[1]))
        if not length >= min_length_px:
            raise MeasurementError(
                f"camera {cam.name!r}: the image vector ({dc[0]:g}, {dc[1]:g}) px is {length:.3g} px long, "
                f"under {min_length_px:g} px: the start and end points coincide in this view"
            )
    w = [cam.image_to_world(dc) for cam, dc in zip(cameras, d, strict=True)]
    raw = [np.cross(wc, cam.a) for wc, cam in zip(w, cameras, strict=True)]
    for cam, nc in zip(cameras, raw, strict=True):
        if not np.linalg.norm(nc) > 0:
            raise MeasurementError(f"camera {cam.name!r}: the image vector maps along the optical axis")
    unit = [nc / np.linalg.norm(nc) for nc in raw]
    cross = np.cross(unit[0], unit[1])
    plane_angle = math.degrees(math.atan2(float(np.linalg.norm(cross)), abs(float(unit[0] @ unit[1]))))
    if not plane_angle >= min_plane_angle_deg:
        raise MeasurementError(
            f"the two planes nearly coincide: the planes of cameras {left.name!r} and {right.name!r} "
            f"(each through its optical axis and its image vector) are {plane_angle:.3f} deg apart, "
            f"under {min_plane_angle_deg:g} deg; the direction lies almost in the plane of the two "
            "optical axes, or the cameras look along nearly the same axis"
        )
    u = np.cross(raw[0], raw[1])
    v = u / np.linalg.norm(u)
    dots = [float(cam.world_to_image(v) @ dc) for cam, dc in zip(cameras, d, strict=True)]
    if dots[0] < 0:
        v, dots = -v, [-x for x in dots]
    if not (dots[0] > 0 and dots[1] > 0):
        raise MeasurementError(
            f"the two cameras disagree on the orientation: oriented by camera {left.name!r}, the image "
            f"of a 1 um step along the measured line has a dot product of {dots[0]:.4g} px^2 with "
            f"camera {left.name}'s image vector but {dots[1]:.4g} px^2 with camera {right.name}'s; "
            "check that both image vectors run from the start point to the end point"
        )
    sign = 1.0 if float(v @ u) > 0 else -1.0
    # Jacobian of v = s u / |u|, u = N_L x N_R, N_c = w_c x a_c = -[a_c]_x B_c d_c
    basis = [
        np.column_stack([cam.scale_um_per_px[0] * cam.n, cam.scale_um_per_px[1] * cam.o]) for cam in cameras
    ]
    du_dleft = _skew(raw[1]) @ _skew(left.a) @ basis[0]
    du_dright = -_skew(raw[0]) @ _skew(right.a) @ basis[1]
    tangent = (np.eye(3) - np.outer(v, v)) * (sign / float(np.linalg.norm(u)))
    jac = tangent @ np.hstack([du_dleft, du_dright])
    cov: NDArray[np.float64] = (jac * np.array([var_left, var_left, var_right, var_right])) @ jac.T
    for arr in (v, cov, *w, *unit):
        arr.setflags(write=False)
    return PoseMeasurement(
        vector=v,
        normals={left.name: unit[0], right.name: unit[1]},
        image_vectors_um={left.name: w[0], right.name: w[1]},
        plane_angle_deg=plane_angle,
        uncertainty_deg=math.degrees(math.sqrt(max(float(np.trace(cov)), 0.0))),
        covariance=cov,
    )


def worst_case_error_deg(
    cameras: tuple[CameraModel, CameraModel], image_vectors_px: tuple[ArrayLike, ArrayLike], e_px: float
) -> float:
    """The largest angle, in degrees, between the nominal direction and the direction measured
    with ``+-e_px`` added to each of the four components ``(du_L, dv_L, du_R, dv_R)``, over all
    16 sign combinations. The nominal measurement must pass :func:`measure_pose`'s checks."""
    nominal = measure_pose(cameras, image_vectors_px).vector
    d = _image_vectors(cameras, image_vectors_px)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=4)))
    shifted = d.reshape(1, 4) + float(e_px) * signs
    v = _directions(_check_cameras(cameras), shifted[:, :2], shifted[:, 2:])
    return float(np.max(_angles_deg(v, nominal)))


def monte_carlo_error_deg(
    cameras: tuple[CameraModel, CameraModel],
    image_vectors_px: tuple[ArrayLike, ArrayLike],
    sigma_px: float,
    n: int = 4000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``(mean, 95th percentile, max)`` in degrees of the angle between the nominal direction and
    ``n`` directions measured with Gaussian errors of ``sigma_px`` per coordinate on each of the
    two points of each image vector (so ``sqrt(2) sigma_px`` on each of its components), drawn
    from ``numpy.random.default_rng(seed)``."""
    if n < 1:
        raise ValueError(f"monte_carlo_error_deg: n must be >= 1, got {n}")
    nominal = measure_pose(cameras, image_vectors_px).vector
    d = _image_vectors(cameras, image_vectors_px)
    rng = np.random.default_rng(seed)
    noisy = d.reshape(1, 4) + rng.normal(0.0, math.sqrt(2.0) * float(sigma_px), size=(n, 4))
    angles = _angles_deg(_directions(_check_cameras(cameras), noisy[:, :2], noisy[:, 2:]), nominal)
    return float(np.mean(angles)), float(np.percentile(angles, 95)), float(np.max(angles))
