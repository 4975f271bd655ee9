"""Orthographic camera models, rotations and angles (docs/method.md, "Frames and conventions").

Frames: every vector is a numpy array in the manipulator frame M (x, y horizontal, z up), in um
for displacements and unit-free for directions. Camera c has the rotation ``^M R_c = [n o a]``
whose columns are, in M, the image's u axis ``n`` (columns, to the right), its v axis ``o`` (rows,
downward) and the optical axis ``a = n x o``; ``k_x, k_y`` are the pixel scales in um/px.

Imaging is orthographic: an image displacement ``(du, dv)`` px is the M vector (Eq. 1)

    w = k_x du n + k_y dv o                                                    (um, shape (3,))

the projection onto the image plane of the true 3-D displacement; conversely a 3-D displacement
``d`` images as ``(n.d / k_x, o.d / k_y)`` px.

Angles are degrees at every public boundary and radians inside. Data that cannot give a result
(a singular matrix, a zero vector) raise :class:`~microalign.engine.MeasurementError`;
arguments of the wrong shape or an unknown stacking name raise :class:`ValueError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine import MeasurementError

__all__ = [
    "DEFAULT_ORTHONORMAL_TOL",
    "CameraModel",
    "Stacking",
    "angle_between_deg",
    "nearest_rotation",
    "platform_rotation",
    "rotation_x",
    "rotation_y",
]

Stacking = Literal["Rx.Ry", "Ry.Rx"]

DEFAULT_ORTHONORMAL_TOL = 1e-6
"""Largest entry of ``|R^T R - I|`` a :class:`CameraModel` accepts by default: a rotation to
float precision (what :func:`nearest_rotation` returns), not a matrix of rounded printed digits."""


def _matrix3(m: ArrayLike, what: str) -> NDArray[np.float64]:
    arr = np.array(m, dtype=np.float64)
    if arr.shape != (3, 3):
        raise ValueError(f"{what}: expected a 3x3 matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MeasurementError(f"{what}: the matrix holds a non-finite entry: {arr.tolist()}")
    return arr


def _vector3(v: ArrayLike, what: str) -> NDArray[np.float64]:
    arr = np.array(v, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{what}: expected a 3-vector, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MeasurementError(f"{what}: the vector holds a non-finite entry: {arr.tolist()}")
    return arr


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One camera's calibration: ``^M R_c`` and the pixel scales (orthographic model, Eq. 1).

    ``rotation`` is 3x3 with columns ``n, o, a`` (unit vectors in M). It must be orthonormal
    within ``orthonormal_tol`` (largest entry of ``|R^T R - I|``) with ``det > 0``; the default
    tolerance asks for a rotation to float precision: pass a matrix through
    :func:`nearest_rotation` first. A looser tolerance lets the paper's printed matrices be used
    as printed, to reproduce its figures. ``scale_um_per_px = (k_x, k_y)`` > 0;
    ``principal_point_px = (u0, v0)`` is where the optical axis meets the image, if known (the
    measurement uses only image differences and never needs it).

    The stored rotation is a read-only float64 copy.
    """

    name: str
    rotation: NDArray[np.float64]
    scale_um_per_px: tuple[float, float]
    principal_point_px: tuple[float, float] | None = None
    orthonormal_tol: float = DEFAULT_ORTHONORMAL_TOL

    def __post_init__(self) -> None:
        what = f"camera {self.name!r}"
        rot = _matrix3(self.rotation, f"{what}: rotation")
        defect = float(np.max(np.abs(rot.T @ rot - np.eye(3))))
        if not defect <= self.orthonormal_tol:
            raise MeasurementError(
                f"{what}: rotation columns are orthonormal only to {defect:.3g} (largest entry of "
                f"|R^T R - I|), over the tolerance {self.orthonormal_tol:g}; use nearest_rotation()"
            )
        det = float(np.linalg.det(rot))
        if det <= 0:
            raise MeasurementError(
                f"{what}: rotation has determinant {det:.4f} <= 0 (columns n, o, a must be "
                "right-handed, a = n x o)"
            )
        rot.setflags(write=False)
        scale = tuple(float(k) for k in self.scale_um_per_px)
        if len(scale) != 2 or not all(math.isfinite(k) and k > 0 for k in scale):
            raise MeasurementError(f"{what}: scale_um_per_px must be two finite numbers > 0, got {scale}")
        pp: tuple[float, ...] | None = None
        if self.principal_point_px is not None:
            pp = tuple(float(x) for x in self.principal_point_px)
            if len(pp) != 2 or not all(math.isfinite(x) for x in pp):
                raise MeasurementError(f"{what}: principal_point_px must be two finite numbers, got {pp}")
        object.__setattr__(self, "rotation", rot)
        object.__setattr__(self, "scale_um_per_px", scale)
        object.__setattr__(self, "principal_point_px", pp)

    @property
    def n(self) -> NDArray[np.float64]:
        """The image's u axis in M, (3,): the rotation's first column."""
        return self.rotation[:, 0]

    @property
    def o(self) -> NDArray[np.float64]:
        """The image's v axis in M (downward in the image), (3,): the second column."""
        return self.rotation[:, 1]

    @property
    def a(self) -> NDArray[np.float64]:
        """The optical axis in M, (3,): the third column (``n x o`` for a rotation)."""
        return self.rotation[:, 2]

    def image_to_world(self, duv_px: ArrayLike) -> NDArray[np.float64]:
        """Eq. 1: the image displacement ``(du, dv)`` px, shape (..., 2), as the M vector
        ``w = k_x du n + k_y dv o`` in um, shape (..., 3)."""
        d = np.asarray(duv_px, dtype=np.float64)
        if d.shape[-1:] != (2,):
            raise ValueError(f"camera {self.name!r}: expected (du, dv) pairs, got shape {d.shape}")
        kx, ky = self.scale_um_per_px
        w: NDArray[np.float64] = (kx * d[..., 0:1]) * self.n + (ky * d[..., 1:2]) * self.o
        return w

    def world_to_image(self, w_um: ArrayLike) -> NDArray[np.float64]:
        """The image displacement ``(n.w / k_x, o.w / k_y)`` px, shape (..., 2), of a 3-D
        displacement ``w`` in M (um, shape (..., 3)): the orthographic projection, whose inverse
        on the image plane is :meth:`image_to_world`."""
        w = np.asarray(w_um, dtype=np.float64)
        if w.shape[-1:] != (3,):
            raise ValueError(f"camera {self.name!r}: expected 3-D displacements, got shape {w.shape}")
        kx, ky = self.scale_um_per_px
        out: NDArray[np.float64] = np.stack([w @ self.n / kx, w @ self.o / ky], axis=-1)
        return out


def nearest_rotation(m: ArrayLike) -> tuple[NDArray[np.float64], float]:
    """The proper rotation nearest to ``m`` (3x3) in the Frobenius norm, and how far it is.

    With the SVD ``m = U S V^T`` the nearest proper rotation is the polar factor
    ``R = U diag(1, 1, d) V^T`` with ``d = sign det(U V^T)`` (so ``det R = +1`` even when ``m``
    is a reflection). The distance returned is the largest angle, in degrees, between a column
    of ``m`` and the same column of ``R``: how far replacing ``m`` by ``R`` turns any of the axes
    ``n, o, a``. A matrix of rank below 2 has no unique nearest rotation: MeasurementError.
    """
    arr = _matrix3(m, "nearest_rotation")
    u, s, vt = np.linalg.svd(arr)
    if not s[1] > 1e-12 * max(s[0], 1e-300):
        raise MeasurementError(f"nearest_rotation: the matrix has rank < 2 (singular values {s.tolist()})")
    d = 1.0 if np.linalg.det(u @ vt) > 0 else -1.0
    rot: NDArray[np.float64] = (u * np.array([1.0, 1.0, d])) @ vt
    worst = 0.0
    for i in range(3):
        if np.linalg.norm(arr[:, i]) == 0.0:
            worst = 90.0  # a zero column: every direction is as far
        else:
            worst = max(worst, angle_between_deg(arr[:, i], rot[:, i]))
    return rot, worst


def angle_between_deg(a: ArrayLike, b: ArrayLike) -> float:
    """The angle between two 3-vectors in degrees, in [0, 180]: ``atan2(|a x b|, a.b)``, exact
    near 0 and 180 where ``acos`` of the normalised dot product loses half its digits.
    A zero vector has no direction: MeasurementError."""
    va = _vector3(a, "angle_between_deg")
    vb = _vector3(b, "angle_between_deg")
    if not (np.any(va) and np.any(vb)):
        raise MeasurementError("angle_between_deg: a zero vector has no direction")
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(va, vb))), float(va @ vb)))


def rotation_x(deg: float) -> NDArray[np.float64]:
    """Right-handed rotation about M's x axis by ``deg`` degrees, 3x3:
    ``[[1, 0, 0], [0, c, -s], [0, s, c]]`` (turns y towards z)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(deg: float) -> NDArray[np.float64]:
    """Right-handed rotation about M's y axis by ``deg`` degrees, 3x3:
    ``[[c, 0, s], [0, 1, 0], [-s, 0, c]]`` (turns z towards x)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def platform_rotation(angles_deg: tuple[float, float], stacking: Stacking) -> NDArray[np.float64]:
    """The platform's rotation of the sample from its zero position, 3x3 acting on vectors in M,
    for the platform angles ``(theta_x, theta_y)`` in degrees: ``Rx(theta_x) @ Ry(theta_y)`` for
    stacking ``"Rx.Ry"``, ``Ry(theta_y) @ Rx(theta_x)`` for ``"Ry.Rx"`` (Eqs. 10-12)."""
    tx, ty = angles_deg
    if stacking == "Rx.Ry":
        return rotation_x(tx) @ rotation_y(ty)
    if stacking == "Ry.Rx":
        return rotation_y(ty) @ rotation_x(tx)
    raise ValueError(f"unknown platform stacking {stacking!r}: use 'Rx.Ry' or 'Ry.Rx'")
