"""General-purpose steps every recipe can use: ``message``, ``wait``, ``grab``, ``move`` and
``confirm``."""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

from microalign.engine import DeviceRef, LimitError, RunAborted, StepContext, hookimpl, step
from microalign.engine.protocols import Camera, Manipulator

Vec3 = tuple[float, float, float]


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


class MoveParams(_Model):
    manipulator: Annotated[str, DeviceRef(Manipulator)] = Field(description="The manipulator to move.")
    to: Vec3 | None = Field(None, description="Absolute target (um, manipulator frame).")
    by: Vec3 | None = Field(None, description="Relative displacement (um).")
    along: Vec3 | None = Field(
        None, description="Direction to move along (normalised here); the distance is distance_um."
    )
    distance_um: float | None = Field(
        None, description="How far to move along 'along' (um; negative: backwards)."
    )

    @model_validator(mode="after")
    def _one_target(self) -> MoveParams:
        given = [k for k in ("to", "by", "along") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of to, by or along (got {', '.join(given) or 'none'})")
        if (self.along is None) != (self.distance_um is None):
            raise ValueError("along and distance_um go together")
        if self.along is not None and math.hypot(*self.along) == 0:
            raise ValueError("along is the zero vector: it has no direction")
        return self


class MoveOutputs(_Model):
    position_um: Vec3 = Field(description="The position read back after the move (um).")
    moved_um: float = Field(description="Distance between the positions before and after (um).")


@step("move", params=MoveParams, outputs=MoveOutputs)
def move(ctx: StepContext, params: MoveParams) -> MoveOutputs:
    """Move a manipulator to a position, by a displacement, or along a direction; the target is
    checked against the manipulator's limits before anything moves."""
    dev = ctx.device(params.manipulator, Manipulator)
    start = dev.position_um()
    if params.to is not None:
        delta = (params.to[0] - start[0], params.to[1] - start[1], params.to[2] - start[2])
    elif params.along is not None and params.distance_um is not None:
        norm = math.hypot(*params.along)
        dx, dy, dz = (v / norm * params.distance_um for v in params.along)
        delta = (dx, dy, dz)
    else:
        delta = params.by or (0.0, 0.0, 0.0)
    target = (start[0] + delta[0], start[1] + delta[1], start[2] + delta[2])
    for axis, value, (lo, hi) in zip("xyz", target, dev.limits_um(), strict=True):
        if not lo <= value <= hi:
            raise LimitError(
                params.manipulator,
                "move",
                None,
                f"{axis} = {value:.2f} um is outside [{lo:g}, {hi:g}]; nothing moved",
            )
    dev.move_to(target)
    end = dev.position_um()
    moved = math.dist(start, end)
    ctx.log.text(
        f"{params.manipulator}: moved {moved:.2f} um to ({end[0]:.2f}, {end[1]:.2f}, {end[2]:.2f}) um"
    )
    ctx.log.scalar(f"{params.manipulator}/moved_um", moved, "um")
    return MoveOutputs(position_um=end, moved_um=moved)


class ConfirmParams(_Model):
    message: str = Field(
        min_length=1, description="What the operator is asked to check, e.g. 'tube clear of the sphere?'."
    )
    show_moves: bool = Field(
        True, description="Also show the moves the next steps will make (from the pre-flight plan)."
    )
    max_moves: int = Field(20, ge=0, le=10_000, description="Show at most this many moves (then a count).")


class ConfirmOutputs(_Model):
    answered_by: str = Field(description="Who said yes: terminal, --yes or dry run.")
    moves_shown: int = Field(description="How many of the coming moves were shown.")


@step("confirm", params=ConfirmParams, outputs=ConfirmOutputs, asks_operator=True)
def confirm(ctx: StepContext, params: ConfirmParams) -> ConfirmOutputs:
    """Ask the operator to confirm before the run goes on, showing the moves to come; no aborts
    the run. A dry run and --yes answer yes; a real run with no terminal and no --yes is refused
    before any device opens."""
    lines = [f"confirm: {params.message}"]
    moves = ctx.upcoming_moves() if params.show_moves else []
    if moves is None:
        lines.append("  (no pre-flight plan to show the moves from)")
        moves = []
    elif params.show_moves:
        lines.append(f"  the next steps will make {len(moves)} move{'s' if len(moves) != 1 else ''}:")
        for m in moves[: params.max_moves]:
            lines.append(f"    {m['step']:<20} {m['device']:<12} {m['command']:<10} {_target(m['target'])}")
        if len(moves) > params.max_moves:
            lines.append(f"    ... and {len(moves) - params.max_moves} more")
    for line in lines:
        ctx.log.text(line)
    answer = ctx.ask(params.message, lines)
    if not answer.yes:
        raise RunAborted(
            f"step {ctx.step.id!r}: the operator answered no ({answer.by}) to {params.message!r}"
        )
    return ConfirmOutputs(answered_by=answer.by, moves_shown=min(len(moves), params.max_moves))


def _target(value: object) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(f"{float(v):.4g}" for v in value) + "]"
    return f"{float(value):.4g}" if isinstance(value, (int, float)) else str(value)


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(message)
    register(wait)
    register(grab)
    register(move)
    register(confirm)
