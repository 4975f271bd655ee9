"""Sharpness peaks where the analytic focus is: the silhouette at the sphere centre's depth, the
hole at the rim centre's depth, the tube's sharp stretch where the focal plane cuts its axis."""

from __future__ import annotations

import math

import numpy as np
import pytest
from simhelpers import PLAIN_HOLE, QUIET, build_rig, parabola_peak, tenengrad


def sweep_peak(measure, positions: np.ndarray) -> float:
    """Peak of a focus measure: parabola through log(measure) at the 5 best positions."""
    vals = np.array([measure(p) for p in positions])
    best = np.argsort(vals)[-5:]
    return parabola_peak(positions[best], np.log(vals[best]))


@pytest.mark.parametrize("camera", ["L", "R"])
def test_silhouette_sharpness_peaks_at_the_sphere_centre_depth(camera: str) -> None:
    rig = build_rig()
    cam = rig.truth()["cameras"][camera]
    dof = rig.truth()["depth_of_field_um"]
    (cu, cv), (_, ry) = cam["sphere_centre_px"], cam["sphere_radius_px"]
    bottom = int(cv + ry)
    roi = (slice(bottom - 60, bottom + 20), slice(int(cu) - 300, int(cu) + 300))
    focus0 = cam["focus_equator_um"]
    grid = focus0 + 0.37 + np.arange(-6, 7) * 0.8  # off-centre, so symmetry proves nothing

    def measure(f: float) -> float:
        return tenengrad(rig.grab_at(camera, f)[roi])

    peak = sweep_peak(measure, grid)
    print(
        f"{camera}: silhouette sharpness peak {peak - focus0:+.4f} um from the sphere centre "
        f"({(peak - focus0) / dof:+.4f} DOF)"
    )
    assert abs(peak - focus0) < 0.05 * dof
    assert measure(focus0) > 2 * measure(focus0 + 3 * dof)


NO_HOLE = {"rim_contrast": 0.0, "bottom_contrast": 0.0, "wall_contrast": 0.0, "interior_gain": 0.0}


@pytest.mark.parametrize(
    ("camera", "hole", "tol_um"), [("L", PLAIN_HOLE, 0.1), ("R", PLAIN_HOLE, 0.1), ("L", {}, 1.0)]
)
def test_hole_sharpness_is_centred_on_the_hole_centre_depth(camera: str, hole: dict, tol_um: float) -> None:
    """The rim spans +-r sin(theta) of depth, so the hole's own sharpness (its frame divided by
    the same frame without the hole, so that the blurred silhouette nearby does not count) has
    two lobes, one per end of the rim's minor axis; their midpoint is the rim centre's depth.
    With the bore's bottom edge drawn (default look) the deeper lobe grows a little."""
    rig, bare = build_rig({**QUIET, "hole": hole}), build_rig({**QUIET, "hole": NO_HOLE})
    truth = rig.truth()
    cam = truth["cameras"][camera]
    hu, hv = (int(c) for c in cam["hole_centre_px"])
    roi = (slice(hv - 60, hv + 60), slice(hu - 60, hu + 60))
    focus0 = cam["focus_hole_um"]
    grid = focus0 + 0.37 + np.arange(-15, 15) * 1.0
    vals = np.array(
        [
            tenengrad(1000.0 * (rig.grab_at(camera, f)[roi] / bare.grab_at(camera, f)[roi].astype(float)))
            for f in grid
        ]
    )
    lobes = []
    for side in (grid < focus0, grid > focus0):
        i = np.flatnonzero(side)[np.argmax(vals[side])]
        near = slice(max(i - 2, 0), i + 3)
        lobes.append(parabola_peak(grid[near], np.log(vals[near])))
    half_span = (
        truth["hole_diameter_um"]
        / 2
        * math.sin(math.acos(np.asarray(cam["rotation"])[:, 2] @ np.asarray(truth["hole_vector_final"])))
    )
    mid = (lobes[0] + lobes[1]) / 2
    print(
        f"{camera} {'plain' if hole else 'default'} hole: sharpness lobes at "
        f"{lobes[0] - focus0:+.2f} and {lobes[1] - focus0:+.2f} um (rim spans +-{half_span:.2f}),"
        f" midpoint {mid - focus0:+.4f} um from the rim centre's depth"
    )
    assert abs(mid - focus0) < tol_um
    assert 0.4 * half_span < (lobes[1] - lobes[0]) / 2 < 1.2 * half_span


@pytest.mark.parametrize("offset_um", [15.0, 40.0])
def test_tube_sharp_stretch_is_where_the_focal_plane_cuts_the_axis(offset_um: float) -> None:
    rig = build_rig(QUIET)
    truth = rig.truth()
    cam = truth["cameras"]["L"]
    r = np.asarray(cam["rotation"])
    t = np.asarray(truth["tube_vector"])
    tu, tv = cam["tube_tip_px"]
    focus = cam["focus_tube_tip_um"] + offset_um
    img = rig.grab_at("L", focus).astype(float)
    s = offset_um / float(r[:, 2] @ t)  # um along the tube from the tip
    v_pred = tv + s * float(r[:, 1] @ t) / cam["scale_um_per_px"][1]
    u_pred = tu + s * float(r[:, 0] @ t) / cam["scale_um_per_px"][0]
    rows = np.arange(int(v_pred) - 60, int(v_pred) + 60)
    band = img[rows][:, int(u_pred) - 45 : int(u_pred) + 45]
    energy = (np.diff(band, axis=1) ** 2).sum(axis=1)
    best = np.argsort(energy)[-9:]
    v_peak = parabola_peak(rows[best].astype(float), np.log(energy[best]))
    sharp = rows[energy > 0.5 * energy.max()]
    stretch_um = (sharp.max() - sharp.min()) * cam["scale_um_per_px"][1] / float(r[:, 1] @ t)
    print(
        f"tube at +{offset_um} um: sharpest row {v_peak - v_pred:+.2f} px from the prediction, "
        f"half-max stretch {stretch_um:.1f} um of tube"
    )
    assert abs(v_peak - v_pred) < 1.5
    assert 3 < stretch_um < 15
    assert math.isfinite(stretch_um)


def test_the_focus_search_from_far_starts_samples_both_slopes_of_a_sharp_peak() -> None:
    """The default bench's equator from starts up to 100 um off over +-120 um with 12 frames:
    the peak is some 10 um wide in a 240 um range. Frames placed by a flat-topped model fitted
    to a curve that is mostly tails all went to one slope, and the peak was up to 0.4 depth of
    field off; every search must stay within 0.1."""
    from microalign.plugins.vision.focus import focus_measure, search_focus

    rng = np.random.default_rng(7)
    rig = build_rig({"seed": 7})
    dof = rig.truth()["depth_of_field_um"]
    target = rig.truth()["cameras"]["L"]["focus_equator_um"]
    for _ in range(12):
        start = target + rng.uniform(-100, 100)
        result = search_focus(
            lambda z: focus_measure(rig.grab_at("L", z), "tenengrad"),
            start,
            120.0,
            tolerance_um=0.35,
            max_frames=12,
        )
        assert abs(result.best_um - target) <= 0.1 * dof, (
            f"from {start - target:+.1f} um: {result.best_um - target:+.3f}"
        )
