"""The hole centre on very oblique holes, wherever the focus stack sits, against the bench's truth.

Seen 65-75 deg from its axis, the 20 um rim spans 18-19 um of depth, five depths of field, and
the bore's bottom edge lies 1-3 um off the rim's deep end. With the stack a rim's half-depth off
(centred 10 um in front of the rim's focus) that end is sharp in no frame, while the bottom edge
is sharp in one: taking each ray's darkest line put the centre 1.1-1.3 px off at 70 deg and
5-11 px off at 75 deg, and hid that the stack was short (``select`` extends a stack only where
many rim points come from its end frames). The rim's depth is linear along its minor axis: each
part of it is now taken from the frame that has it in focus.

The steps are those of the recipes (``select`` with detector ``hole`` on a stack around
``center_um``, then ``fit`` an ellipse), on camera L with the hole turned to the tilt asked for.
The truth is the rim circle's centre projected (``truth.cameras.L.hole_centre_px``).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from support import ROOT

from microalign.devices.sim.params import PAPER_ROTATIONS, nearest_rotation

sys.path.insert(0, str(ROOT / "tests" / "sim"))
from simhelpers import build_rig
from test_steps_pipeline import run as run_recipe

BOUND_PX = 0.15
"""What the centre may be off. On this bench, over three hole directions and noise seeds per
case, the errors after the change were at most 0.09 px at 40-75 deg (a few hundredths of noise,
and a bias of up to 0.08 px towards the deep side from the step in brightness the bore's wall
and opening make across the rim, largest at 40 deg); before it, 1.1-11 px in the cases above.
0.15 px is 0.05 um, a hundredth of the rim's minor half-axis at 75 deg."""


def _hole_vector(tilt_deg: float, azimuth_deg: float) -> list[float]:
    """A hole axis ``tilt_deg`` from camera L's line of sight, turned ``azimuth_deg`` about it."""
    rot = nearest_rotation(PAPER_ROTATIONS["L"], "L")
    n, o, a = rot[:, 0], rot[:, 1], rot[:, 2]
    t, p = math.radians(tilt_deg), math.radians(azimuth_deg)
    h = math.cos(t) * a + math.sin(t) * (math.cos(p) * n + math.sin(p) * o)
    return [round(float(x), 6) for x in h]


def _rim_centre(plugins, tmp_path: Path, tilt: float, azimuth: float, seed: int, offset_um: float):
    """The fitted rim centre (px) and the truth, with the stack centred ``offset_um`` from the
    rim's focus."""
    bench = {"seed": seed, "hole": {"vector": _hole_vector(tilt, azimuth)}}
    truth = build_rig(bench).truth()["cameras"]["L"]  # where to focus and search: the recipe's predictions
    (su, sv), radius = truth["sphere_centre_px"], truth["sphere_radius_px"][0]
    body = f"""
    devices:
      bench: {{use: sim.bench, with: {{seed: {seed}, hole: {{vector: {bench["hole"]["vector"]}}}}}}}
      cam_L: {{use: sim.camera, with: {{camera: L}}}}
      focus_L: {{use: sim.focus_stage, with: {{camera: L}}}}
    steps:
      - id: rim_points_L
        use: select
        with:
          camera: cam_L
          detector: hole
          calibration: L
          stage: focus_L
          center_um: {truth["focus_hole_um"] + offset_um}
          region: {{inside: {{center_px: [{su}, {sv}], radius_px: {radius - 20}}}}}
      - id: rim_L
        use: fit
        with:
          {{points: "${{rim_points_L.points_px}}", model: ellipse, camera: cam_L, calibration: L,
           ransac_threshold_um: 0.3, expected_radius_um: 10, expected_tilt_deg: {tilt}}}
    """
    result = run_recipe(tmp_path, plugins, body)
    assert result.status == "succeeded", result.summary["error"]
    summary = result.summary
    found = np.asarray(summary["steps"]["rim_L"]["center_px"])
    return found, np.asarray(summary["truth"]["cameras"]["L"]["hole_centre_px"]), summary


@pytest.mark.parametrize("offset_um", [-10.0, -5.0, 0.0, 5.0, 10.0], ids=lambda o: f"stack{o:+g}um")
@pytest.mark.parametrize(
    ("tilt", "azimuth", "seed"),
    [(55, 150.0, 2), (70, 30.0, 1), (75, 30.0, 1)],
    ids=["55deg", "70deg", "75deg"],
)
def test_the_hole_centre_is_on_the_rim_circles_centre(
    plugins, tmp_path, tilt, azimuth, seed, offset_um
) -> None:
    found, truth, summary = _rim_centre(plugins, tmp_path, tilt, azimuth, seed, offset_um)
    error = float(np.hypot(*(found - truth)))
    assert error < BOUND_PX, f"centre {error:.3f} px off at {tilt} deg, stack {offset_um:+g} um"
    # the shape is the rim's: b/a = cos(tilt)
    a, b = summary["steps"]["rim_L"]["half_axes_um"]
    assert b / a == pytest.approx(math.cos(math.radians(tilt)), abs=0.02)


def test_a_stack_short_of_the_rims_deep_end_is_extended(plugins, tmp_path) -> None:
    """Centred 10 um in front of the rim's focus at 70 deg, the stack's last frame is 9 um short
    of the rim's deep end: enough rim points come from it for ``select`` to extend the stack
    there (it did not when those rays took the bottom edge from another frame)."""
    found, truth, summary = _rim_centre(plugins, tmp_path, 70, 30.0, 1, -10.0)
    assert summary["steps"]["rim_points_L"]["frames"] > 5
    assert float(np.hypot(*(found - truth))) < BOUND_PX
