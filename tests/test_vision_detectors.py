"""The sphere-edge and hole-rim detectors against the simulated bench's ground truth.

The detectors (plugins/vision) share no code with the simulator; the truth's image positions
come from the bench's own projection. Centres are fitted here by the project's geometric fits,
in micrometres, exactly as the ``fit`` step does.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import pytest
from support import TESTS

from microalign.engine._core.errors import MeasurementError
from microalign.plugins.vision.fit import fit_circle, fit_ellipse
from microalign.plugins.vision.hole import find_hole_rim, locate_hole
from microalign.plugins.vision.sphere import find_sphere_edge

sys.path.insert(0, str(TESTS / "sim"))
from simhelpers import build_rig


@dataclass(frozen=True)
class Case:
    seed: int
    hole: tuple[float, float, float]

    def __str__(self) -> str:
        return f"seed{self.seed}-hole{self.hole}"


CASES = [
    Case(1, (-0.0599, 0.1073, 0.9924)),
    Case(2, (0.2, -0.1, 1.0)),  # an oblique hole: rim axis ratio 0.3 in R
    Case(3, (-0.15, 0.2, 1.0)),
]


@pytest.fixture(scope="module", params=CASES, ids=str)
def scene(request):
    case: Case = request.param
    rig = build_rig({"seed": case.seed, "hole": {"vector": list(case.hole)}})
    return rig, rig.truth()


def _um(points_px: np.ndarray, scale) -> np.ndarray:
    return np.asarray(points_px) * np.asarray(scale)


@pytest.mark.parametrize("camera", ["L", "R"])
def test_sphere_centre_is_within_a_tenth_of_a_pixel(scene, camera) -> None:
    rig, truth = scene
    cam = truth["cameras"][camera]
    scale = cam["scale_um_per_px"]
    edge = find_sphere_edge(rig.grab_at(camera, cam["focus_equator_um"] + 0.2), scale_um_per_px=scale)
    assert edge.arc_deg > 70 and len(edge.points_px) > 500
    circle = fit_circle(_um(edge.points_px, scale), ransac_threshold=0.5)
    centre_px = np.asarray(circle.center) / scale
    assert np.hypot(*(centre_px - cam["sphere_centre_px"])) < 0.1
    assert circle.radius == pytest.approx(250.0, abs=0.02)


@pytest.mark.parametrize("camera", ["L", "R"])
def test_hole_centre_from_a_focus_stack_is_within_a_tenth_of_a_pixel(scene, camera) -> None:
    rig, truth = scene
    cam = truth["cameras"][camera]
    scale = cam["scale_um_per_px"]
    # the stack is centred 1.3 um off the hole's depth, as a focus search leaves it
    frames = [rig.grab_at(camera, cam["focus_hole_um"] + 1.3 + d) for d in (-9, -6, -3, 0, 3, 6, 9)]
    disc = (tuple(cam["sphere_centre_px"]), cam["sphere_radius_px"][0] - 20)
    rim = find_hole_rim(frames, scale_um_per_px=scale, within=disc)
    assert len(rim.points_px) > 150
    # the rim's major half-axis is the hole's radius whatever the tilt
    assert rim.half_axes_px[0] * min(scale) == pytest.approx(10.0, abs=0.1)
    ellipse = fit_ellipse(_um(rim.points_px, scale), ransac_threshold=0.3)
    centre_px = np.asarray(ellipse.center) / scale
    assert np.hypot(*(centre_px - cam["hole_centre_px"])) < 0.1


def test_no_sphere_in_a_blank_frame_is_a_measurement_error() -> None:
    blank = np.full((480, 640), 200, np.uint8)
    with pytest.raises(MeasurementError, match="no sphere silhouette found: only 0 edge pixels"):
        find_sphere_edge(blank, scale_um_per_px=(0.31, 0.313))


def test_a_hole_outside_the_search_region_is_not_found() -> None:
    rig = build_rig({"seed": 1})
    cam = rig.truth()["cameras"]["L"]
    frame = rig.grab_at("L", cam["focus_hole_um"])
    with pytest.raises(MeasurementError, match="hole: no dark structure of about 20 um"):
        locate_hole(frame, scale_um_per_px=cam["scale_um_per_px"], roi=(900, 500, 1200, 900))
    with pytest.raises(MeasurementError, match="hole: the search region is empty"):
        locate_hole(frame, scale_um_per_px=cam["scale_um_per_px"], within=((-5000.0, -5000.0), 10.0))
