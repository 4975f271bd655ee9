"""General-purpose steps every recipe can use: ``message``, ``wait`` and ``grab``."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from microalign.engine import DeviceRef, StepContext, hookimpl, step
from microalign.engine.protocols import Camera


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MessageParams(_Model):
    text: str = Field(description="The line to write to the run's log (may hold ${...}).")
    level: str = Field("info", pattern="^(debug|info|warning|error)$", description="Log level.")


class MessageOutputs(_Model):
    text: str = Field(description="The line as written, references filled in.")


@step("message", params=MessageParams, outputs=MessageOutputs)
def message(ctx: StepContext, params: MessageParams) -> MessageOutputs:
    """Write a line to the run's log."""
    ctx.log.text(params.text, params.level)
    return MessageOutputs(text=params.text)


class WaitParams(_Model):
    duration_s: float = Field(ge=0, le=86_400, description="How long to wait, in seconds.")


class WaitOutputs(_Model):
    waited_s: float = Field(description="Time waited on the run's clock, in seconds.")


@step("wait", params=WaitParams, outputs=WaitOutputs)
def wait(ctx: StepContext, params: WaitParams) -> WaitOutputs:
    """Wait (settling, thermal drift); aborts promptly when the run is aborted."""
    start = ctx.clock.monotonic()
    left = params.duration_s
    while left > 0:
        ctx.check_cancelled()
        ctx.clock.sleep(min(left, 0.1))
        left = params.duration_s - (ctx.clock.monotonic() - start)
    return WaitOutputs(waited_s=ctx.clock.monotonic() - start)


class GrabParams(_Model):
    camera: Annotated[str, DeviceRef(Camera)] = Field(description="The camera to grab from.")


class GrabOutputs(_Model):
    width_px: int = Field(description="Frame width.")
    height_px: int = Field(description="Frame height.")
    mean: float = Field(description="Mean grey level of the frame.")


@step("grab", params=GrabParams, outputs=GrabOutputs)
def grab(ctx: StepContext, params: GrabParams) -> GrabOutputs:
    """Grab one frame from a camera and log it (a snapshot for the record)."""
    frame = ctx.device(params.camera, Camera).grab()
    ctx.log.image(params.camera, frame.image, frame.meta)
    height, width = frame.image.shape[:2]
    return GrabOutputs(width_px=int(width), height_px=int(height), mean=float(frame.image.mean()))


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(message)
    register(wait)
    register(grab)
