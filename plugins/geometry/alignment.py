"""Turning the platform so that the hole points along the tube (docs/method.md, Eqs. 10-12).

Convention: the platform turns the sample by ``R(theta_x, theta_y)`` from its zero position,
``Rx(theta_x) @ Ry(theta_y)`` for stacking ``"Rx.Ry"`` and ``Ry(theta_y) @ Rx(theta_x)`` for
``"Ry.Rx"`` (:func:`~microalign.plugins.geometry.camera.platform_rotation`, right-handed, degrees).
The hole is measured at the current angles, so at zero it is ``h0 = R(current)^T hole``.

- Eqs. 10-12, the paper's small-angle rule: ``f = hole x tube / |hole x tube|``,
  ``theta = angle(hole, tube)``; rotating by ``theta`` about ``f`` brings the hole onto the tube,
  and for small ``theta`` with ``f_z ~ 0`` the platform does that with the relative move
  ``(f_x theta, f_y theta)``: new angles ``current + (f_x theta, f_y theta)``.
- The exact two-axis solution: absolute ``(tx, ty)`` with ``R(tx, ty) h0 = tube``. For
  ``"Rx.Ry"``, ``Rx`` keeps the x component, so ``(Ry(ty) h0)_x = t_x``:
  ``h_x cos ty + h_z sin ty = t_x``, i.e. ``rho cos(ty - phi) = t_x`` with
  ``rho = sqrt(h_x^2 + h_z^2)``, ``phi = atan2(h_z, h_x)``: two roots when ``|t_x| <= rho``, none
  otherwise; then ``tx`` turns ``g = Ry(ty) h0`` onto ``t`` in the y-z plane,
  ``tx = atan2(t_z, t_y) - atan2(g_z, g_y)``. For ``"Ry.Rx"``, ``Ry`` keeps y:
  ``h_y cos tx - h_z sin tx = t_y`` gives ``tx``, then ``ty = atan2(t_x, t_z) - atan2(g_x, g_z)``
  with ``g = Rx(tx) h0``. Of the two roots the one nearest the current angles is taken (a root
  within the limits is preferred to one outside).

Angles are degrees, wrapped to (-180, 180]; vectors are unit 3-vectors in M.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from microalign.engine import MeasurementError
from microalign.plugins.geometry.camera import Stacking, angle_between_deg, platform_rotation

__all__ = ["AlignmentPlan", "Limits", "plan_alignment"]

Limits = tuple[tuple[float, float], tuple[float, float]]
"""``((low_x, high_x), (low_y, high_y))`` platform angle limits in degrees."""


@dataclass(frozen=True, eq=False)
class AlignmentPlan:
    """What the platform must do to bring the hole onto the tube.

    - ``axis``: ``f = hole x tube`` normalised, (3,) in M (Eq. 10); for parallel or opposite
      vectors, where ``f`` is undefined, a unit vector perpendicular to the hole;
    - ``angle_deg``: ``theta``, the angle between hole and tube (Eq. 11);
    - ``small_angle_deg``: absolute platform angles by the paper's rule (Eq. 12),
      ``current + (f_x theta, f_y theta)``;
    - ``exact_deg``: absolute angles with ``R h0 = tube`` exactly, or None (see ``note``);
    - ``residual_small_deg`` / ``residual_exact_deg``: angle left between the turned hole and the
      tube after each move (None when there is no exact solution);
    - ``reachable_small`` / ``reachable_exact``: the move's angles lie within the limits (always
      True without limits; ``reachable_exact`` is False when there is no exact solution);
    - ``note``: why there is no exact solution, or what was chosen; empty when nothing to say.
    """

    axis: NDArray[np.float64]
    angle_deg: float
    small_angle_deg: tuple[float, float]
    exact_deg: tuple[float, float] | None
    residual_small_deg: float
    residual_exact_deg: float | None
    stacking: Stacking
    reachable_small: bool
    reachable_exact: bool
    note: str = ""


def _unit(v: ArrayLike, what: str) -> NDArray[np.float64]:
    arr = np.array(v, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{what}: expected a 3-vector, got shape {arr.shape}")
    norm = float(np.linalg.norm(arr))
    if not (math.isfinite(norm) and norm > 0):
        raise MeasurementError(f"{what}: {arr.tolist()} is not a direction (zero or not finite)")
    out: NDArray[np.float64] = arr / norm
    return out


def _wrap(deg: float) -> float:
    """``deg`` wrapped to (-180, 180]."""
    w = math.fmod(deg, 360.0)
    if w <= -180.0:
        w += 360.0
    elif w > 180.0:
        w -= 360.0
    return w


def _within(angles: tuple[float, float], limits: Limits | None) -> bool:
    if limits is None:
        return True
    return all(lo <= a <= hi for a, (lo, hi) in zip(angles, limits, strict=True))


def _perpendicular(h: NDArray[np.float64]) -> NDArray[np.float64]:
    """A unit vector perpendicular to ``h``: h crossed with the coordinate axis least along it."""
    helper = np.eye(3)[int(np.argmin(np.abs(h)))]
    p = np.cross(h, helper)
    out: NDArray[np.float64] = p / np.linalg.norm(p)
    return out


def _exact_candidates(
    h0: NDArray[np.float64], t: NDArray[np.float64], stacking: Stacking
) -> list[tuple[float, float]]:
    """Every absolute ``(tx, ty)`` in degrees with ``R(tx, ty) h0 = t`` (none, one or two),
    with ``tx`` or ``ty`` left at 0 where it is arbitrary (t along the kept axis)."""
    if stacking == "Rx.Ry":
        kept, a, b = 0, h0[0], h0[2]  # (Ry h0)_x = h_x cos ty + h_z sin ty
    elif stacking == "Ry.Rx":
        kept, a, b = 1, h0[1], -h0[2]  # (Rx h0)_y = h_y cos tx - h_z sin tx
    else:
        raise ValueError(f"unknown platform stacking {stacking!r}: use 'Rx.Ry' or 'Ry.Rx'")
    rho = math.hypot(a, b)
    target = float(t[kept])
    if rho == 0.0 or abs(target) > rho * (1 + 1e-12):
        return []
    phi = math.atan2(b, a)
    spread = math.acos(max(-1.0, min(1.0, target / rho)))
    out = []
    for first in (phi + spread, phi - spread) if spread > 0 else (phi,):
        first_deg = math.degrees(first)
        if stacking == "Rx.Ry":
            g = platform_rotation((0.0, first_deg), "Rx.Ry") @ h0
            in_plane = math.hypot(g[1], g[2])
            second = math.atan2(t[2], t[1]) - math.atan2(g[2], g[1]) if in_plane > 1e-12 else 0.0
            out.append((_wrap(math.degrees(second)), _wrap(first_deg)))
        else:
            g = platform_rotation((first_deg, 0.0), "Ry.Rx") @ h0
            in_plane = math.hypot(g[0], g[2])
            second = math.atan2(t[0], t[2]) - math.atan2(g[0], g[2]) if in_plane > 1e-12 else 0.0
            out.append((_wrap(first_deg), _wrap(math.degrees(second))))
    return out


def plan_alignment(
    hole: ArrayLike,
    tube: ArrayLike,
    *,
    stacking: Stacking,
    current_deg: tuple[float, float] = (0.0, 0.0),
    limits_deg: Limits | None = None,
) -> AlignmentPlan:
    """Plan the platform move that turns ``hole`` (measured at ``current_deg``) onto ``tube``.

    ``hole`` and ``tube`` are 3-vectors in M (normalised here); ``current_deg`` and the results
    are absolute platform angles ``(theta_x, theta_y)`` in degrees; ``limits_deg`` bounds each.
    Both the paper's small-angle rule (Eq. 12) and the exact two-axis solution are returned, each
    with the residual angle it predicts (see the module docstring for the equations).
    """
    h = _unit(hole, "hole")
    t = _unit(tube, "tube")
    cur = (float(current_deg[0]), float(current_deg[1]))
    h0 = platform_rotation(cur, stacking).T @ h
    theta = angle_between_deg(h, t)
    f = np.cross(h, t)
    f_norm = float(np.linalg.norm(f))
    notes = []
    if f_norm > 1e-12:
        axis = f / f_norm
    else:
        axis = _perpendicular(h)
        notes.append("hole and tube are parallel or opposite: the rotation axis is arbitrary")
    small = (cur[0] + float(axis[0]) * theta, cur[1] + float(axis[1]) * theta)
    residual_small = angle_between_deg(platform_rotation(small, stacking) @ h0, t)

    exact: tuple[float, float] | None = None
    residual_exact: float | None = None
    # each candidate expressed as close to the current angles as the wrap allows
    candidates = [
        (cur[0] + _wrap(c[0] - cur[0]), cur[1] + _wrap(c[1] - cur[1]))
        for c in _exact_candidates(h0, t, stacking)
    ]
    if candidates:

        def cost(c: tuple[float, float]) -> tuple[bool, float]:
            return (not _within(c, limits_deg), math.hypot(c[0] - cur[0], c[1] - cur[1]))

        exact = min(candidates, key=cost)
        residual_exact = angle_between_deg(platform_rotation(exact, stacking) @ h0, t)
    else:
        kept = "x" if stacking == "Rx.Ry" else "y"
        turned = "y" if stacking == "Rx.Ry" else "x"
        notes.append(
            f"no exact solution with stacking {stacking}: the outer rotation keeps the {kept} component, "
            f"so the inner rotation about {turned} must bring the hole's {kept} component to the tube's "
            f"{float(t[0 if kept == 'x' else 1]):.4f}, beyond what turning the hole at zero "
            f"{np.round(h0, 4).tolist()} about {turned} can reach"
        )
    axis.setflags(write=False)
    return AlignmentPlan(
        axis=axis,
        angle_deg=theta,
        small_angle_deg=small,
        exact_deg=exact,
        residual_small_deg=residual_small,
        residual_exact_deg=residual_exact,
        stacking=stacking,
        reachable_small=_within(small, limits_deg),
        reachable_exact=exact is not None and _within(exact, limits_deg),
        note="; ".join(notes),
    )
