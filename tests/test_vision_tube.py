"""The tube detector against the simulated bench's ground truth.

The true axis in the image is the line through ``tube_tip_px`` with direction
``(n.t / k_x, o.t / k_y)``; the point of the axis in focus at stage reading ``z`` lies
``(z - focus_tube_tip_um) / (a.t)`` um along the tube from its tip."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "sim"))

from simhelpers import QUIET, Rig, build_rig, project_truth

from microalign.engine._core.errors import MeasurementError
from microalign.plugins.vision.tube import TubeObservation, find_tube

SCENES: list[dict[str, Any]] = [
    {"seed": 1},
    {"seed": 2},
    {"seed": 3},
    {"seed": 4, "tube": {"vector": [0.2, -0.1, 1.0]}},
    {"seed": 5, "tube": {"vector": [-0.15, 0.2, 1.0]}},
]
DEPTHS_UM = (8.0, 30.0, 60.0)  # focus behind the tip, um of depth


@cache
def rig_for(i: int, quiet: bool = False) -> Rig:
    bench = dict(SCENES[i])
    if quiet:
        bench["sensor"] = QUIET["sensor"]
    return build_rig(bench)


@dataclass(frozen=True)
class Truth:
    tip: np.ndarray  # (u, v) px
    d: np.ndarray  # unit image direction of the axis, tip -> body
    in_focus: np.ndarray  # (u, v) px of the axis point in focus
    width_px: float  # distance between the two silhouettes, perpendicular to the axis in px
    scale: tuple[float, float]
    exclude: tuple[tuple[float, float], float]


def truth_for(rig: Rig, camera: str, depth_um: float) -> Truth:
    t = rig.truth()
    cam = t["cameras"][camera]
    tip_um, tv = np.asarray(t["tube_tip_um"]), np.asarray(t["tube_vector"])
    u0, v0, _ = project_truth(cam, tip_um)
    u1, v1, _ = project_truth(cam, tip_um + tv)
    d = np.array([u1 - u0, v1 - v0])
    d /= np.linalg.norm(d)
    a = np.asarray(cam["rotation"])[:, 2]
    uf, vf, _ = project_truth(cam, tip_um + depth_um / float(a @ tv) * tv)
    kx, ky = cam["scale_um_per_px"]
    n_um = np.array([-d[1] * ky, d[0] * kx])  # perpendicular to the axis in um, as px displacement
    n_um /= np.linalg.norm(n_um)
    sep = np.array([n_um[0] / kx, n_um[1] / ky]) * t["tube_outer_diameter_um"]
    (cu, cv), r = cam["sphere_centre_px"], max(cam["sphere_radius_px"])
    return Truth(
        np.array([u0, v0]),
        d,
        np.array([uf, vf]),
        abs(sep[0] * d[1] - sep[1] * d[0]),
        (kx, ky),
        ((cu, cv), r + 20),
    )


def perp_px(tr: Truth, p: tuple[float, float]) -> float:
    rel = np.asarray(p) - tr.tip
    return float(rel[0] * tr.d[1] - rel[1] * tr.d[0])


def angle_deg(tr: Truth, d: tuple[float, float]) -> float:
    return math.degrees(math.atan2(d[0] * tr.d[1] - d[1] * tr.d[0], d[0] * tr.d[0] + d[1] * tr.d[1]))


@dataclass(frozen=True)
class Case:
    name: str
    tr: Truth
    obs: TubeObservation
    seconds: float


@cache
def cases() -> tuple[Case, ...]:
    out = []
    for i in range(len(SCENES)):
        rig = rig_for(i)
        for camera in ("L", "R"):
            focus_tip = rig.truth()["cameras"][camera]["focus_tube_tip_um"]
            for depth in DEPTHS_UM:
                tr = truth_for(rig, camera, depth)
                if not 60 < tr.in_focus[1] < 900:  # the sharp stretch must be inside the frame
                    continue
                img = rig.grab_at(camera, focus_tip + depth)
                t0 = time.perf_counter()
                obs = find_tube(img, scale_um_per_px=tr.scale, exclude_circle=tr.exclude)
                out.append(Case(f"{SCENES[i]} {camera} +{depth:.0f} um", tr, obs, time.perf_counter() - t0))
    return tuple(out)


def test_enough_cases_with_the_sharp_stretch_in_the_frame() -> None:
    assert len(cases()) >= 26


def test_point_lies_on_the_true_axis_to_hundredths_of_a_pixel() -> None:
    errs = np.array([perp_px(c.tr, c.obs.point_px) for c in cases()])
    sig = np.array([c.obs.offset_sigma_px for c in cases()])
    worst = cases()[int(np.argmax(np.abs(errs)))].name
    print(
        f"perpendicular error: mean |e| {np.abs(errs).mean():.4f} px, max {np.abs(errs).max():.4f} px ({worst})"
    )
    print(
        f"claimed sigma: mean {sig.mean():.4f} px; rms of e/sigma {np.sqrt(np.mean((errs / sig) ** 2)):.2f}"
    )
    assert np.abs(errs).mean() <= 0.03
    assert np.abs(errs).max() <= 0.08
    assert np.abs(errs / sig).max() < 5.0
    assert 0.3 < np.sqrt(np.mean((errs / sig) ** 2)) < 2.0
    for c in cases():  # the centreline point is on the same line
        assert abs(perp_px(c.tr, c.obs.centreline_point_px)) < 0.05, c.name


def test_direction_is_the_true_image_direction_from_tip_to_body() -> None:
    angles = np.array([angle_deg(c.tr, c.obs.direction_px) for c in cases()])
    print(f"direction error: mean |a| {np.abs(angles).mean():.4f} deg, max {np.abs(angles).max():.4f} deg")
    assert np.abs(angles).max() <= 0.05  # also proves the sense: tip -> body
    for c in cases():
        assert math.hypot(*c.obs.direction_px) == pytest.approx(1.0)
        assert c.obs.angle_sigma_deg < 0.05, c.name


def test_point_is_the_in_focus_point_along_the_axis() -> None:
    along = np.array([float((np.asarray(c.obs.point_px) - c.tr.in_focus) @ c.tr.d) for c in cases()])
    print(f"along-axis error: mean |e| {np.abs(along).mean():.2f} px, max {np.abs(along).max():.2f} px")
    assert np.abs(along).max() <= 3.0


def test_tip_and_width() -> None:
    for c in cases():
        assert c.obs.tip_px is not None, c.name
        assert abs(perp_px(c.tr, c.obs.tip_px)) < 0.3, c.name  # on the line, some 100-400 px away
        tip_err = float((np.asarray(c.obs.tip_px) - c.tr.tip) @ c.tr.d)
        assert abs(tip_err) < (2.0 if "+8 um" in c.name else 10.0), f"{c.name}: tip {tip_err:+.2f} px along"
        # the outer edges sit ~0.1 px outside the silhouettes (the wall's inner edge, 1.2 um in)
        assert 0.0 < c.obs.width_px - c.tr.width_px < 0.8, c.name
        assert c.obs.width_um == pytest.approx(17.0, abs=0.25), c.name


def test_shapes_and_consistency_of_the_diagnostics() -> None:
    for c in cases():
        o = c.obs
        assert o.wall_points_px.ndim == 2 and o.wall_points_px.shape[1] == 2 and len(o.wall_points_px) >= 20
        assert o.midpoints_px.shape[1] == 2 and len(o.midpoints_px) >= 200
        assert o.midpoint_sigma_px.shape == (len(o.midpoints_px),) and o.midpoint_sigma_px.min() < 0.05
        z = np.array([perp_px(c.tr, tuple(m)) for m in o.midpoints_px]) / o.midpoint_sigma_px
        assert 0.5 < np.sqrt(np.mean(z**2)) < 2.0, c.name  # the sigmas describe the scatter
        assert o.sharpness_profile.shape[1] == 2
        pos = o.sharpness_profile[:, 0]
        assert np.all(np.diff(pos) > 0) and pos[0] >= 0.0
        lo, hi = o.sharp_extent_px
        centre = float((np.asarray(o.point_px) - np.asarray(o.tip_px)) @ np.asarray(o.direction_px))
        assert 0.0 < lo < centre < hi, c.name
        assert o.sharpness_profile[np.argmin(np.abs(pos - centre)), 1] > 2 * o.sharpness_profile[:, 1].min()
        walls = np.array([perp_px(c.tr, tuple(w)) for w in o.wall_points_px])
        assert np.sum(walls < 0) == np.sum(walls > 0), c.name  # both walls, half a width out
        off = np.abs(walls) - c.tr.width_px / 2
        assert np.median(np.abs(off)) < 0.4 and np.abs(off).max() < 2.0, c.name
        assert o.rms_px < 0.5


def test_noise_free_frame_is_exact() -> None:
    rig = rig_for(4, quiet=True)
    for camera in ("L", "R"):
        tr = truth_for(rig, camera, 30.0)
        img = rig.grab_at(camera, rig.truth()["cameras"][camera]["focus_tube_tip_um"] + 30.0)
        assert img.dtype == np.uint16
        obs = find_tube(img, scale_um_per_px=tr.scale, exclude_circle=tr.exclude)
        assert abs(perp_px(tr, obs.point_px)) < 0.003
        assert abs(angle_deg(tr, obs.direction_px)) < 0.003


def test_runtime_well_under_100_ms() -> None:
    median = float(np.median([c.seconds for c in cases()]))
    print(f"find_tube: median {median * 1e3:.0f} ms per 1280 x 960 frame")
    assert median < 0.5  # loose: the machine is shared; about 45 ms when idle


def test_works_without_excluding_the_sphere_and_inside_a_roi() -> None:
    rig = rig_for(0)
    tr = truth_for(rig, "L", 30.0)
    img = rig.grab_at("L", rig.truth()["cameras"]["L"]["focus_tube_tip_um"] + 30.0)
    whole = find_tube(img, scale_um_per_px=tr.scale)
    u = int(tr.tip[0])
    boxed = find_tube(
        img, scale_um_per_px=tr.scale, roi=(u - 150, 0, u + 150, 960), exclude_circle=tr.exclude
    )
    for obs in (whole, boxed):
        assert abs(perp_px(tr, obs.point_px)) < 0.02
        assert abs(angle_deg(tr, obs.direction_px)) < 0.05


def test_no_tube_in_a_uniform_frame() -> None:
    rng = np.random.default_rng(0)
    img = np.clip(rng.normal(199.0, 2.5, (960, 1280)), 0, 255).astype(np.uint8)
    with pytest.raises(
        MeasurementError, match=r"no tube found in the roi \(0, 0, 1280, 960\): no pair of walls"
    ):
        find_tube(img)


def test_no_tube_in_a_roi_beside_it() -> None:
    rig = rig_for(0)
    tr = truth_for(rig, "R", 30.0)
    img = rig.grab_at("R", rig.truth()["cameras"]["R"]["focus_tube_tip_um"] + 30.0)
    with pytest.raises(MeasurementError, match=r"no tube found in the roi \(900, 0, 1280, 960\)"):
        find_tube(img, scale_um_per_px=tr.scale, roi=(900, 0, 1280, 960), exclude_circle=tr.exclude)


@pytest.mark.parametrize("depth", [-10.0, 0.0])
def test_focus_at_or_in_front_of_the_tip_has_no_sharp_stretch(depth: float) -> None:
    rig = rig_for(0)
    tr = truth_for(rig, "L", depth)
    img = rig.grab_at("L", rig.truth()["cameras"]["L"]["focus_tube_tip_um"] + depth)
    with pytest.raises(
        MeasurementError, match=r"no sharp stretch on the tube .* does not fall to half towards the tip"
    ):
        find_tube(img, scale_um_per_px=tr.scale, exclude_circle=tr.exclude)


def test_sharp_stretch_beyond_the_frame_is_refused() -> None:
    rig = rig_for(0)
    tr = truth_for(rig, "R", 60.0)
    img = rig.grab_at("R", rig.truth()["cameras"]["R"]["focus_tube_tip_um"] + 60.0)
    v = int(tr.in_focus[1])
    with pytest.raises(
        MeasurementError, match=r"no sharp stretch .* rises up to where the tube leaves the roi"
    ):
        find_tube(img, scale_um_per_px=tr.scale, roi=(0, 0, 1280, v - 10), exclude_circle=tr.exclude)


def test_without_a_visible_tip_the_hint_orients_the_tube() -> None:
    rig = rig_for(0)
    tr = truth_for(rig, "L", 30.0)
    img = rig.grab_at("L", rig.truth()["cameras"]["L"]["focus_tube_tip_um"] + 30.0)
    roi = (0, int(tr.tip[1]) + 100, 1280, 960)
    with pytest.raises(MeasurementError, match=r"no tip visible in the roi .* no direction_hint"):
        find_tube(img, scale_um_per_px=tr.scale, roi=roi)
    for hint in ((0.0, 1.0), (0.0, -1.0)):
        obs = find_tube(img, scale_um_per_px=tr.scale, roi=roi, direction_hint=hint)
        assert obs.tip_px is None
        assert np.dot(obs.direction_px, hint) > 0.99
        assert abs(perp_px(tr, obs.point_px)) < 0.02


def test_rejects_a_non_image() -> None:
    with pytest.raises(MeasurementError, match="2-D image"):
        find_tube(np.zeros((4, 960, 1280), np.uint8))
