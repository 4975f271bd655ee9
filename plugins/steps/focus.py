"""``focus``: autofocus a camera by moving its focus stage.

Each frame of the search is grabbed, logged (with the stage position) and scored by a focus
measure over a region; the search (plugins/vision/focus.py) scans coarsely, then closes in and
fits the peak. The stage is left at the best position found. Every frame and every point of the
focus curve go to the run's record.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field

from microalign.engine import DeviceRef, MeasurementError, StepContext, hookimpl, step
from microalign.engine.protocols import Camera, FocusStage
from microalign.plugins.steps.common import Model, Region, region_mask


class FocusParams(Model):
    camera: Annotated[str, DeviceRef(Camera)] = Field(description="The camera whose frames are scored.")
    stage: Annotated[str, DeviceRef(FocusStage)] = Field(description="The focus stage to move.")
    measure: Literal["tenengrad", "normalized_variance", "laplacian_variance", "brenner"] = Field(
        "tenengrad", description="Focus measure over the region."
    )
    center_um: float | None = Field(
        None, description="Centre of the search range, um; default: the stage's current position."
    )
    range_um: float = Field(120.0, gt=0, le=5000, description="Half-width of the search range, um.")
    tolerance_um: float = Field(
        0.35, gt=0, description="Stop narrowing when the bracket is this small, um (0.1 depth of field)."
    )
    max_frames: int = Field(12, ge=3, le=200, description="Most frames the search may take.")
    region: Region | None = Field(None, description="Where the measure looks; default: the whole frame.")
    smooth_px: float = Field(
        0.0, ge=0, le=10, description="Gaussian pre-smoothing (px, after binning) against noise."
    )
    binning: int = Field(
        1,
        ge=1,
        le=8,
        description="Average NxN pixels before the measure: N^2 times less work, but a flatter peak.",
    )
    require_converged: bool = Field(
        True, description="Fail when the peak is at the range's edge or the peak fit is rejected."
    )


class FocusOutputs(Model):
    best_um: float = Field(description="Stage position of best focus, um (the stage is left there).")
    frames: int = Field(description="Frames taken by the search.")
    converged: bool = Field(description="Whether the peak was found inside the range.")
    peak_fit: str = Field(description="How the peak was located from the focus curve.")
    curve_um: list[float] = Field(description="Stage positions of the frames, in the order taken, um.")
    curve_value: list[float] = Field(description="Focus measure of each frame.")


@step("focus", params=FocusParams, outputs=FocusOutputs)
def focus(ctx: StepContext, params: FocusParams) -> FocusOutputs:
    """Autofocus: search the stage range for the sharpest frame and leave the stage there."""
    import cv2
    import numpy as np

    from microalign.plugins.vision.focus import focus_measure, search_focus

    camera = ctx.device(params.camera, Camera)
    stage = ctx.device(params.stage, FocusStage)
    width, height = camera.image_size_px()
    mask = region_mask(params.region, (height, width))
    b = params.binning
    if mask is not None and b > 1:
        mask = (
            cv2.resize(mask.astype(np.uint8), (width // b, height // b), interpolation=cv2.INTER_NEAREST) > 0
        )
    name = f"{ctx.step.id}.{params.measure}"

    def measure_at(position_um: float) -> float:
        ctx.check_cancelled()
        stage.move_to(position_um)
        frame = camera.grab()
        at = stage.position_um()
        ctx.log.image(params.camera, frame.image, {**frame.meta, "focus_um": at})
        image: Any = frame.image
        if b > 1:
            image = cv2.resize(image, (width // b, height // b), interpolation=cv2.INTER_AREA)
        value = focus_measure(image, params.measure, mask=mask, smooth_px=params.smooth_px)
        ctx.log.scalar(name, value)
        return value

    center = stage.position_um() if params.center_um is None else params.center_um
    result = search_focus(
        measure_at,
        center,
        params.range_um,
        tolerance_um=params.tolerance_um,
        max_frames=params.max_frames,
        limits_um=stage.limits_um(),
    )
    stage.move_to(result.best_um)
    samples = result.samples
    ctx.log.text(
        f"{ctx.step.id}: best focus {result.best_um:.3f} um after {len(samples)} frames ({result.peak_fit})"
        + ("" if result.converged else f"; not converged: {result.message}"),
        "info" if result.converged else "warning",
    )
    if params.require_converged and not result.converged:
        raise MeasurementError(
            f"focus on {params.camera!r} over {center - params.range_um:.1f}..{center + params.range_um:.1f} um "
            f"did not converge: {result.message}"
        )
    return FocusOutputs(
        best_um=result.best_um,
        frames=len(samples),
        converged=result.converged,
        peak_fit=result.peak_fit,
        curve_um=[s.position_um for s in samples],
        curve_value=[s.value for s in samples],
    )


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(focus)
