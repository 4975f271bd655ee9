"""``select``: feature points on a camera's image, found by a detector or given by hand.

Detectors (plugins/vision):

- ``sphere_edge``: sub-pixel points on the sphere's silhouette (the outer side of its dark
  refraction band), from one frame focused on the equator;
- ``hole_position``: the hole's rough centre (within ten pixels or so) in one frame at
  ``center_um``, even 60 um out of focus: the largest compact dark blob in the region;
- ``hole``: sub-pixel points on the hole's rim line, from a focus stack around the current
  stage position (``stack_um`` offsets; the stage is put back afterwards);
- ``tube``: the centre of the tube's sharp stretch on its centreline, in each frame of a sweep
  of focus positions (``stack_um``); the points all lie on one fitted centreline and are
  ordered from the tip towards the body;
- ``manual``: the paper's way, points given in the recipe (``points``) or in a file
  (``points_file``: a JSON list of ``[u, v]`` pairs, or text with one ``u v`` pair per line).

Points are ``(u, v)`` pixels; what they belong to goes to the record with them.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import numpy as np
from pydantic import Field, model_validator

from microalign.engine import DeviceRef, MeasurementError, MicroalignError, StepContext, hookimpl, step
from microalign.engine.protocols import Camera, FocusStage
from microalign.plugins.steps.common import Model, Pixel, Region, put_back, scales

Detector = Literal["sphere_edge", "hole_position", "hole", "tube", "manual"]
DEFAULT_STACKS: dict[str, list[float]] = {
    "hole_position": [0.0],
    "hole": [-10.0, -5.0, 0.0, 5.0, 10.0],
    "tube": [0.0, 30.0, 60.0, 90.0],
}


class SelectParams(Model):
    camera: Annotated[str, DeviceRef(Camera)] = Field(description="The camera to grab from.")
    detector: Detector = Field(
        # from the Literal itself, so that a new detector cannot be left out
        description="How the points are found: "
        + ", ".join(get_args(Detector)[:-1])
        + f" or {get_args(Detector)[-1]}."
    )
    label: str | None = Field(None, description="What the points belong to (default: the detector).")
    calibration: str | None = Field(
        None, description="The camera's name in the calibration file (for its um/px scales)."
    )
    scale_um_per_px: Pixel | None = Field(None, description="(k_x, k_y) instead of the calibration's.")
    region: Region | None = Field(None, description="Where the detector looks.")
    stage: Annotated[str, DeviceRef(FocusStage)] | None = Field(
        None,
        description="The camera's focus stage (hole_position, hole and tube: the stack is taken with it).",
    )
    center_um: float | None = Field(
        None, description="Stage position the stack's offsets are taken from; default: where the stage is."
    )
    stack_um: list[float] | None = Field(
        None,
        min_length=1,
        max_length=64,
        description="Stage offsets (um) from its current position for the stack; "
        "default [-10 .. 10 step 5] (hole; extended where the rim reaches past it), [0 .. 90 step 30] (tube).",
    )
    radius_um: float = Field(250.0, gt=0, description="sphere_edge: expected sphere radius.")
    hole_diameter_um: float = Field(20.0, gt=0, description="hole: expected hole diameter.")
    tube_diameter_um: float = Field(17.0, gt=0, description="tube: expected tube outer diameter.")
    points: list[Pixel] | None = Field(None, description="manual: the points (u, v), px.")
    points_file: str | None = Field(None, description="manual: file of points, relative to the recipe.")

    @model_validator(mode="after")
    def _check(self) -> SelectParams:
        if self.detector == "manual":
            if (self.points is None) == (self.points_file is None):
                raise ValueError("manual selection needs exactly one of points and points_file")
        elif self.points is not None or self.points_file is not None:
            raise ValueError(f"points and points_file are for detector manual, not {self.detector}")
        if self.detector in ("hole_position", "hole", "tube") and self.stage is None:
            raise ValueError(f"detector {self.detector} takes a focus stack: give stage")
        return self


class SelectOutputs(Model):
    points_px: list[Pixel] = Field(description="The points (u, v), px.")
    count: int = Field(description="How many points.")
    label: str = Field(description="What they belong to.")
    center_px: Pixel | None = Field(
        None, description="The detector's own centre estimate (sphere_edge, hole)."
    )
    first_px: Pixel | None = Field(None, description="tube: the point nearest the tip.")
    last_px: Pixel | None = Field(None, description="tube: the point farthest from the tip.")
    direction_px: Pixel | None = Field(
        None, description="tube: unit image direction from the tip to the body."
    )
    frames: int = Field(description="Frames grabbed.")


@step("select", params=SelectParams, outputs=SelectOutputs)
def select(ctx: StepContext, params: SelectParams) -> SelectOutputs:
    """Find feature points on an image (sphere edge, hole rim, tube centreline) or take them by hand."""
    label = params.label or params.detector
    if params.detector == "manual":
        pts = _manual_points(ctx, params)
        ctx.log.points(params.camera, label, np.asarray(pts))
        return SelectOutputs(points_px=pts, count=len(pts), label=label, frames=0)
    camera = ctx.device(params.camera, Camera)
    scale = scales(ctx, params.calibration, params.scale_um_per_px)
    try:
        if params.detector == "sphere_edge":
            return _sphere(ctx, params, camera, scale, label)
        stage = ctx.device(params.stage or "", FocusStage)
        centre = stage.position_um() if params.center_um is None else params.center_um
        stack = _Stack(ctx, params, camera, stage)
        stack.take([centre + off for off in params.stack_um or DEFAULT_STACKS[params.detector]])
        if params.detector == "hole_position":
            return _hole_position(ctx, params, stack.frames[0], scale, label)
        if params.detector == "hole":
            return _hole(ctx, params, stack, scale, label)
        return _tube(ctx, params, stack, scale, label)
    except MeasurementError as exc:
        _log_failure(ctx, params, label, exc)
        raise


def _log_failure(ctx: StepContext, params: SelectParams, label: str, exc: MeasurementError) -> None:
    """What a replay shows of a failed detection: over the frames the step logged, the region
    the detector searched (its box, the circle it kept to, the one it kept out of) and why."""
    region = params.region
    if region is not None:
        if region.box_px is not None:
            u0, v0, u1, v1 = region.box_px
            corners = [(u0, v0), (u1, v0), (u1, v1), (u0, v1), (u0, v0)]
            ctx.log.line(params.camera, f"{label}_searched_box", np.array(corners, dtype=float))
        if region.inside is not None:
            ctx.log.circle(
                params.camera, f"{label}_searched_inside", region.inside.center_px, region.inside.radius_px
            )
        if region.outside is not None:
            ctx.log.circle(
                params.camera, f"{label}_kept_out", region.outside.center_px, region.outside.radius_px
            )
    ctx.log.text(f"{ctx.step.id}: {params.detector} on {params.camera} found nothing: {exc}", "warning")


def _grab(ctx: StepContext, params: SelectParams, camera: Camera, meta: dict[str, Any] | None = None) -> Any:
    frame = camera.grab()
    ctx.log.image(params.camera, frame.image, {**frame.meta, **(meta or {})})
    return full_scale(frame.image, frame.meta.get("bit_depth"))


def full_scale(image: Any, bit_depth: Any) -> Any:
    """The frame in ``[0, 1]`` of the camera's own full scale: a 12-bit camera delivers
    ``uint16`` frames whose white is 4095, not 65535 (the detectors' contrast thresholds are
    fractions of full scale). Without a ``bit_depth`` the frame's type decides."""
    if (
        isinstance(bit_depth, int)
        and not isinstance(bit_depth, bool)
        and 8 < bit_depth < 16
        and getattr(image, "dtype", None) == np.uint16
    ):
        return image.astype(np.float32) / float(2**bit_depth - 1)
    return image


class _Stack:
    """Frames of one camera at several focus stage positions, in the order taken; the stage
    goes back to where it was after each batch."""

    def __init__(self, ctx: StepContext, params: SelectParams, camera: Camera, stage: FocusStage) -> None:
        self.ctx, self.params, self.camera, self.stage = ctx, params, camera, stage
        self.frames: list[Any] = []
        self.positions: list[float] = []

    def take(self, positions_um: list[float]) -> tuple[list[Any], list[float]]:
        """Grab a frame at each absolute position; the new frames and where they were taken."""
        home = self.stage.position_um()
        frames, at = [], []
        with put_back(lambda: self.stage.move_to(home)):
            for z in positions_um:
                self.ctx.check_cancelled()
                self.stage.move_to(z)
                reading = self.stage.position_um()
                frames.append(_grab(self.ctx, self.params, self.camera, {"focus_um": reading}))
                at.append(reading)
        self.frames += frames
        self.positions += at
        return frames, at

    def beyond(self, low: bool, high: bool, count: int) -> list[float]:
        """``count`` positions past the lowest and/or highest, at the stack's own spacing."""
        lo, hi = min(self.positions), max(self.positions)
        spacing = (hi - lo) / max(len(self.positions) - 1, 1) or 5.0
        out = [lo - spacing * k for k in range(1, count + 1)] if low else []
        return out + ([hi + spacing * k for k in range(1, count + 1)] if high else [])


def _straddled(ends: dict[float, str], found_at: list[float]) -> list[float]:
    """Focus positions midway between neighbouring frames that bracket the sharp stretch being in
    view: one with it at the tip's end and one with it past the roi's edge, or either of those
    next to a frame where it was found (and then as far on that frame's other side too, unless a
    frame was taken there). Positions are in um; frames of any other failure are not evidence
    either way and are skipped over."""
    kinds = sorted([(at, end) for at, end in ends.items()] + [(at, "found") for at in found_at])
    taken = [at for at, _ in kinds]
    out: list[float] = []
    for (a, ka), (b, kb) in itertools.pairwise(kinds):
        if ka == kb or b - a <= 0.5:
            continue
        out.append((a + b) / 2)
        if "found" in (ka, kb):  # the stretch was in view there: as likely on its other side
            found, other = (a, b) if ka == "found" else (b, a)
            mirror = 2 * found - (a + b) / 2
            if min(abs(mirror - t) for t in taken) > 0.5 * abs(other - found) - 1e-9:
                out.append(mirror)
    return sorted(set(out))


def _circle(c: Any) -> tuple[tuple[float, float], float] | None:
    return None if c is None else ((float(c.center_px[0]), float(c.center_px[1])), float(c.radius_px))


def _sphere(
    ctx: StepContext, params: SelectParams, camera: Camera, scale: Pixel, label: str
) -> SelectOutputs:
    from microalign.plugins.vision.sphere import find_sphere_edge

    image = _grab(ctx, params, camera)
    box = params.region.box_px if params.region else None
    edge = find_sphere_edge(image, scale_um_per_px=scale, radius_um=params.radius_um, roi=box)
    ctx.log.points(params.camera, label, edge.points_px, radius_px=1.0)
    ctx.log.text(f"{ctx.step.id}: {len(edge.points_px)} silhouette points over {edge.arc_deg:.0f} deg of arc")
    return SelectOutputs(
        points_px=_pairs(edge.points_px),
        count=len(edge.points_px),
        label=label,
        center_px=edge.rough_center_px,
        frames=1,
    )


def _hole_position(
    ctx: StepContext, params: SelectParams, image: Any, scale: Pixel, label: str
) -> SelectOutputs:
    from microalign.plugins.vision.hole import locate_hole

    region = params.region
    (u, v), _ = locate_hole(
        image,
        scale_um_per_px=scale,
        hole_diameter_um=params.hole_diameter_um,
        roi=region.box_px if region else None,
        within=_circle(region.inside) if region else None,
    )
    ctx.log.points(params.camera, label, np.array([[u, v]]), radius_px=6.0)
    return SelectOutputs(points_px=[(u, v)], count=1, label=label, center_px=(u, v), frames=1)


def _hole(ctx: StepContext, params: SelectParams, stack: _Stack, scale: Pixel, label: str) -> SelectOutputs:
    from microalign.plugins.vision.hole import find_hole_rim

    region = params.region

    def detect(rough: Pixel | None) -> Any:
        return find_hole_rim(
            stack.frames,
            scale_um_per_px=scale,
            hole_diameter_um=params.hole_diameter_um,
            rough_center_px=rough,
            roi=region.box_px if region else None,
            within=_circle(region.inside) if region else None,
        )

    rim = detect(None)
    # The rim spans its own depth: when many of its points are sharpest in the stack's first or
    # last frame, it goes on beyond that end. Extend the stack there (twice at most) and redo.
    for _ in range(2):
        order = np.argsort(stack.positions)
        low = bool(np.mean(rim.frame_index == order[0]) > 0.3)
        high = bool(np.mean(rim.frame_index == order[-1]) > 0.3)
        if not (low or high):
            break
        stack.take(stack.beyond(low, high, 2))
        ctx.log.text(
            f"{ctx.step.id}: the rim reaches past the stack; {len(stack.frames)} frames now", "debug"
        )
        rim = detect(rim.center_px)
    ctx.log.points(params.camera, label, rim.points_px, radius_px=1.0)
    ctx.log.ellipse(params.camera, f"{label}_detected", rim.center_px, rim.half_axes_px, rim.angle_deg)
    ctx.log.text(f"{ctx.step.id}: {len(rim.points_px)} rim points from {len(stack.frames)} frames")
    return SelectOutputs(
        points_px=_pairs(rim.points_px),
        count=len(rim.points_px),
        label=label,
        center_px=rim.center_px,
        frames=len(stack.frames),
    )


def _tube(ctx: StepContext, params: SelectParams, stack: _Stack, scale: Pixel, label: str) -> SelectOutputs:
    from microalign.plugins.vision.fit import fit_line
    from microalign.plugins.vision.tube import StretchOutOfView, find_tube

    region = params.region
    hint = None
    if region is not None and region.outside is not None:
        # The tube hangs away from the sphere: its body lies away from the disc it is kept out of.
        h, w = stack.frames[0].shape[:2]
        away = np.array([(w - 1) / 2, (h - 1) / 2]) - np.array(region.outside.center_px)
        hint = (float(away[0]), float(away[1]))
    found, failures, found_at = [], [], []
    ends: dict[float, str] = {}  # where the sharp stretch was out of view, and at which end

    def detect(image: Any, at: float) -> None:
        try:
            found.append(
                find_tube(
                    image,
                    scale_um_per_px=scale,
                    outer_diameter_um=params.tube_diameter_um,
                    roi=region.box_px if region else None,
                    exclude_circle=_circle(region.outside) if region else None,
                    direction_hint=hint,
                )
            )
            found_at.append(at)
        except StretchOutOfView as exc:
            ends[at] = exc.end
            failures.append(f"{at:.1f} um: {exc}")
        except MeasurementError as exc:
            failures.append(f"{at:.1f} um: {exc}")

    for image, at in zip(stack.frames, stack.positions, strict=True):
        ctx.check_cancelled()  # a safe point per frame searched (a pause holds here)
        detect(image, at)
    # Too few frames with a sharp stretch in view. A field that shows little of the tube has the
    # stretch in view over a short range of focus, which the sweep's steps may straddle: between
    # a frame where it was at the tip's end and the next where it was past the roi's edge, it was
    # in view, so look there (three times at most). Without such evidence, sweep on beyond both
    # ends (twice at most).
    looks, extensions = 3, 2
    while len(found) < 2:
        # (never twice at one focus: a frame that failed otherwise is no evidence, but was taken)
        fresh = [z for z in _straddled(ends, found_at) if min(abs(z - p) for p in stack.positions) > 0.5]
        between = fresh[:3] if looks else []
        if between:
            looks -= 1
            why = "the sharp stretch lies between two frames of the sweep; looking there"
        elif extensions:
            extensions -= 1
            between = stack.beyond(True, True, 1)
            why = f"the sweep found the tube sharp in {len(found)} frames; sweeping on"
        else:
            break
        for image, at in zip(*stack.take(between), strict=True):
            detect(image, at)
        ctx.log.text(f"{ctx.step.id}: {why}", "debug")
    if len(found) < 2:
        raise MeasurementError(
            f"tube: a sharp stretch was found in {len(found)} of {len(stack.frames)} frames, two are needed "
            "(" + "; ".join(failures) + ")"
        )
    for f in failures:
        ctx.log.text(f"{ctx.step.id}: no sharp stretch at {f}", "debug")
    # One centreline for all frames: every sharp-stretch centre is moved onto it.
    # Blurred rows' midpoints are 10-100 times less precise than the sharp ones: weight them.
    mids = np.concatenate([t.midpoints_px for t in found])
    sigma = np.concatenate([t.midpoint_sigma_px for t in found])
    line = fit_line(mids * np.array(scale), weights=1.0 / np.maximum(sigma, 1e-3) ** 2)
    p0 = np.array(line.point)
    d = np.array(line.direction)
    heading = np.mean([t.direction_px for t in found], axis=0) * np.array(scale)
    if d @ heading < 0:
        d = -d
    along = np.array([(np.array(t.point_px) * np.array(scale) - p0) @ d for t in found])
    order = np.argsort(along)
    on_line = [(p0 + along[i] * d) / np.array(scale) for i in order]
    pts = _pairs(np.array(on_line))
    d_px = d / np.array(scale)
    d_px /= np.linalg.norm(d_px)
    ctx.log.points(params.camera, label, np.array(on_line), radius_px=3.0)
    ctx.log.line(params.camera, f"{label}_centreline", np.array([on_line[0], on_line[-1]]))
    return SelectOutputs(
        points_px=pts,
        count=len(pts),
        label=label,
        first_px=pts[0],
        last_px=pts[-1],
        direction_px=(float(d_px[0]), float(d_px[1])),
        frames=len(stack.frames),
    )


def _pairs(a: Any) -> list[Pixel]:
    return [(float(u), float(v)) for u, v in np.asarray(a, dtype=float)]


def _manual_points(ctx: StepContext, params: SelectParams) -> list[Pixel]:
    if params.points is not None:
        return list(params.points)
    path = ctx.recipe_dir / (params.points_file or "")
    return read_points_file(path)


def read_points_file(path: Path) -> list[Pixel]:
    """Points from a JSON list of ``[u, v]`` or a text file of ``u v`` lines (``#`` comments)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise MicroalignError(f"points file {path}: cannot read it ({exc.strerror})") from None
    if text.lstrip().startswith("["):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MicroalignError(f"{path}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}") from None
        rows = [(i + 1, item) for i, item in enumerate(data)] if isinstance(data, list) else [(1, data)]
    else:
        rows = [
            (n, line.split("#")[0].replace(",", " ").split())
            for n, line in enumerate(text.splitlines(), 1)
            if line.split("#")[0].strip()
        ]
    pts: list[Pixel] = []
    for n, item in rows:
        try:
            u, v = (float(x) for x in item)
        except (TypeError, ValueError):
            raise MicroalignError(f"{path}:{n}: expected a point as two numbers u v, got {item!r}") from None
        if not (np.isfinite(u) and np.isfinite(v)):
            raise MicroalignError(f"{path}:{n}: point ({u}, {v}) is not finite")
        pts.append((u, v))
    if not pts:
        raise MicroalignError(f"points file {path} holds no points")
    return pts


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(select)
