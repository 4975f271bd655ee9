"""Accuracy and speed of the measurement pipeline on seeded scenes of the simulated bench.

Scenes (the pipeline issue): hole and tube directions drawn uniformly within 15 deg of z, their
initial misalignment between 3 and 10 deg, a noise seed each; scene k of a given master seed is
always the same, so the worst case can be replayed with the seed and directions printed. Each
scene runs ``recipes/align_tube_to_hole.yaml`` (recording off, so that the accuracy loop is not
dominated by disk), and is judged against the bench's ground truth in ``summary.json``:

- pose error: the angle between the measured and the true hole vector (first measurement) and
  between the measured and the true tube vector;
- ``align_residual_true_deg``: the true angle between hole and tube at the end of the run.

``dryrun_align_s`` is one whole ``microalign run --dry-run`` of the recipe in a fresh process,
recording included, wall time. Autofocus: the ``focus`` step's search from starts up to 100 um
off the equator, frames taken and error in depths of field, on the bench's L camera.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from bench_scratch import scratch

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ROOT / "recipes" / "align_tube_to_hole.yaml"


@dataclass(frozen=True)
class Scene:
    seed: int
    hole: tuple[float, float, float]
    tube: tuple[float, float, float]

    def sets(self) -> list[str]:
        return [
            f"vars.seed={self.seed}",
            "vars.hole_direction=[" + ",".join(f"{c:.6f}" for c in self.hole) + "]",
            "vars.tube_direction=[" + ",".join(f"{c:.6f}" for c in self.tube) + "]",
        ]


def _angle(a: Any, b: Any) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def _cap(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A direction uniform on the cap within ``max_deg`` of +z."""
    cos_max = math.cos(math.radians(max_deg))
    z = rng.uniform(cos_max, 1.0)
    phi = rng.uniform(0, 2 * math.pi)
    r = math.sqrt(1 - z * z)
    return np.array([r * math.cos(phi), r * math.sin(phi), z])


def scenes(
    n: int = 20, master_seed: int = 2026, misalignment_deg: tuple[float, float] = (3.0, 10.0)
) -> list[Scene]:
    """``n`` scenes: hole and tube within 15 deg of z, ``misalignment_deg`` (3-10) apart."""
    rng = np.random.default_rng(master_seed)
    lo, hi = misalignment_deg
    out: list[Scene] = []
    while len(out) < n:
        hole, tube = _cap(rng, 15.0), _cap(rng, 15.0)
        if lo <= _angle(hole, tube) <= hi:
            out.append(Scene(100 + len(out), tuple(hole.tolist()), tuple(tube.tolist())))  # type: ignore[arg-type]
    return out


def _run(recipe: Path, sets: list[str], logs: Path, plugins: Any) -> Any:
    from microalign.engine import RealClock
    from microalign.engine.testing import run_recipe

    return run_recipe(recipe, sets, plugins=plugins, logs_dir=logs, clock=RealClock())


class _RenderClock:
    """Counts the simulated cameras' frames and the time spent rendering them, while in use: the
    pipeline's own work is the rest of a run's wall time (the bench's, not a step's, knowledge)."""

    def __enter__(self) -> _RenderClock:
        from microalign.devices.sim.plugins import SimCamera

        self.frames, self.seconds = 0, 0.0
        self._cls, self._grab = SimCamera, SimCamera.grab
        clock, grab = self, SimCamera.grab

        def timed(camera: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return grab(camera)
            finally:
                clock.seconds += time.perf_counter() - t0
                clock.frames += 1

        SimCamera.grab = timed  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        self._cls.grab = self._grab  # type: ignore[method-assign]


def run_scene(
    scene: Scene, logs: Path, plugins: Any = None, extra_sets: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Run the alignment recipe on one scene (recording off); the figures judged on truth.
    ``extra_sets`` are further ``--set`` overrides (an image family's)."""
    from microalign.engine import load_plugins

    with _RenderClock() as render:
        t0 = time.perf_counter()
        result = _run(RECIPE, [*scene.sets(), *extra_sets], logs, plugins or load_plugins())
        elapsed = time.perf_counter() - t0
    summary = result.summary
    shutil.rmtree(result.run_dir, ignore_errors=True)  # its frames: 55 MB a scene, and the summary is here
    out: dict[str, Any] = {
        "scene": scene,
        "status": result.status,
        "seconds": elapsed,
        "frames": render.frames,
        "compute_ms_per_frame": 1e3 * (elapsed - render.seconds) / max(render.frames, 1),
    }
    if result.status != "succeeded":
        out["error"] = summary.get("error")
        return out
    truth, outputs = summary["truth"], summary["outputs"]
    out["hole_error_deg"] = _angle(outputs["hole_vector"], truth["hole_vector_initial"])
    out["tube_error_deg"] = _angle(outputs["tube_vector"], truth["tube_vector"])
    out["residual_true_deg"] = truth["hole_tube_angle_deg"]  # the truth at the end of the run
    out["iterations"] = outputs["iterations"]
    out["final_angle_deg"] = outputs["final_angle_deg"]
    return out


def bench_pipeline(n: int = 20) -> dict[str, Any]:
    from microalign.engine import load_plugins

    plugins = load_plugins()
    logs = scratch("microalign-bench-pipeline-")
    results = []
    for k, scene in enumerate(scenes(n)):
        r = run_scene(scene, logs, plugins)
        results.append(r)
        print(
            f"  scene {k + 1:2}/{n} seed {scene.seed}: {r['status']}"
            + (
                f", hole {r['hole_error_deg']:.4f} tube {r['tube_error_deg']:.4f} residual "
                f"{r['residual_true_deg']:.4f} deg, {r['iterations']} iteration(s), {r['seconds']:.1f} s"
                if r["status"] == "succeeded"
                else f": {r.get('error')}"
            ),
            file=sys.stderr,
            flush=True,
        )
    ok = [r for r in results if r["status"] == "succeeded"]
    figures: dict[str, Any] = {"pipeline_scenes": n, "pipeline_failed_scenes": n - len(ok)}
    if not ok:
        return figures
    pose = [(r["hole_error_deg"], r) for r in ok] + [(r["tube_error_deg"], r) for r in ok]
    worst_pose = max(pose, key=lambda x: x[0])
    worst_res = max(ok, key=lambda r: r["residual_true_deg"])
    figures.update(
        {
            "pose_error_mean_deg": round(float(np.mean([p for p, _ in pose])), 5),
            "pose_error_max_deg": round(worst_pose[0], 5),
            "pose_error_max_seed": worst_pose[1]["scene"].seed,
            "hole_error_mean_deg": round(float(np.mean([r["hole_error_deg"] for r in ok])), 5),
            "tube_error_mean_deg": round(float(np.mean([r["tube_error_deg"] for r in ok])), 5),
            "align_residual_true_deg": round(worst_res["residual_true_deg"], 5),
            "align_residual_true_mean_deg": round(float(np.mean([r["residual_true_deg"] for r in ok])), 5),
            "align_residual_true_max_seed": worst_res["scene"].seed,
            "align_iterations_max": max(r["iterations"] for r in ok),
            "align_run_s_median": round(float(np.median([r["seconds"] for r in ok])), 3),
            "frames_per_alignment_max": max(r["frames"] for r in ok),
            "frames_per_alignment_median": float(np.median([r["frames"] for r in ok])),
            "compute_ms_per_frame": round(float(np.median([r["compute_ms_per_frame"] for r in ok])), 2),
        }
    )
    return figures


# Image families: the bench drawn otherwise than the simulator's default, each by overrides of
# the shipped recipe's sim.bench (the recipe itself unchanged). A family that needs a bench
# parameter this simulator does not have is skipped with a note, not counted as failed.
FAMILIES: dict[str, tuple[str, ...]] = {
    "capillary": (
        # a glass capillary: the lumen as bright as the background between two dark walls
        "devices.bench.with.tube.lumen_transmission=1.0",
        "devices.bench.with.tube.wall_transmission=0.4",
    ),
    "glass_capillary_halo": (
        # thick glass dark only at its outer surface, a thin inner wall line, a lumen brighter
        # than the background (refraction) and a bright halo outside each wall
        "devices.bench.with.tube={wall_thickness_um: 2.4, wall_edge_width_um: 0.9, "
        "wall_glass_transmission: 1.0, lumen_transmission: 1.15, halo_contrast: 0.35, "
        "inner_wall_contrast: 0.7, inner_wall_width_um: 0.5}",
    ),
    "limb_halo": ("devices.bench.with.sphere={limb_halo_contrast: 0.3, limb_halo_width_um: 2.5}",),
    "deep_cluttered_sensor": (
        "devices.bench.with.sensor={bit_depth: 12, vignetting: 0.25, dust_specks: 40, gradient: [0.15, -0.12]}",
    ),
    "fixed_pattern": (
        "devices.bench.with.sensor={bit_depth: 16, prnu: 0.01, dsnu: 0.003, hot_pixels: 200, dust_specks: 10}",
    ),
    "small_sensor": (
        # 640 x 480 px at the same optics: a 198 x 150 um field, the tube brought 40 um from the
        # hole so that it is in view (the default 100 um leaves 40 um of it in the frame)
        "devices.bench.with.cameras={L: {image_size_px: [640, 480]}, R: {image_size_px: [640, 480]}}",
        "devices.bench.with.tube.standoff_um=60",
    ),
    "large_sensor": (
        "devices.bench.with.cameras={L: {image_size_px: [2048, 1536]}, R: {image_size_px: [2048, 1536]}}",
    ),
    "disc_psf": ("devices.bench.with.optics.psf=disc",),
    "halo_psf_flat_top": (
        "devices.bench.with.optics.psf=halo",
        "devices.bench.with.optics.dof_plateau_um=4",
    ),
}
RANDOM_MIX = "random_mix"
"""A family of its own: every scene draws its image model at random (:func:`random_mix`)."""


def random_mix(seed: int) -> tuple[str, ...]:
    """Bench overrides drawn at random for the scene of this seed: the point-spread family and
    its flat top, the sensor (bit depth, vignetting, dust, fixed pattern, gradient), the tube
    (from a rod to a glass capillary whose lumen focuses light, with a halo) and the limb."""
    rng = np.random.default_rng([7919, seed])
    psf = str(rng.choice(["gaussian", "disc", "halo"]))
    plateau = float(rng.uniform(0, 4)) if psf == "halo" else 0.0
    gx, gy = rng.uniform(-0.15, 0.15, 2)
    sensor = (
        f"{{bit_depth: {int(rng.choice([8, 12, 16]))}, vignetting: {rng.uniform(0, 0.25):.3f}, "
        f"dust_specks: {int(rng.integers(0, 41))}, prnu: {rng.uniform(0, 0.01):.4f}, "
        f"dsnu: {rng.uniform(0, 0.003):.4f}, gradient: [{gx:.3f}, {gy:.3f}]}}"
    )
    tube = (
        f"{{lumen_transmission: {rng.uniform(0.9, 1.15):.3f}, wall_transmission: {rng.uniform(0.3, 0.5):.3f}, "
        f"halo_contrast: {rng.uniform(0, 0.35):.3f}}}"
    )
    return (
        f"devices.bench.with.optics={{psf: {psf}, dof_plateau_um: {plateau:.2f}}}",
        f"devices.bench.with.sensor={sensor}",
        f"devices.bench.with.tube={tube}",
        f"devices.bench.with.sphere={{limb_halo_contrast: {rng.uniform(0, 0.3):.3f}}}",
    )


FAMILY_MISALIGNMENT_DEG = (3.0, 15.0)
"""The families' scenes: hole and tube up to 15 deg apart at the start (the default bench's 10)."""
SMALL_FIELD_MISALIGNMENT_DEG = (3.0, 8.0)
"""The small sensor's: turning the sphere by more moves the hole (some 4.4 um per degree) out of
its 198 x 150 um field, so that the closed loop cannot see it again: the scene's limit, not the
detectors'."""


def bench_families(n: int = 20) -> dict[str, Any]:
    """Per image family, ``n`` scenes of the same kind as :func:`bench_pipeline`'s (another
    master seed): pose error mean and max, the worst true residual, failed scenes."""
    from microalign.engine import RecipeError, load_plugins, load_recipe

    plugins = load_plugins()
    logs = scratch("microalign-bench-families-")
    figures: dict[str, Any] = {}
    for name in [*FAMILIES, RANDOM_MIX]:
        family_scenes = scenes(
            n,
            master_seed=2027,
            misalignment_deg=SMALL_FIELD_MISALIGNMENT_DEG
            if name == "small_sensor"
            else FAMILY_MISALIGNMENT_DEG,
        )
        sets_of = {
            sc.seed: FAMILIES[name] if name in FAMILIES else random_mix(sc.seed) for sc in family_scenes
        }
        try:  # the overrides are checked as any recipe's are, before a scene runs
            for sets in set(sets_of.values()):
                load_recipe(RECIPE, plugins.registry, [*scenes(1)[0].sets(), *sets])
        except RecipeError as exc:  # this simulator has no such parameter
            print(f"  family {name}: skipped ({exc.problems[0].message})", file=sys.stderr, flush=True)
            continue
        results = [run_scene(scene, logs, plugins, sets_of[scene.seed]) for scene in family_scenes]
        ok = [r for r in results if r["status"] == "succeeded"]
        for r in results:
            if r["status"] != "succeeded":
                print(
                    f"  family {name} seed {r['scene'].seed}: {r.get('error')}", file=sys.stderr, flush=True
                )
        pose = [r["hole_error_deg"] for r in ok] + [r["tube_error_deg"] for r in ok]
        figures[f"family_{name}_failed_scenes"] = n - len(ok)
        if ok:
            figures[f"family_{name}_pose_error_mean_deg"] = round(float(np.mean(pose)), 5)
            figures[f"family_{name}_pose_error_max_deg"] = round(float(np.max(pose)), 5)
            figures[f"family_{name}_residual_true_max_deg"] = round(
                max(r["residual_true_deg"] for r in ok), 5
            )
            figures[f"family_{name}_iterations_max"] = max(r["iterations"] for r in ok)
            figures[f"family_{name}_frames_max"] = max(r["frames"] for r in ok)
        print(
            f"  family {name}: {len(ok)}/{n} measured"
            + (f", pose error mean {np.mean(pose):.4f} max {np.max(pose):.4f} deg" if ok else ""),
            file=sys.stderr,
            flush=True,
        )
    return figures


def bench_dryrun(rounds: int = 3) -> dict[str, float]:
    """Median wall time of ``microalign run recipes/align_tube_to_hole.yaml --dry-run``."""
    exe = Path(sys.executable).parent / "microalign"
    logs = scratch("microalign-bench-dryrun-")
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        subprocess.run(
            [str(exe), "run", str(RECIPE), "--dry-run", "--logs", str(logs)], check=True, capture_output=True
        )
        times.append(time.perf_counter() - t0)
    return {"dryrun_align_s": round(float(np.median(times)), 3)}


def bench_autofocus(trials: int = 40, seed: int = 7) -> dict[str, float]:
    """Focus on the sphere's equator from starts up to 100 um off, with the focus step's
    defaults (Tenengrad over the whole frame, +-120 um, at most 12 frames)."""
    sys.path.insert(0, str(ROOT / "tests" / "sim"))
    from simhelpers import build_rig

    from microalign.plugins.vision.focus import focus_measure, search_focus

    rng = np.random.default_rng(seed)
    frames, errors, worst = [], [], []
    rig = build_rig({"seed": seed})
    dof = rig.truth()["depth_of_field_um"]
    for _ in range(trials):
        target = rig.truth()["cameras"]["L"]["focus_equator_um"]
        start = target + rng.uniform(-100, 100)
        count = 0

        def at(z: float) -> float:
            nonlocal count
            count += 1
            return focus_measure(rig.grab_at("L", z), "tenengrad")

        result = search_focus(at, start, 120.0, tolerance_um=0.35, max_frames=12)
        frames.append(count)
        errors.append(abs(result.best_um - target) / dof)
        worst.append((abs(result.best_um - target) / dof, start - target))
    return {
        "autofocus_frames": int(max(frames)),
        "autofocus_frames_mean": round(float(np.mean(frames)), 2),
        "autofocus_error_dof": round(float(max(errors)), 4),
        "autofocus_error_dof_mean": round(float(np.mean(errors)), 4),
        "autofocus_worst_start_offset_um": round(max(worst)[1], 2),
    }


# ---------------------------------------------------------------------------------- self-calibration

CALIBRATE = ROOT / "recipes" / "calibrate.yaml"


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation by ``deg`` about the unit ``axis`` (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * kx + (1 - math.cos(t)) * kx @ kx


@dataclass(frozen=True)
class CalScene:
    """A scene (directions, noise seed) whose true calibration is the paper's turned by up to
    ``max_deg`` about each camera axis and with scales off by up to ``max_pct``."""

    scene: Scene
    cameras: dict[str, tuple[list[list[float]], tuple[float, float]]]

    def sets(self) -> list[str]:
        out = []
        for c, (rows, (kx, ky)) in self.cameras.items():
            text = "[" + ",".join("[" + ",".join(f"{x:.12f}" for x in row) + "]" for row in rows) + "]"
            out.append(f"devices.bench.with.cameras.{c}.rotation={text}")
            out.append(f"devices.bench.with.cameras.{c}.scale_um_per_px=[{kx:.9f},{ky:.9f}]")
        return out


def cal_scenes(
    n: int = 20, master_seed: int = 2027, max_deg: float = 2.0, max_pct: float = 2.0
) -> list[CalScene]:
    from microalign.devices.sim.params import PAPER_ROTATIONS, PAPER_SCALES, nearest_rotation

    rng = np.random.default_rng(master_seed)
    out = []
    for scene in scenes(n, master_seed):
        cams = {}
        for c in ("L", "R"):
            r = nearest_rotation(PAPER_ROTATIONS[c], c)
            for axis in range(3):  # about the camera's own n, o and a in turn
                r = _rot(r[:, axis], rng.uniform(-max_deg, max_deg)) @ r
            kx, ky = (k * (1 + rng.uniform(-max_pct, max_pct) / 100) for k in PAPER_SCALES[c])
            cams[c] = (r.tolist(), (kx, ky))
        out.append(CalScene(scene, cams))
    return out


def run_selfcal(cs: CalScene, logs: Path, plugins: Any) -> dict[str, Any]:
    """Calibrate on the scene's bench, then align with that calibration; judged on truth."""
    t0 = time.perf_counter()
    bench = [f"vars.seed={cs.scene.seed}", *cs.sets()]
    cal = _run(CALIBRATE, bench, logs, plugins)
    out: dict[str, Any] = {"scene": cs, "status": cal.status, "seconds": 0.0}
    if cal.status != "succeeded":
        out["error"] = cal.summary.get("error")
        return out
    truth = cal.summary["truth"]["cameras"]
    axis_err, scale_err = [], []
    for c, res in cal.summary["steps"]["cal"]["cameras"].items():
        got, true = np.asarray(res["rotation"]), np.asarray(truth[c]["rotation"])
        axis_err += [_angle(got[:, i], true[:, i]) for i in range(3)]
        scale_err += [
            100 * abs(g / t - 1)
            for g, t in zip(res["scale_um_per_px"], truth[c]["scale_um_per_px"], strict=True)
        ]
    out["calib_axis_error_deg"] = max(axis_err)
    out["calib_scale_error_pct"] = max(scale_err)
    file = cal.summary["steps"]["cal"]["file"]
    align = _run(RECIPE, [*cs.scene.sets(), *cs.sets(), f"calibration={file}"], logs, plugins)
    out["status"] = align.status
    out["seconds"] = time.perf_counter() - t0
    if align.status != "succeeded":
        out["error"] = align.summary.get("error")
        return out
    o, t = align.summary["outputs"], align.summary["truth"]
    out["hole_error_deg"] = _angle(o["hole_vector"], t["hole_vector_initial"])
    out["tube_error_deg"] = _angle(o["tube_vector"], t["tube_vector"])
    out["residual_true_deg"] = t["hole_tube_angle_deg"]
    return out


def bench_selfcal(n: int = 20) -> dict[str, Any]:
    from microalign.engine import load_plugins

    plugins = load_plugins()
    logs = scratch("microalign-bench-selfcal-")
    results = []
    for k, cs in enumerate(cal_scenes(n)):
        r = run_selfcal(cs, logs, plugins)
        results.append(r)
        print(
            f"  self-calibrated scene {k + 1:2}/{n} seed {cs.scene.seed}: {r['status']}"
            + (
                f", axes {r['calib_axis_error_deg']:.4f} deg, scales {r['calib_scale_error_pct']:.4f} %, "
                f"hole {r['hole_error_deg']:.4f} tube {r['tube_error_deg']:.4f} residual "
                f"{r['residual_true_deg']:.4f} deg, {r['seconds']:.1f} s"
                if r["status"] == "succeeded"
                else f": {r.get('error')}"
            ),
            file=sys.stderr,
            flush=True,
        )
    ok = [r for r in results if r["status"] == "succeeded"]
    figures: dict[str, Any] = {"selfcal_scenes": n, "selfcal_failed_scenes": n - len(ok)}
    if not ok:
        return figures
    pose = [(r["hole_error_deg"], r) for r in ok] + [(r["tube_error_deg"], r) for r in ok]
    worst_axis = max(ok, key=lambda r: r["calib_axis_error_deg"])
    worst_scale = max(ok, key=lambda r: r["calib_scale_error_pct"])
    figures.update(
        {
            "calib_axis_error_deg": round(worst_axis["calib_axis_error_deg"], 5),
            "calib_axis_error_mean_deg": round(float(np.mean([r["calib_axis_error_deg"] for r in ok])), 5),
            "calib_axis_error_max_seed": worst_axis["scene"].scene.seed,
            "calib_scale_error_pct": round(worst_scale["calib_scale_error_pct"], 5),
            "calib_scale_error_mean_pct": round(float(np.mean([r["calib_scale_error_pct"] for r in ok])), 5),
            "selfcal_pose_error_mean_deg": round(float(np.mean([p for p, _ in pose])), 5),
            "selfcal_pose_error_max_deg": round(max(p for p, _ in pose), 5),
            "selfcal_align_residual_true_deg": round(max(r["residual_true_deg"] for r in ok), 5),
        }
    )
    return figures
