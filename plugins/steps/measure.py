"""``measure``: a 3-D direction from its image vectors in two calibrated cameras (Eqs. 1-5).

For the hole the image vector runs from the sphere centre's image to the hole centre's; for
the tube from the point nearer the tip to the one nearer the body. The result is oriented by
the convention of docs/method.md from the images themselves, comes with the angle between the two
planes (a small one means an ill-conditioned measurement, which is refused) and a 1-sigma
uncertainty propagated from the points' uncertainties. The vector is drawn in ``/world``.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, model_validator

from microalign.engine import DeviceRef, MeasurementError, StepContext, hookimpl, step
from microalign.engine.protocols import Camera
from microalign.plugins.steps.common import Model, Pixel, Vec3, camera_model


class View(Model):
    camera: Annotated[str, DeviceRef(Camera)] | None = Field(
        None, description="The camera device these points are on (the image vector is drawn on it)."
    )
    from_px: Pixel = Field(
        description="Image of the start point (u, v), px (the sphere centre, the tip-side point)."
    )
    to_px: Pixel = Field(
        description="Image of the end point (u, v), px (the hole centre, the body-side point)."
    )
    sigma_px: float | None = Field(
        None, ge=0, description="1-sigma error per coordinate of each point, px; default the step's."
    )
    from_sigma_px: float | None = Field(
        None,
        ge=0,
        description="1-sigma error per coordinate of the start point alone, px, e.g. its fit's "
        "${fit.center_sigma_px}; default sigma_px.",
    )
    to_sigma_px: float | None = Field(
        None,
        ge=0,
        description="1-sigma error per coordinate of the end point alone, px, e.g. its fit's "
        "${fit.center_sigma_px}; default sigma_px.",
    )

    def point_sigmas(self, default_px: float) -> tuple[float, float]:
        """``(start, end)`` 1-sigma per coordinate, px: each point's own where given."""
        base = default_px if self.sigma_px is None else self.sigma_px
        return (
            base if self.from_sigma_px is None else self.from_sigma_px,
            base if self.to_sigma_px is None else self.to_sigma_px,
        )


class MeasureParams(Model):
    cameras: dict[str, View] = Field(
        description="Exactly two cameras, by their names in the calibration file, each with its image vector."
    )
    name: str = Field(
        "vector", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", description="Name in the record (/world/NAME)."
    )
    sigma_px: float = Field(0.1, ge=0, description="Default 1-sigma point error per coordinate, px.")
    min_plane_angle_deg: float = Field(
        5.0, gt=0, lt=90, description="Refuse a measurement whose two planes are closer than this."
    )
    origin_um: Vec3 = Field((0.0, 0.0, 0.0), description="Where to draw the vector from in /world, um.")
    length_um: float = Field(300.0, gt=0, description="Length of the arrow drawn in /world, um.")

    @model_validator(mode="after")
    def _two(self) -> MeasureParams:
        if len(self.cameras) != 2:
            raise ValueError(
                f"measure needs exactly two cameras, got {len(self.cameras)}: {sorted(self.cameras)}"
            )
        return self


class MeasureOutputs(Model):
    vector: Vec3 = Field(
        description="Unit direction in the manipulator frame, oriented by the sign convention."
    )
    uncertainty_deg: float = Field(
        description="1-sigma (RMS) angular uncertainty from the point errors, deg."
    )
    plane_angle_deg: float = Field(description="Angle between the two cameras' planes, deg.")
    normals: dict[str, Vec3] = Field(description="Plane normal per camera (Eqs. 2 and 4).")
    image_vectors_px: dict[str, Pixel] = Field(description="Image vector per camera, px.")


@step("measure", params=MeasureParams, outputs=MeasureOutputs)
def measure(ctx: StepContext, params: MeasureParams) -> MeasureOutputs:
    """Measure a 3-D direction (hole or tube pose) from two cameras."""
    import numpy as np

    from microalign.plugins.geometry.pose import measure_pose

    names = tuple(params.cameras)
    views = [params.cameras[n] for n in names]
    models = (camera_model(ctx, names[0]), camera_model(ctx, names[1]))
    vectors = tuple(np.subtract(v.to_px, v.from_px) for v in views)
    sigma = [v.point_sigmas(params.sigma_px) for v in views]
    pose = measure_pose(
        models,
        (vectors[0], vectors[1]),
        point_sigma_px=(sigma[0], sigma[1]),
        min_plane_angle_deg=params.min_plane_angle_deg,
    )
    vec = _vec(pose.vector)
    origin = np.asarray(params.origin_um, dtype=float)
    ctx.log.vector(params.name, tuple(params.length_um * pose.vector), _vec(origin))
    ctx.log.scalar(f"{params.name}.uncertainty", pose.uncertainty_deg, "deg")
    for view in views:
        if view.camera is not None:
            ctx.log.line(view.camera, f"{params.name}_image_vector", np.array([view.from_px, view.to_px]))
    return MeasureOutputs(
        vector=vec,
        uncertainty_deg=pose.uncertainty_deg,
        plane_angle_deg=pose.plane_angle_deg,
        normals={n: _vec(pose.normals[n]) for n in names},
        image_vectors_px={n: (float(v[0]), float(v[1])) for n, v in zip(names, vectors, strict=True)},
    )


class PredictParams(Model):
    calibration: str = Field(description="The camera's name in the calibration file.")
    reference_um: float = Field(
        description="Stage position that focuses on the reference point (the sphere centre)."
    )
    distance_um: float = Field(gt=0, description="Distance of the point from the reference point, um.")
    vector: Vec3 | None = Field(None, description="Direction from the reference point to the point (M).")
    point_px: Pixel | None = Field(
        None, description="Or: the point's image, with the reference point's image in reference_px."
    )
    reference_px: Pixel | None = Field(None, description="The reference point's image (u, v), px.")
    side: Literal["far", "near"] = Field(
        "far", description="With point_px: the point lies behind (far) or in front of (near) the reference."
    )

    @model_validator(mode="after")
    def _one_way(self) -> PredictParams:
        if (self.vector is None) == (self.point_px is None):
            raise ValueError("give either vector, or point_px with reference_px")
        if self.point_px is not None and self.reference_px is None:
            raise ValueError("point_px needs reference_px (the reference point's image)")
        return self


class PredictOutputs(Model):
    focus_um: float = Field(description="Stage position that focuses on the point, um.")
    depth_um: float = Field(description="Its depth behind the reference point along the optical axis, um.")
    tilt_deg: float = Field(
        description="The angle between the line of sight and the direction from the reference point to the "
        "point: how obliquely a circle centred there and normal to that direction (a hole's rim on a "
        "sphere) is seen; its ellipse has b/a = cos(tilt)."
    )
    azimuth_deg: float = Field(
        description="The image direction of that direction, from +u towards +v (in micrometres): where a "
        "rim's minor axis lies."
    )


@step("predict_focus", params=PredictParams, outputs=PredictOutputs)
def predict_focus(ctx: StepContext, params: PredictParams) -> PredictOutputs:
    """Where a camera's focus stage must go to see a point at a known distance from one in focus.

    A stage reading is the depth a.(p - p_c) of the focal plane (larger is farther). Given the
    direction ``vector``, the point ``reference + distance * vector`` is in focus at
    ``reference_um + distance a.vector``. Given instead the point's image, its offset in the
    image plane is w (Eq. 1), and a point at ``distance`` from the reference lies
    ``sqrt(distance^2 - |w|^2)`` behind (``far``) or in front of (``near``) it: the hole, found in
    a blurred frame, on a sphere whose centre is in focus."""
    import numpy as np

    cam = camera_model(ctx, params.calibration)
    if params.vector is not None:
        v = np.asarray(params.vector, dtype=float)
        v = v / np.linalg.norm(v)
        depth = params.distance_um * float(cam.a @ v)
        across = (float(cam.n @ v), float(cam.o @ v))
    else:
        point = params.point_px or (0.0, 0.0)  # the validator made sure both are given
        w = cam.image_to_world(np.subtract(point, params.reference_px or (0.0, 0.0)))
        rho = float(np.linalg.norm(w))
        if rho > params.distance_um:
            raise MeasurementError(
                f"the point's image lies {rho:.1f} um from the reference's, farther than distance_um "
                f"{params.distance_um:g}: it cannot be on that sphere"
            )
        depth = math.sqrt(params.distance_um**2 - rho**2) * (1.0 if params.side == "far" else -1.0)
        kx, ky = cam.scale_um_per_px
        du, dv = np.subtract(point, params.reference_px or (0.0, 0.0))
        across = (float(kx * du), float(ky * dv))
    tilt = math.degrees(math.acos(min(abs(depth) / params.distance_um, 1.0)))
    return PredictOutputs(
        focus_um=params.reference_um + depth,
        depth_um=depth,
        tilt_deg=tilt,
        azimuth_deg=math.degrees(math.atan2(across[1], across[0])),
    )


def _vec(v: object) -> Vec3:
    x, y, z = (float(c) for c in v)  # type: ignore[attr-defined]
    return (x, y, z)


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(measure)
    register(predict_focus)
