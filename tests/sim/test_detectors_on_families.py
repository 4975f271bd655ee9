"""No detector fails inside on any image family of the simulated bench, at any focus.

Every family the bench can draw (point-spread families, a glass capillary whose lumen focuses
light, a halo at the limb, deep and cluttered sensors, small and large sensors), each frame
grabbed in focus on the equator, on the hole, on the tube and far from all three. A detector
either finds something with finite numbers or says what it saw with a MeasurementError.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from simhelpers import build_rig

from microalign.engine._core.errors import MeasurementError
from microalign.plugins.vision.hole import find_hole_rim, locate_hole
from microalign.plugins.vision.sphere import find_sphere_edge
from microalign.plugins.vision.tip import locate_tip
from microalign.plugins.vision.tube import find_tube

FAMILIES: dict[str, dict[str, Any]] = {
    "disc_psf": {"optics": {"psf": "disc"}},
    "halo_psf_flat_top": {"optics": {"psf": "halo", "dof_plateau_um": 4.0}},
    "glass_capillary": {
        "tube": {
            "wall_thickness_um": 2.4,
            "wall_edge_width_um": 0.9,
            "wall_glass_transmission": 1.0,
            "lumen_transmission": 1.15,
            "halo_contrast": 0.35,
            "inner_wall_contrast": 0.7,
        }
    },
    "limb_halo": {"sphere": {"limb_halo_contrast": 0.3}},
    "cluttered_12_bit": {
        "sensor": {"bit_depth": 12, "vignetting": 0.25, "dust_specks": 40, "prnu": 0.01, "hot_pixels": 100}
    },
    "small_sensor": {"cameras": {"L": {"image_size_px": [640, 480]}}},
}


def _scale(rig: Any) -> tuple[float, float]:
    k = rig.truth()["cameras"]["L"]["scale_um_per_px"]
    return float(k[0]), float(k[1])


def _detectors(rig: Any) -> dict[str, Callable[[np.ndarray], Any]]:
    """Each detector as the steps call it, with what a recipe would know (no ground truth: the
    disc and the hint come from the frame's size alone)."""
    scale = _scale(rig)

    def disc(img: np.ndarray) -> tuple[tuple[float, float], float]:
        h, w = img.shape
        return (w / 2, h / 2), 0.4 * w

    return {
        "sphere_edge": lambda img: find_sphere_edge(img, scale_um_per_px=scale),
        "hole_position": lambda img: locate_hole(img, scale_um_per_px=scale, within=disc(img)),
        "hole_rim": lambda img: find_hole_rim([img, img], scale_um_per_px=scale, within=disc(img)),
        "tube": lambda img: find_tube(img, scale_um_per_px=scale, direction_hint=(0.0, 1.0)),
        "tip": lambda img: locate_tip(img, scale_um_per_px=scale, direction_hint=(0.0, 1.0)),
    }


def _finite(value: Any) -> bool:
    fields = getattr(value, "__dataclass_fields__", None)
    if fields:
        return all(_finite(getattr(value, name)) for name in fields)
    if isinstance(value, (tuple, list)):
        return all(_finite(v) for v in value)
    if isinstance(value, np.ndarray) and value.dtype.kind in "fiu":
        return bool(np.all(np.isfinite(value)))
    if isinstance(value, (int, float, np.integer, np.floating)):
        return bool(np.isfinite(value))
    return True


@pytest.mark.slow
@pytest.mark.parametrize("family", list(FAMILIES), ids=list(FAMILIES))
def test_no_detector_fails_inside_on_a_family(family: str) -> None:
    rig = build_rig({"seed": 5, **FAMILIES[family]})
    truth = rig.truth()["cameras"]["L"]
    positions = {
        "equator": truth["focus_equator_um"],
        "hole": truth["focus_hole_um"],
        "tube": truth["focus_tube_tip_um"] + 40.0,
        "far": truth["focus_equator_um"] - 200.0,
    }
    for where, z in positions.items():
        img = rig.grab_at("L", z)
        for name, detect in _detectors(rig).items():
            try:
                result = detect(img)
            except MeasurementError as exc:
                assert str(exc).strip(), f"{name} at {where}: an empty message"
                continue
            assert _finite(result), f"{name} at {where} on {family}: non-finite numbers"
