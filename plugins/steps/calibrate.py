"""``calibrate``: the cameras calibrate themselves by watching the tube tip move.

The manipulator moves the tube tip through a pattern of known displacements (at least three
non-coplanar ones); each camera locates the tip, sub-pixel, in a frame focused on it. Per
camera, least squares on ``u = u0' + n.p / k_x``, ``v = v0' + o.p / k_y`` with ``[n o a]`` kept
a proper rotation gives the axes and the scales with their uncertainties
(plugins/geometry/calibrate.py). The result is written as a calibration file in the run's
folder, which later runs name with ``calibration:`` (or ``--set calibration=FILE``).

Focus: before the moves, each camera sweeps its stage through ``tip_search_um`` and finds
where the tube's sharp stretch reaches the tip (the stretch moves along the tube linearly with
the focus; the tip's focus is where that line meets the tip). After each move the stage goes to
where the current calibration (the recipe's, then the first pass's) says the tip now is, so
every frame sees the tip equally sharp and any bias of the tip locator is the same in all of
them, and cancels in the fit.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from microalign.engine import DeviceRef, StepContext, hookimpl, step
from microalign.engine.errors import MeasurementError, MicroalignError
from microalign.engine.protocols import Camera, FocusStage, Manipulator
from microalign.plugins.steps.common import Model, Region, Vec3, camera_model, scales

DEFAULT_SEARCH = [70.0 + 20.0 * k for k in range(12)]


class CalCamera(Model):
    camera: Annotated[str, DeviceRef(Camera)] = Field(description="The camera device.")
    stage: Annotated[str, DeviceRef(FocusStage)] = Field(description="Its focus stage.")
    region: Region | None = Field(
        None, description="Where the tube is looked for (outside the sphere's disc)."
    )


class CalibrateParams(Model):
    manipulator: Annotated[str, DeviceRef(Manipulator)] = Field(
        description="The manipulator holding the tube."
    )
    cameras: dict[str, CalCamera] = Field(
        min_length=1, description="By name in the calibration file to write: each camera and its focus stage."
    )
    step_um: float = Field(
        30.0, gt=0, le=500, description="Size of the pattern: moves of +-step in x and y, 0 and +2 step in z."
    )
    moves_um: list[Vec3] | None = Field(
        None, min_length=3, description="Explicit displacements from the start instead of the pattern, um."
    )
    tip_search_um: list[float] = Field(
        DEFAULT_SEARCH,
        min_length=2,
        description="Stage offsets (um) from each stage's position at the start, swept to find the tip's focus.",
    )
    passes: int = Field(
        2, ge=1, le=3, description="Passes over the pattern; each refocuses with the last result."
    )
    save_as: str = Field("calibration.yaml", description="File name of the calibration, in the run's folder.")
    point_sigma_px: float | None = Field(
        None, gt=0, description="Tip location error, px, for the uncertainties; default: from the residuals."
    )


class CameraResult(Model):
    rotation: tuple[Vec3, Vec3, Vec3] = Field(description="^M R_c as rows (columns n, o, a).")
    scale_um_per_px: tuple[float, float] = Field(description="(k_x, k_y), um/px.")
    rms_px: float = Field(description="RMS residual of the tip positions, px.")
    axis_sigma_deg: Vec3 = Field(description="1-sigma uncertainty of n, o, a, deg.")
    scale_sigma_pct: tuple[float, float] = Field(description="1-sigma uncertainty of k_x, k_y, %.")
    points: int = Field(description="Tip positions used.")


class CalibrateOutputs(Model):
    file: str = Field(description="The calibration file written (absolute path).")
    cameras: dict[str, CameraResult] = Field(description="Per camera, what was found.")
    moves: int = Field(description="Positions of the tip per pass.")
    frames: int = Field(description="Frames grabbed.")


def pattern(step_um: float) -> list[Vec3]:
    """The start, and the corners of a box: x and y +-step, z 0 and +2 step (away from the
    sphere below, so the tip never passes in front of it)."""
    s = step_um
    corners = [(x, y, z) for z in (0.0, 2 * s) for y in (-s, s) for x in (-s, s)]
    return [(0.0, 0.0, 0.0), *corners]


@step("calibrate", params=CalibrateParams, outputs=CalibrateOutputs)
def calibrate(ctx: StepContext, params: CalibrateParams) -> CalibrateOutputs:
    """Calibrate the cameras from known moves of the tube tip; write a calibration file."""
    from microalign.plugins.calibration import Calibration, CalibrationInfo, save_calibration
    from microalign.plugins.geometry.calibrate import solve_camera

    manip = ctx.device(params.manipulator, Manipulator)
    rig = {name: _Rig(ctx, name, spec) for name, spec in params.cameras.items()}
    moves = [np.asarray(m, dtype=float) for m in (params.moves_um or pattern(params.step_um))]
    start = np.asarray(manip.position_um(), dtype=float)
    for r in rig.values():
        r.find_tip_focus(params.tip_search_um)
    frames = sum(r.frames for r in rig.values())
    results: dict[str, Any] = {}
    try:
        for k in range(params.passes):
            seen: dict[str, list[tuple[float, float]]] = {n: [] for n in rig}
            where: list[np.ndarray] = []
            for m in moves:
                ctx.check_cancelled()
                manip.move_to(tuple(float(c) for c in start + m))  # type: ignore[arg-type]
                at = np.asarray(manip.position_um(), dtype=float)
                where.append(at)
                for name, r in rig.items():
                    seen[name].append(r.tip_at(at - start, results.get(name)))
            for name in rig:
                results[name] = solve_camera(
                    name, np.array(where), np.array(seen[name]), point_sigma_px=params.point_sigma_px
                )
                ctx.log.points(rig[name].spec.camera, f"tip_pass{k + 1}", np.array(seen[name]), radius_px=2.0)
                ctx.log.scalar(f"calibration.{name}.rms_px", results[name].rms_px, "px")
    finally:
        manip.move_to(tuple(float(c) for c in start))  # type: ignore[arg-type]
    frames = sum(r.frames for r in rig.values())
    if ctx.run_dir is None:
        raise MicroalignError(f"step {ctx.step.id!r}: no run folder to write the calibration into")
    path = ctx.run_dir / params.save_as
    made = CalibrationInfo(
        when=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        how=(
            f"microalign calibrate: {len(moves)} tube-tip positions x {params.passes} passes "
            f"(step {params.step_um:g} um), step {ctx.step.id!r}"
        ),
        residuals_px={name: float(res.rms_px) for name, res in results.items()},
    )
    save_calibration(Calibration(cameras={n: r.camera for n, r in results.items()}, made=made), path)
    ctx.log.text(f"{ctx.step.id}: calibration written to {path}")
    return CalibrateOutputs(
        file=str(path),
        cameras={name: _result(res) for name, res in results.items()},
        moves=len(moves),
        frames=frames,
    )


class _Rig:
    """One camera during calibration: its devices, prior model and the tip's focus."""

    def __init__(self, ctx: StepContext, name: str, spec: CalCamera) -> None:
        self.ctx, self.name, self.spec = ctx, name, spec
        self.camera = ctx.device(spec.camera, Camera)
        self.stage = ctx.device(spec.stage, FocusStage)
        self.prior = camera_model(ctx, name)
        self.scale = scales(ctx, name, None)
        self.frames = 0
        self.tip_focus_um = 0.0
        self.hint: tuple[float, float] | None = None

    def grab(self, focus_um: float) -> Any:
        self.stage.move_to(focus_um)
        frame = self.camera.grab()
        self.frames += 1
        self.ctx.log.image(
            self.spec.camera, frame.image, {**frame.meta, "focus_um": self.stage.position_um()}
        )
        return frame.image

    def _kw(self, image: Any) -> dict[str, Any]:
        region = self.spec.region
        outside = region.outside if region else None
        if outside is not None and self.hint is None:
            h, w = image.shape[:2]
            away = np.array([(w - 1) / 2, (h - 1) / 2]) - np.array(outside.center_px)
            self.hint = (float(away[0]), float(away[1]))
        return {
            "scale_um_per_px": self.scale,
            "roi": region.box_px if region else None,
            "exclude_circle": None if outside is None else (outside.center_px, outside.radius_px),
            "direction_hint": self.hint,
        }

    def find_tip_focus(self, offsets: list[float]) -> None:
        """The stage position focused on the tip: along the sweep, the sharp stretch's
        distance from the tip grows linearly with the focus; where it is zero is the tip."""
        from microalign.plugins.vision.tube import find_tube

        home = self.stage.position_um()
        z, s = [], []
        for off in offsets:
            self.ctx.check_cancelled()
            image = self.grab(home + off)
            try:
                obs = find_tube(image, **self._kw(image))
            except MeasurementError:
                continue
            if obs.tip_px is None:
                continue
            z.append(home + off)
            s.append(float(np.hypot(*np.subtract(obs.point_px, obs.tip_px))))
        if len(z) < 2:
            raise MeasurementError(
                f"camera {self.name!r}: the tube's sharp stretch and its tip were seen in {len(z)} of "
                f"{len(offsets)} frames of the sweep {home + offsets[0]:.0f}..{home + offsets[-1]:.0f} um; "
                "two are needed to find the tip's focus (move tip_search_um)"
            )
        slope, intercept = np.polyfit(np.array(s), np.array(z), 1)
        self.tip_focus_um = float(intercept)
        self.ctx.log.text(
            f"calibrate: camera {self.name!r}: tip in focus at {self.tip_focus_um:.2f} um "
            f"({len(z)} sweep frames, {slope:.3f} um of focus per px along the tube)"
        )

    def tip_at(self, moved_um: np.ndarray, last: Any) -> tuple[float, float]:
        """The tip's image after a move of ``moved_um`` from the start, focused where the best
        model so far puts it."""
        from microalign.plugins.vision.tip import locate_tip

        a = (last.camera if last is not None else self.prior).a
        image = self.grab(self.tip_focus_um + float(a @ moved_um))
        obs = locate_tip(image, **self._kw(image))
        return (float(obs.tip_px[0]), float(obs.tip_px[1]))


def _result(res: Any) -> CameraResult:
    rot = res.camera.rotation
    return CameraResult(
        rotation=tuple(tuple(float(x) for x in row) for row in rot),  # type: ignore[arg-type]
        scale_um_per_px=(float(res.camera.scale_um_per_px[0]), float(res.camera.scale_um_per_px[1])),
        rms_px=float(res.rms_px),
        axis_sigma_deg=tuple(float(x) for x in res.axis_sigma_deg),  # type: ignore[arg-type]
        scale_sigma_pct=(float(res.scale_sigma_pct[0]), float(res.scale_sigma_pct[1])),
        points=int(res.points),
    )


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(calibrate)
