"""``measure``: a 3-D direction from its image vectors in two calibrated cameras (Eqs. 1-5).

For the hole the image vector runs from the sphere centre's image to the hole centre's; for
the tube from the point nearer the tip to the one nearer the body. The result is oriented by
METHOD.md's convention from the images themselves, comes with the angle between the two
planes (a small one means an ill-conditioned measurement, which is refused) and a 1-sigma
uncertainty propagated from the points' uncertainties. The vector is drawn in ``/world``.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from microalign.engine import DeviceRef, StepContext, hookimpl, step
from microalign.engine.protocols import Camera
from microalign.plugins.steps.common import Model, Pixel, Vec3, camera_model


class View(Model):
    camera: Annotated[str, DeviceRef(Camera)] | None = Field(
        None, description="The camera device these points are on (the image vector is drawn on it)."
    )
    from_px: Pixel = Field(description="Image of the start point (u, v), px (the sphere centre, the tip-side point).")
    to_px: Pixel = Field(description="Image of the end point (u, v), px (the hole centre, the body-side point).")
    sigma_px: float | None = Field(
        None, ge=0, description="1-sigma error per coordinate of each point, px; default the step's."
    )


class MeasureParams(Model):
    cameras: dict[str, View] = Field(
        description="Exactly two cameras, by their names in the calibration file, each with its image vector."
    )
    name: str = Field("vector", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", description="Name in the record (/world/NAME).")
    sigma_px: float = Field(0.1, ge=0, description="Default 1-sigma point error per coordinate, px.")
    min_plane_angle_deg: float = Field(
        5.0, gt=0, lt=90, description="Refuse a measurement whose two planes are closer than this."
    )
    origin_um: Vec3 = Field((0.0, 0.0, 0.0), description="Where to draw the vector from in /world, um.")
    length_um: float = Field(300.0, gt=0, description="Length of the arrow drawn in /world, um.")

    @model_validator(mode="after")
    def _two(self) -> MeasureParams:
        if len(self.cameras) != 2:
            raise ValueError(f"measure needs exactly two cameras, got {len(self.cameras)}: {sorted(self.cameras)}")
        return self


class MeasureOutputs(Model):
    vector: Vec3 = Field(description="Unit direction in the manipulator frame, oriented by the sign convention.")
    uncertainty_deg: float = Field(description="1-sigma (RMS) angular uncertainty from the point errors, deg.")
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
    sigma = tuple(params.sigma_px if v.sigma_px is None else v.sigma_px for v in views)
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


def _vec(v: object) -> Vec3:
    x, y, z = (float(c) for c in v)  # type: ignore[attr-defined]
    return (x, y, z)


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(measure)
