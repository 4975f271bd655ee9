"""``fit``: a circle, an ellipse or a line through image points, with residuals.

Fits are done in micrometres when the camera's scales are known (``calibration:`` or
``scale_um_per_px:``): the sphere is a circle in micrometres but an ellipse of axis ratio 0.99
in pixels, and a circle fitted in pixels to its 100 deg arc puts the centre pixels off
(docs/method.md). Circles: Hyper (unbiased algebraic) refined by geometric least squares; ellipses:
direct (Halir-Flusser) refined by orthogonal distances; lines: total least squares; each
optionally inside RANSAC. Results are reported in pixels (centres) and micrometres (sizes).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from microalign.engine import DeviceRef, FitError, StepContext, hookimpl, step
from microalign.engine.protocols import Camera
from microalign.plugins.steps.common import Model, Pixel, scales

if TYPE_CHECKING:
    from microalign.plugins.vision.ellipse import EllipseFit


class FitParams(Model):
    points: list[Pixel] = Field(description="Points (u, v), px, e.g. ${select_step.points_px}.")
    model: Literal["circle", "ellipse", "line"] = Field(description="What to fit.")
    camera: Annotated[str, DeviceRef(Camera)] | None = Field(
        None, description="Camera the points are on (the fit is drawn on its image)."
    )
    label: str | None = Field(None, description="Name of the fit in the record (default: the step id).")
    calibration: str | None = Field(
        None, description="The camera's name in the calibration file: fit in micrometres."
    )
    scale_um_per_px: Pixel | None = Field(None, description="(k_x, k_y) instead of the calibration's.")
    in_pixels: bool = Field(False, description="Fit in pixels even though scales are known.")
    ransac_threshold_um: float | None = Field(
        None, gt=0, description="RANSAC inlier distance (um; px when fitting in pixels); none: no RANSAC."
    )
    min_points: int = Field(3, ge=2, description="Fewest points accepted (at least what the model needs).")
    max_rms_um: float | None = Field(None, gt=0, description="Fail when the RMS residual is larger.")
    expected_radius_um: float | None = Field(
        None,
        gt=0,
        description="What is known of the size (um; px when fitting in pixels): a circle's radius, or an "
        "ellipse's major half-axis (a circle's radius, seen from any side). RANSAC then draws only shapes of "
        "that size, and a fit outside radius_tolerance of it fails.",
    )
    radius_tolerance: float = Field(
        0.2, gt=0, lt=1, description="How far (a fraction) the fitted size may be from expected_radius_um."
    )
    expected_tilt_deg: float | None = Field(
        None,
        ge=0,
        le=90,
        description="Ellipse: the angle between the circle's normal and the line of sight (e.g. "
        "${predict_step.tilt_deg}): it is seen foreshortened to b/a = cos(tilt). RANSAC then draws only "
        "ellipses of that shape, and a fit of another fails.",
    )
    expected_azimuth_deg: float | None = Field(
        None,
        description="Ellipse: the image direction (from +u towards +v) of the circle's normal (e.g. "
        "${predict_step.azimuth_deg}); the minor axis lies along it. Checked where the tilt makes it "
        "defined.",
    )
    tilt_tolerance_deg: float = Field(
        10.0, gt=0, lt=90, description="How far the view may be from expected_tilt_deg and _azimuth_deg."
    )

    @model_validator(mode="after")
    def _sized(self) -> FitParams:
        if self.expected_radius_um is not None and self.model == "line":
            raise ValueError("expected_radius_um is for a circle or an ellipse, not a line")
        if self.model != "ellipse":
            for name in ("expected_tilt_deg", "expected_azimuth_deg"):
                if getattr(self, name) is not None:
                    raise ValueError(
                        f"{name} is for an ellipse (a circle seen obliquely), not a {self.model}"
                    )
        if self.expected_azimuth_deg is not None and self.expected_tilt_deg is None:
            raise ValueError("expected_azimuth_deg needs expected_tilt_deg (the view it belongs to)")
        return self

    def axis_ratio_range(self) -> tuple[float, float] | None:
        """The ellipse's b/a allowed by the expected tilt: cos of the tilt +- its tolerance, widened by
        ``RATIO_SLACK`` for the fit's own scatter (a near-frontal circle is not fitted as exactly round)."""
        if self.expected_tilt_deg is None:
            return None
        lo = min(self.expected_tilt_deg + self.tilt_tolerance_deg, 90.0)
        hi = max(self.expected_tilt_deg - self.tilt_tolerance_deg, 0.0)
        return (
            max(math.cos(math.radians(lo)) - RATIO_SLACK, 0.0),
            min(math.cos(math.radians(hi)) + RATIO_SLACK, 1.0),
        )


RATIO_SLACK = 0.03
"""Added to the axis-ratio range on both sides: about 4 sigma of a 20 um rim's fitted b/a."""

AZIMUTH_FROM_TILT_DEG = 2.0
"""The azimuth is checked only when the expected tilt is this many tolerances or more: nearer the
frontal view the minor axis's direction is not defined by the shape."""


class FitOutputs(Model):
    center_px: Pixel | None = Field(description="Centre (circle, ellipse), px.")
    center_sigma_px: float | None = Field(description="1-sigma uncertainty of the centre (largest axis), px.")
    radius_um: float | None = Field(description="Circle: radius (um, or px when fitting in pixels).")
    radius_px: float | None = Field(description="Circle: radius in pixels (mean of the two scales).")
    half_axes_um: tuple[float, float] | None = Field(description="Ellipse: half-axes (a >= b).")
    angle_deg: float | None = Field(
        description="Ellipse or line: angle of the major axis or the line from +u."
    )
    point_px: Pixel | None = Field(description="Line: a point on it, px.")
    direction_px: Pixel | None = Field(description="Line: unit direction, px.")
    rms_um: float = Field(description="RMS residual of the inliers (um, or px when fitting in pixels).")
    max_residual_um: float = Field(description="Largest |residual| of the inliers.")
    count: int = Field(description="Points given.")
    inliers: int = Field(description="Points used by the final fit.")


@step("fit", params=FitParams, outputs=FitOutputs)
def fit(ctx: StepContext, params: FitParams) -> FitOutputs:
    """Fit a circle, ellipse or line to points; report residuals."""
    from microalign.plugins.vision.fit import fit_circle, fit_ellipse, fit_line

    pts = np.asarray(params.points, dtype=float).reshape(-1, 2)
    need = {"circle": 3, "ellipse": 5, "line": 2}[params.model]
    if len(pts) < max(need, params.min_points):
        raise FitError(
            f"{params.model} fit: {len(pts)} points given, at least {max(need, params.min_points)} needed"
        )
    known = params.calibration is not None or params.scale_um_per_px is not None
    scale = np.array(
        scales(ctx, params.calibration, params.scale_um_per_px)
        if known and not params.in_pixels
        else (1.0, 1.0)
    )
    q = pts * scale
    thr = params.ransac_threshold_um
    label = params.label or ctx.step.id
    out: dict[str, object] = {}
    size = (
        None
        if params.expected_radius_um is None
        else (
            (1 - params.radius_tolerance) * params.expected_radius_um,
            (1 + params.radius_tolerance) * params.expected_radius_um,
        )
    )
    if params.model == "circle":
        c = fit_circle(q, ransac_threshold=thr, radius_range=size)
        center = np.array(c.center) / scale
        radius_px = c.radius / float(scale.mean())
        res, inl, sig = (
            c.residuals,
            c.inliers,
            max(c.center_sigma[0] / scale[0], c.center_sigma[1] / scale[1]),
        )
        out = {"radius_um": c.radius, "radius_px": radius_px}
        if params.camera:
            ctx.log.circle(params.camera, label, (center[0], center[1]), radius_px)
    elif params.model == "ellipse":
        e = fit_ellipse(
            q, ransac_threshold=thr, major_half_axis_range=size, axis_ratio_range=params.axis_ratio_range()
        )
        _check_azimuth(e, params, label)
        center = np.array(e.center) / scale
        res, inl, sig = (
            e.residuals,
            e.inliers,
            max(e.center_sigma[0] / scale[0], e.center_sigma[1] / scale[1]),
        )
        out = {"half_axes_um": e.half_axes, "angle_deg": e.angle_deg}
        if params.camera:
            a, b = (x / float(scale.mean()) for x in e.half_axes)
            ctx.log.ellipse(params.camera, label, (center[0], center[1]), (a, b), e.angle_deg)
    else:
        ln = fit_line(q, ransac_threshold=thr)
        point = np.array(ln.point) / scale
        d = np.array(ln.direction) / scale
        d /= np.linalg.norm(d)
        res, inl, sig, center = ln.residuals, ln.inliers, None, None
        out = {
            "point_px": (float(point[0]), float(point[1])),
            "direction_px": (float(d[0]), float(d[1])),
            "angle_deg": float(np.degrees(np.arctan2(d[1], d[0]))),
        }
        if params.camera:
            t = (pts - point) @ d
            ctx.log.line(params.camera, label, np.array([point + t.min() * d, point + t.max() * d]))
    rms = float(np.sqrt(np.mean(res[inl] ** 2)))
    worst = float(np.abs(res[inl]).max())
    ctx.log.scalar(f"{label}.rms", rms, "um" if scale[0] != 1.0 else "px")
    if params.max_rms_um is not None and rms > params.max_rms_um:
        raise FitError(
            f"{params.model} fit {label!r}: RMS residual {rms:.4g} exceeds max_rms_um {params.max_rms_um:g} "
            f"({int(inl.sum())} of {len(pts)} points)"
        )
    return FitOutputs(
        center_px=None if center is None else (float(center[0]), float(center[1])),
        center_sigma_px=None if sig is None else float(sig),
        rms_um=rms,
        max_residual_um=worst,
        count=len(pts),
        inliers=int(inl.sum()),
        **{
            k: out.get(k)
            for k in ("radius_um", "radius_px", "half_axes_um", "angle_deg", "point_px", "direction_px")
        },
    )


def _check_azimuth(e: EllipseFit, params: FitParams, label: str) -> None:
    """FitError when the ellipse's minor axis is not along the expected image direction of the normal."""
    tilt, azimuth = params.expected_tilt_deg, params.expected_azimuth_deg
    if tilt is None or azimuth is None or tilt < AZIMUTH_FROM_TILT_DEG * params.tilt_tolerance_deg:
        return
    minor = e.angle_deg + 90.0
    off = abs((minor - azimuth + 90.0) % 180.0 - 90.0)  # axes are directions modulo 180 deg
    allowed = params.tilt_tolerance_deg + 3 * e.angle_sigma_deg
    if off > allowed:
        a, b = e.half_axes
        raise FitError(
            f"ellipse fit {label!r}: half-axes {a:.4g} x {b:.4g}, its minor axis at {minor % 180:.1f} deg, "
            f"{off:.1f} deg from the expected {azimuth % 180:.1f} deg (allowed {allowed:.1f}): not a circle "
            "seen from the side expected"
        )


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(fit)
