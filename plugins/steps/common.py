"""What the measurement steps share: the strict model base, image regions, the calibration.

A region says where in a frame a focus measure or a detector looks: a box, the inside of a
circle (the sphere's disc, say), the outside of one, or any combination (all must hold). A
step reads a camera's calibration from the recipe's ``calibration:`` file by the camera's name
in that file (``calibration: L``), loaded once per run and file version.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

from pydantic import BaseModel, ConfigDict, Field

from microalign.engine import MeasurementError, MicroalignError, RunAborted, StepContext, StepTimeout

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from microalign.plugins.calibration import Calibration
    from microalign.plugins.geometry.camera import CameraModel

__all__ = [
    "CircleArea",
    "Model",
    "Region",
    "camera_model",
    "load_calibration_cached",
    "put_back",
    "region_mask",
    "scales",
]

Pixel = tuple[float, float]
Vec3 = tuple[float, float, float]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class Model(BaseModel):
    """Strict, frozen base of every step's Params and Outputs."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class CircleArea(Model):
    """A circle on the image, in pixels."""

    center_px: Pixel = Field(description="Centre (u, v), px.")
    radius_px: float = Field(gt=0, description="Radius, px.")


class Region(Model):
    """Where to look in a frame; every part given must hold."""

    box_px: tuple[int, int, int, int] | None = Field(
        None, description="(u0, v0, u1, v1): a half-open pixel box."
    )
    inside: CircleArea | None = Field(None, description="Only inside this circle (the sphere's disc, say).")
    outside: CircleArea | None = Field(None, description="Only outside this circle.")


def region_mask(region: Region | None, shape: tuple[int, ...]) -> NDArray[np.bool_] | None:
    """The pixels of an ``(H, W)`` frame a region selects, or ``None`` for the whole frame;
    :class:`MeasurementError` if it selects nothing."""
    if region is None or (region.box_px is None and region.inside is None and region.outside is None):
        return None
    import numpy as np

    h, w = shape[:2]
    mask = np.ones((h, w), dtype=bool)
    if region.box_px is not None:
        u0, v0, u1, v1 = region.box_px
        box = np.zeros_like(mask)
        box[max(v0, 0) : max(v1, 0), max(u0, 0) : max(u1, 0)] = True
        mask &= box
    vv, uu = np.ogrid[:h, :w]
    for circle, keep_inside in ((region.inside, True), (region.outside, False)):
        if circle is not None:
            (cu, cv), r = circle.center_px, circle.radius_px
            within = (uu - cu) ** 2 + (vv - cv) ** 2 <= r * r
            mask &= within if keep_inside else ~within
    if not mask.any():
        raise MeasurementError(
            f"the region {region.model_dump(exclude_none=True)} selects no pixel of the frame"
        )
    return mask


@contextmanager
def put_back(move_back: Callable[[], None]) -> Iterator[None]:
    """Run the block, then ``move_back()`` (a stage to where it was) however the block ends,
    except when the run is being aborted or timed out: then motion stops where it is, and the
    engine stops every device."""
    try:
        yield
    except (RunAborted, StepTimeout, KeyboardInterrupt):
        raise
    except BaseException:
        move_back()
        raise
    move_back()


_warned: set[tuple[Path, int]] = set()


@lru_cache(maxsize=8)
def _load(path: Path, mtime_ns: int, as_written: bool) -> Calibration:
    from microalign.plugins.calibration import load_calibration

    return load_calibration(path, as_written=as_written)


def load_calibration_cached(ctx: StepContext, *, as_written: bool = False) -> Calibration:
    """The recipe's calibration file, loaded (and checked) once per file version; with
    ``as_written`` its rotations are used exactly as written (see load_calibration)."""
    path = ctx.calibration_path
    if path is None:
        raise MicroalignError(
            f"step {ctx.step.id!r} needs the cameras' calibration: give the recipe a top-level "
            "`calibration: paper` (the paper's, shipped) or `calibration: ./FILE`"
        )
    version = (path, path.stat().st_mtime_ns)
    cal = _load(*version, as_written)
    if version not in _warned:  # once per process and file version, not at every step
        _warned.add(version)
        for warning in cal.warnings:
            ctx.log.text(f"{path.name}: {warning}", "warning")
    return cal


def camera_model(ctx: StepContext, name: str, *, as_written: bool = False) -> CameraModel:
    """The calibrated model of camera ``name`` (its key in the calibration file)."""
    cal = load_calibration_cached(ctx, as_written=as_written)
    try:
        return cal.cameras[name]
    except KeyError:
        known = ", ".join(sorted(cal.cameras)) or "none"
        raise MicroalignError(
            f"step {ctx.step.id!r}: the calibration file {ctx.calibration_path} has no camera {name!r} "
            f"(it has: {known})"
        ) from None


def scales(ctx: StepContext, calibration: str | None, given: Pixel | None) -> Pixel:
    """``(k_x, k_y)`` um/px: given in the step, or from camera ``calibration`` of the file."""
    if given is not None:
        return given
    if calibration is None:
        raise MicroalignError(
            f"step {ctx.step.id!r}: give `calibration:` (the camera's name in the calibration file) "
            "or `scale_um_per_px:` so that image points can be put in micrometres"
        )
    kx, ky = camera_model(ctx, calibration).scale_um_per_px
    return (float(kx), float(ky))
