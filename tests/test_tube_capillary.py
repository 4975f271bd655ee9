"""The tube detector on an image model of its own: a glass capillary in transmitted light.

The simulator draws the tube as a nearly opaque rod. A real capillary's lumen can be as bright
as the background (or brighter) between two dark walls, and a single wall is mirror-symmetric
about itself: a detector tuned to the rod locks onto one wall, a radius off the axis, and
reports it with a tiny uncertainty. Here the frames come from a renderer written for this test
(walls and lumen as boxes across the axis, blurred by a Gaussian that grows away from the focal
plane along the tube, a tip that fades in, sensor noise), sharing nothing with the simulator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from microalign.engine._core.errors import MeasurementError
from microalign.plugins.vision.tube import find_tube

SCALE = (0.310, 0.313)
H, W = 480, 640
R_UM = 8.5


def _erf(x: np.ndarray) -> np.ndarray:
    """Abramowitz and Stegun 7.1.26 (|error| < 1.5e-7): the test's own, not the detector's."""
    sign, x = np.sign(x), np.abs(x)
    t = 1 / (1 + 0.3275911 * x)
    poly = ((((1.061405429 * t - 1.453152027) * t + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t
    return sign * (1 - poly * np.exp(-x * x))


def capillary(
    theta_deg: float, lumen_dark: float, wall_um: float, *, seed: int = 0, halo_dark: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(image, tip_um, direction)``: a tube entering at the top, tip at (320, 140) px, axis at
    ``theta_deg`` from the u axis, sharp 60 um from the tip; darkness 0.55 in the walls,
    ``lumen_dark`` (0: as bright as the background) between them and ``halo_dark`` in a band
    1.5 um wide outside each wall (negative: brighter than the background)."""
    kx, ky = SCALE
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    th = math.radians(theta_deg)
    d_axis = np.array([math.cos(th), math.sin(th)])
    tip = np.array([320 * kx, 140 * ky])
    x, y = u * kx - tip[0], v * ky - tip[1]
    s = x * d_axis[0] + y * d_axis[1]  # um along the axis from the tip
    d = -x * d_axis[1] + y * d_axis[0]  # um across it
    sigma = np.sqrt(0.35**2 + (0.12 * (s - 60.0)) ** 2)

    def box(a: float, b: float) -> np.ndarray:
        return 0.5 * (_erf((b - d) / (math.sqrt(2) * sigma)) - _erf((a - d) / (math.sqrt(2) * sigma)))

    dark = 0.55 * (box(-R_UM, -R_UM + wall_um) + box(R_UM - wall_um, R_UM))
    dark += lumen_dark * box(-R_UM + wall_um, R_UM - wall_um)
    dark += halo_dark * (box(-R_UM - 1.5, -R_UM) + box(R_UM, R_UM + 1.5))
    dark *= 0.5 * (1 + _erf(s / (math.sqrt(2) * np.maximum(sigma, 0.3))))
    img = 0.78 * (1 - dark) + np.random.default_rng(seed).normal(0, 0.01, dark.shape)
    return np.clip(img, 0, 1), tip, d_axis


def _offset_px(point_px: tuple[float, float], tip: np.ndarray, d_axis: np.ndarray) -> float:
    q = np.array(point_px) * np.array(SCALE) - tip
    return float(q @ np.array([-d_axis[1], d_axis[0]])) / min(SCALE)


@pytest.mark.parametrize("theta_deg", [62.0, 80.0, 97.0, 118.0])
@pytest.mark.parametrize("wall_um", [1.6, 3.0])
@pytest.mark.parametrize(
    "lumen_dark", [0.08, 0.0, -0.05], ids=["rod-like lumen", "lumen at background", "lumen brighter"]
)
def test_the_centreline_lies_between_both_walls_whatever_the_lumen(
    theta_deg: float, wall_um: float, lumen_dark: float
) -> None:
    img, tip, d_axis = capillary(theta_deg, lumen_dark, wall_um)
    found = find_tube(img, scale_um_per_px=SCALE, outer_diameter_um=2 * R_UM)
    assert abs(_offset_px(found.point_px, tip, d_axis)) < 0.05
    assert found.width_um == pytest.approx(2 * R_UM, rel=0.03)
    direction = np.array(found.direction_px) * np.array(SCALE)
    assert math.degrees(math.acos(min(1.0, direction @ d_axis / np.linalg.norm(direction)))) < 0.2
    assert found.tip_px is not None


@pytest.mark.parametrize("theta_deg", [62.0, 97.0])
def test_a_glass_capillary_that_focuses_light_is_found_by_its_edges(theta_deg: float) -> None:
    """Thin dark walls (0.9 um), a lumen 15 % brighter than the background and a bright halo
    outside each wall: a row's integrated darkness is negative, so the tube is no dark band, and
    blurred it is a bright one. Its edges of either sign still give the axis."""
    img, tip, d_axis = capillary(theta_deg, -0.15, 0.9, halo_dark=-0.35)
    found = find_tube(img, scale_um_per_px=SCALE, outer_diameter_um=2 * R_UM)
    assert abs(_offset_px(found.point_px, tip, d_axis)) < 0.05
    assert found.width_um == pytest.approx(2 * R_UM, rel=0.03)
    direction = np.array(found.direction_px) * np.array(SCALE)
    assert math.degrees(math.acos(min(1.0, direction @ d_axis / np.linalg.norm(direction)))) < 0.2


def test_a_band_of_another_width_is_refused_not_measured() -> None:
    """The same capillary, looked for as a 30 um tube: its walls are 17 um apart, so no."""
    img, _, _ = capillary(80.0, 0.0, 1.6)
    with pytest.raises(MeasurementError, match=r"^(tube: the sharp band at|no tube found)") as info:
        find_tube(img, scale_um_per_px=SCALE, outer_diameter_um=30.0)
    assert "30" in str(info.value)


@pytest.mark.parametrize("at_um", [30.0, 60.0])
@pytest.mark.parametrize("across_um", [0.0, 26.0], ids=["on the tube", "at a cross-section's end"])
def test_a_dust_speck_does_not_cut_the_tube_in_two(at_um: float, across_um: float) -> None:
    """An out-of-focus speck (a Gaussian 3 um in sigma, 25 % dark) on the tube, or where the
    cross-sections take their background, breaks the band for a few um. The tube still runs to
    the frame's edge, so it is found, and its axis as well as without the speck."""
    img, tip, d_axis = capillary(80.0, 0.0, 1.6)
    kx, ky = SCALE
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    centre = tip + at_um * d_axis + across_um * np.array([-d_axis[1], d_axis[0]])
    r = np.hypot(u * kx - centre[0], v * ky - centre[1])
    speck = 1 - 0.25 * np.exp(-0.5 * (r / 3.0) ** 2)
    found = find_tube(img * speck, scale_um_per_px=SCALE, outer_diameter_um=2 * R_UM)
    assert abs(_offset_px(found.point_px, tip, d_axis)) < 0.05
    direction = np.array(found.direction_px) * np.array(SCALE)
    assert math.degrees(math.acos(min(1.0, direction @ d_axis / np.linalg.norm(direction)))) < 0.2


def test_the_frames_that_straddle_the_sharp_stretch_are_bracketed() -> None:
    """Midway between a focus where the stretch was at the tip's end and the next where it was
    past the roi's edge (or either beside a frame where it was found); other failures are no
    evidence and are skipped over."""
    from microalign.plugins.steps.select import _straddled

    assert _straddled({100.0: "tip", 125.0: "edge", 150.0: "edge"}, []) == [112.5]
    assert _straddled({100.0: "tip", 150.0: "edge"}, [125.0]) == [112.5, 137.5]
    # one frame found, the next past the edge: look between them, and as far on its other side
    assert _straddled({163.0: "edge"}, [138.0]) == [125.5, 150.5]
    assert _straddled({100.0: "edge", 125.0: "tip"}, []) == [112.5]  # either direction
    assert _straddled({100.0: "tip", 125.0: "tip"}, []) == []
    assert _straddled({}, [100.0, 125.0]) == []
