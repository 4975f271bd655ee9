"""``example.sharpness``: how sharp a camera's image is inside a box, by two focus measures.

- Tenengrad: the mean squared Sobel gradient magnitude, high where edges are sharp.
- Normalised variance: the grey-level variance over the mean, which does not grow with the
  light's brightness as the variance itself does.

Both are computed here with numpy alone: a plugin reaches the engine through its public names
(``microalign.engine``, ``microalign.engine.protocols``) and does not lean on another plugin's
internals (the project's own focus measures live in ``microalign.plugins.vision``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any

from microalign.engine import DeviceRef, MeasurementError, StepContext, step
from microalign.engine.protocols import Camera
from pydantic import BaseModel, ConfigDict, Field, model_validator

from microalign_example.light import Light

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

__all__ = ["SharpnessOutputs", "SharpnessParams", "normalized_variance", "sharpness", "tenengrad"]

Box = tuple[int, int, int, int]


class _Model(BaseModel):
    """Strict: an unknown or misspelled key, a wrong type or a NaN is refused when the recipe is
    validated, before any device opens."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SharpnessParams(_Model):
    camera: Annotated[str, DeviceRef(Camera)] = Field(description="The camera to grab from.")
    box_px: Box | None = Field(
        None, description="(u0, v0, u1, v1): the half-open pixel box to score; default: the whole frame."
    )
    light: Annotated[str | None, DeviceRef(Light)] = Field(
        None, description="A light whose intensity to report (and to set, with light_pct)."
    )
    light_pct: float | None = Field(
        None, ge=0, le=100, description="Set the light to this intensity before grabbing, percent."
    )
    min_tenengrad: float | None = Field(
        None, ge=0, description="Fail when the Tenengrad is below this: out of focus, or nothing in the box."
    )

    @model_validator(mode="after")
    def _check(self) -> SharpnessParams:
        if self.box_px is not None:
            u0, v0, u1, v1 = self.box_px
            if u1 - u0 < 3 or v1 - v0 < 3:
                raise ValueError(f"box_px {list(self.box_px)} must span at least 3 x 3 px")
        if self.light_pct is not None and self.light is None:
            raise ValueError("light_pct needs a light to set")
        return self


class SharpnessOutputs(_Model):
    tenengrad: float = Field(description="Mean squared Sobel gradient magnitude in the box, (grey/px)^2.")
    normalized_variance: float = Field(description="Grey-level variance over the mean in the box, grey.")
    mean_grey: float = Field(description="Mean grey level in the box.")
    box_px: Box = Field(description="The box scored, (u0, v0, u1, v1), clipped to the frame.")
    light_pct: float | None = Field(description="The light's intensity read back, percent; null without one.")


def tenengrad(image: NDArray[np.float64]) -> float:
    """Mean of ``gx^2 + gy^2`` (3x3 Sobel) over the pixels that have all eight neighbours."""
    import numpy as np

    a = image
    gx = (a[:-2, 2:] + 2 * a[1:-1, 2:] + a[2:, 2:]) - (a[:-2, :-2] + 2 * a[1:-1, :-2] + a[2:, :-2])
    gy = (a[2:, :-2] + 2 * a[2:, 1:-1] + a[2:, 2:]) - (a[:-2, :-2] + 2 * a[:-2, 1:-1] + a[:-2, 2:])
    return float(np.mean(gx * gx + gy * gy))


def normalized_variance(image: NDArray[np.float64]) -> float:
    """Variance over mean; :class:`MeasurementError` on a black image, where it is undefined."""
    mean = float(image.mean())
    if mean <= 0:
        raise MeasurementError("the box is black: its normalised variance is undefined")
    return float(image.var()) / mean


def _outline(u0: int, v0: int, u1: int, v1: int) -> list[tuple[float, float]]:
    """The closed outline of a half-open pixel box, on the pixels' edges (centres are integers)."""
    left, top, right, bottom = u0 - 0.5, v0 - 0.5, u1 - 0.5, v1 - 0.5
    return [(left, top), (right, top), (right, bottom), (left, bottom), (left, top)]


@step("example.sharpness", params=SharpnessParams, outputs=SharpnessOutputs)
def sharpness(ctx: StepContext, params: SharpnessParams) -> SharpnessOutputs:
    """Grab a frame and score its sharpness inside a box (Tenengrad, normalised variance)."""
    import numpy as np  # here, not at the top: `microalign validate` and `plugins` never pay for it

    camera = ctx.device(params.camera, Camera)
    light = None if params.light is None else ctx.device(params.light, Light)
    if light is not None and params.light_pct is not None:
        light.set_intensity_pct(params.light_pct)
    ctx.check_cancelled()  # the grab may be slow; give an abort or a timeout its chance first
    frame = camera.grab()
    image: Any = frame.image
    height, width = image.shape[:2]
    u0, v0, u1, v1 = params.box_px or (0, 0, width, height)
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width), min(v1, height)
    if u1 - u0 < 3 or v1 - v0 < 3:
        raise MeasurementError(
            f"box_px {params.box_px} leaves less than 3 x 3 px of the {width} x {height} px frame"
        )
    region = np.asarray(image[v0:v1, u0:u1], dtype=np.float64)
    ten, nvar, mean = tenengrad(region), normalized_variance(region), float(region.mean())

    ctx.log.image(params.camera, image, frame.meta)
    ctx.log.line(params.camera, f"{ctx.step.id}.box", _outline(u0, v0, u1, v1))
    ctx.log.scalar(f"{ctx.step.id}.tenengrad", ten)
    ctx.log.scalar(f"{ctx.step.id}.normalized_variance", nvar)
    level = None if light is None else light.intensity_pct()
    if level is not None:
        ctx.log.scalar(f"{params.light}.intensity_pct", level)
    ctx.log.text(f"{ctx.step.id}: Tenengrad {ten:.1f}, normalised variance {nvar:.3f} in {[u0, v0, u1, v1]}")

    if params.min_tenengrad is not None and ten < params.min_tenengrad:
        raise MeasurementError(
            f"Tenengrad {ten:.1f} in box_px {[u0, v0, u1, v1]} is below min_tenengrad "
            f"{params.min_tenengrad}: out of focus, or nothing sharp in the box"
        )
    return SharpnessOutputs(
        tenengrad=ten, normalized_variance=nvar, mean_grey=mean, box_px=(u0, v0, u1, v1), light_pct=level
    )
