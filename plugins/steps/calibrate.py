"""``calibrate``: the cameras calibrate themselves by watching the tube tip move.

The manipulator moves the tube tip through a pattern of known displacements (at least three
non-coplanar ones; by default the centre and corners of a box of +-30 um, 60 um above where the
tip starts), and goes back to where it started; each camera locates the tip, sub-pixel, in a frame focused on it. Per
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

from microalign.engine import DeviceRef, MeasurementError, MicroalignError, StepContext, hookimpl, step
from microalign.engine.protocols import Camera, FocusStage, Manipulator
from microalign.plugins.steps.common import Model, Region, Vec3, camera_model, put_back, scales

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
        30.0,
        gt=0,
        le=500,
        description="Size of the pattern: the centre and the corners of a box of +-step.",
    )
    origin_um: Vec3 = Field(
        (0.0, 0.0, 60.0),
        description="Centre of the pattern, from where the tip is at the start, um; lifted by default so "
        "that the tip stays clear of the sphere's silhouette in the images.",
    )
    moves_um: list[Vec3] | None = Field(
        None, min_length=4, description="Explicit positions from the origin instead of the pattern, um."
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
    """The centre and the eight corners of a box of +-step: nine positions, far from coplanar."""
    s = step_um
    corners = [(x, y, z) for z in (-s, s) for y in (-s, s) for x in (-s, s)]
    return [(0.0, 0.0, 0.0), *corners]


@step("calibrate", params=CalibrateParams, outputs=CalibrateOutputs)
def calibrate(ctx: StepContext, params: CalibrateParams) -> CalibrateOutputs:
    """Calibrate the cameras from known moves of the tube tip; write a calibration file."""
    from microalign.plugins.calibration import (
        Calibration,
        CalibrationInfo,
        CameraUncertainty,
        save_calibration,
    )
    from microalign.plugins.geometry.calibrate import solve_camera

    manip = ctx.device(params.manipulator, Manipulator)
    rig = {name: _Rig(ctx, name, spec) for name, spec in params.cameras.items()}
    moves = [np.asarray(m, dtype=float) for m in (params.moves_um or pattern(params.step_um))]
    home = np.asarray(manip.position_um(), dtype=float)
    start = home + np.asarray(params.origin_um, dtype=float)
    results: dict[str, Any] = {}
    with put_back(lambda: manip.move_to(tuple(float(c) for c in home))):  # type: ignore[arg-type]
        manip.move_to(tuple(float(c) for c in start))  # type: ignore[arg-type]
        for r in rig.values():
            r.find_tip_focus(params.tip_search_um)
        for k in range(params.passes):
            seen: dict[str, list[tuple[float, float]]] = {n: [] for n in rig}
            where: dict[str, list[np.ndarray]] = {n: [] for n in rig}
            for m in moves:
                ctx.check_cancelled()
                manip.move_to(tuple(float(c) for c in start + m))  # type: ignore[arg-type]
                at = np.asarray(manip.position_um(), dtype=float)
                for name, r in rig.items():
                    try:
                        seen[name].append(r.tip_at(at - start, results.get(name)))
                    except MeasurementError as exc:  # that position is lost to this camera only
                        ctx.log.text(f"{ctx.step.id}: camera {name!r} at {_fmt(m)} um: {exc}", "warning")
                        continue
                    where[name].append(at)
            for name in rig:
                if len(seen[name]) < 5:
                    raise MeasurementError(
                        f"camera {name!r} located the tip at only {len(seen[name])} of {len(moves)} positions; "
                        "five are needed (a smaller step_um keeps the tip in view)"
                    )
                results[name] = solve_camera(
                    name, np.array(where[name]), np.array(seen[name]), point_sigma_px=params.point_sigma_px
                )
                ctx.log.points(rig[name].spec.camera, f"tip_pass{k + 1}", np.array(seen[name]), radius_px=2.0)
                ctx.log.scalar(f"calibration.{name}.rms_px", results[name].rms_px, "px")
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
    uncertainty = {
        n: CameraUncertainty(
            tuple(float(x) for x in r.axis_sigma_deg),  # type: ignore[arg-type]
            (float(r.scale_sigma_pct[0]), float(r.scale_sigma_pct[1])),
        )
        for n, r in results.items()
    }
    cal = Calibration(cameras={n: r.camera for n, r in results.items()}, made=made, uncertainty=uncertainty)
    save_calibration(cal, path)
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
        """The stage position focused on the tip. Along a sweep, the sharp stretch's distance
        from the tip grows linearly with the focus; where that line reaches the tip is the
        tip's focus. A coarse sweep gives candidate lines (every pair of frames; a frame focused
        in front of the tip can show a stretch that is not there); four frames just behind a
        candidate's tip, where the tip itself is sharpest, confirm it and pin it down."""
        home = self.stage.position_um()
        z, s = self._sweep([home + off for off in offsets])
        self.ctx.log.text(
            f"calibrate: camera {self.name!r}: sweep (focus um, stretch px from the tip): "
            + ", ".join(f"({a:.1f}, {b:.1f})" for a, b in zip(z, s, strict=True)),
            "debug",
        )
        for guess in _candidate_tips(np.array(s), np.array(z)):
            z2, s2 = self._sweep([guess + d for d in (3.0, 6.0, 9.0, 12.0)])
            if len(z2) >= 2:
                slope, intercept = _robust_line(np.array(s2), np.array(z2))
                self.tip_focus_um = float(intercept)
                self.ctx.log.text(
                    f"calibrate: camera {self.name!r}: tip in focus at {self.tip_focus_um:.2f} um "
                    f"({len(z2)} frames behind it, {slope:.3f} um of focus per px along the tube)"
                )
                return
        raise MeasurementError(
            f"camera {self.name!r}: the tip's focus was not found: the sweep "
            f"{home + offsets[0]:.0f}..{home + offsets[-1]:.0f} um saw the tube's sharp stretch and its tip in "
            f"{len(z)} of {len(offsets)} frames, and no line through them led to the tip (move tip_search_um)"
        )

    def _sweep(self, positions: list[float]) -> tuple[list[float], list[float]]:
        """Stage positions where a sharp stretch and the tip were seen, and the stretch's
        signed distance (px) from the tip along the tube."""
        from microalign.plugins.vision.tube import find_tube

        z, s = [], []
        for at in positions:
            self.ctx.check_cancelled()
            image = self.grab(at)
            try:
                obs = find_tube(image, **self._kw(image))
            except MeasurementError:
                continue
            if obs.tip_px is None:
                continue
            z.append(at)
            s.append(float(np.subtract(obs.point_px, obs.tip_px) @ np.asarray(obs.direction_px)))
        return z, s

    def tip_at(self, moved_um: np.ndarray, last: Any) -> tuple[float, float]:
        """The tip's image after a move of ``moved_um`` from the start, focused where the best
        model so far puts it."""
        from microalign.plugins.vision.tip import locate_tip

        a = (last.camera if last is not None else self.prior).a
        image = self.grab(self.tip_focus_um + float(a @ moved_um))
        obs = locate_tip(image, **self._kw(image))
        return (float(obs.tip_px[0]), float(obs.tip_px[1]))


def _candidate_tips(s: np.ndarray, z: np.ndarray) -> list[float]:
    """Candidate tip focus positions from sweep frames: the intercept at zero distance of the
    line through each pair of frames, best supported first (frames within 2 um of the line),
    near-duplicates merged."""
    scored: list[tuple[int, float]] = []
    for i in range(len(s)):
        for j in range(i + 1, len(s)):
            if abs(s[j] - s[i]) < 5.0:
                continue
            slope = (z[j] - z[i]) / (s[j] - s[i])
            intercept = float(z[i] - slope * s[i])
            support = int(np.count_nonzero(np.abs(z - (slope * s + intercept)) <= 2.0))
            scored.append((support, intercept))
    out: list[float] = []
    for _, intercept in sorted(scored, key=lambda t: -t[0]):
        if all(abs(intercept - o) > 3.0 for o in out):
            out.append(intercept)
    return out


def _robust_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """``y = slope x + intercept`` by least squares, dropping the worst point while it lies more
    than 2 um and three times the others' typical residual off (a sweep frame that took some
    other structure for the tube's sharp stretch), down to three points."""
    keep = np.ones(len(x), dtype=bool)
    while True:
        slope, intercept = np.polyfit(x[keep], y[keep], 1)
        res = np.abs(y - (slope * x + intercept))
        worst = int(np.argmax(np.where(keep, res, -1.0)))
        others = np.median(res[keep & (np.arange(len(x)) != worst)]) if keep.sum() > 2 else 0.0
        if keep.sum() <= 3 or res[worst] <= max(2.0, 3 * others):
            return float(slope), float(intercept)
        keep[worst] = False


def _fmt(v: Any) -> str:
    return "(" + ", ".join(f"{float(c):g}" for c in v) + ")"


def _result(res: Any) -> CameraResult:
    rot = res.camera.rotation
    return CameraResult(
        rotation=tuple(tuple(float(x) for x in row) for row in rot),
        scale_um_per_px=(float(res.camera.scale_um_per_px[0]), float(res.camera.scale_um_per_px[1])),
        rms_px=float(res.rms_px),
        axis_sigma_deg=tuple(float(x) for x in res.axis_sigma_deg),
        scale_sigma_pct=(float(res.scale_sigma_pct[0]), float(res.scale_sigma_pct[1])),
        points=int(res.points),
    )


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(calibrate)
