"""Fits that know the size of what they fit: a circle's radius, an ellipse's major half-axis, and
the view's foreshortening: a circle whose normal is ``tilt`` from the line of sight is an ellipse of
axis ratio ``cos(tilt)`` whose minor axis lies along the normal's image.

A circle seen from any side projects to an ellipse whose major half-axis is its radius. When the
points hold a second ring (a tube's end seen inside the sphere's disc, a dust ring, the bore's
bottom edge), RANSAC by count alone may give the consensus to the wrong one; drawing only
candidates of the known size gives it to the right one, and a fit of another size is refused.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from microalign.engine._core.errors import FitError
from microalign.engine._run.standalone import run_alone
from microalign.plugins.steps.fit import FitParams
from microalign.plugins.vision.fit import fit_circle, fit_ellipse


def _ellipse_points(
    centre: tuple[float, float], a: float, b: float, angle_deg: float, n: int, rng: np.random.Generator
) -> np.ndarray:
    t = rng.uniform(0, 2 * math.pi, n)
    th = math.radians(angle_deg)
    x, y = a * np.cos(t), b * np.sin(t)
    pts = np.column_stack(
        [centre[0] + x * math.cos(th) - y * math.sin(th), centre[1] + x * math.sin(th) + y * math.cos(th)]
    )
    return pts + rng.normal(0, 0.08, pts.shape)


@pytest.mark.parametrize("seed", range(8))
def test_the_ring_of_the_known_size_wins_over_a_larger_decoy(seed: int) -> None:
    """A 10 um rim (half-axes 10 x 5.5, 80 points) and, 6 um away, a 21.7 x 8.6 um ring with more
    points (120): by count the decoy wins; with the size known the rim does, to 0.05 um."""
    rng = np.random.default_rng(seed)
    rim = _ellipse_points((50.0, 40.0), 10.0, 5.5, 12.0, 80, rng)
    decoy = _ellipse_points((56.0, 41.0), 21.7, 8.6, 5.0, 120, rng)
    pts = np.vstack([rim, decoy])
    try:  # by count alone: the decoy, or no consensus at all
        blind = fit_ellipse(pts, ransac_threshold=0.3)
        assert blind.half_axes[0] > 15.0
    except FitError:
        pass
    sized = fit_ellipse(pts, ransac_threshold=0.3, major_half_axis_range=(8.0, 12.0))
    assert math.dist(sized.center, (50.0, 40.0)) < 0.05
    assert sized.half_axes[0] == pytest.approx(10.0, abs=0.1)
    assert sized.half_axes[1] == pytest.approx(5.5, abs=0.1)
    assert int(sized.inliers[:80].sum()) >= 76 and int(sized.inliers[80:].sum()) <= 4


def test_an_ellipse_of_another_size_is_refused_with_what_was_fitted() -> None:
    pts = _ellipse_points((3.0, 4.0), 21.7, 8.6, 0.0, 100, np.random.default_rng(1))
    with pytest.raises(
        FitError,
        match=r"^ellipse fit: half-axes 21\.\d+ x 8\.\d+ at \([\d.]+, [\d.]+\), the major one outside "
        r"the expected 8 \.\. 12 \(100 of 100 points\)",
    ):
        fit_ellipse(pts, major_half_axis_range=(8.0, 12.0))


def test_a_circle_of_the_known_radius_wins_and_another_is_refused() -> None:
    rng = np.random.default_rng(3)
    sphere = _ellipse_points((0.0, 0.0), 250.0, 250.0, 0.0, 60, rng)
    ring = _ellipse_points((40.0, 10.0), 120.0, 120.0, 0.0, 100, rng)
    pts = np.vstack([sphere, ring])
    assert fit_circle(pts, ransac_threshold=0.5).radius == pytest.approx(120.0, abs=0.5)
    sized = fit_circle(pts, ransac_threshold=0.5, radius_range=(200.0, 300.0))
    assert sized.radius == pytest.approx(250.0, abs=0.1)
    assert math.hypot(*sized.center) < 0.1
    with pytest.raises(
        FitError,
        match=r"^circle fit: radius 120(\.\d+)? at \(40(\.\d+)?, 10(\.\d+)?\), outside the expected 200 \.\. 300",
    ):
        fit_circle(ring, radius_range=(200.0, 300.0))


def test_a_size_on_a_line_is_refused_when_the_recipe_is_checked() -> None:
    with pytest.raises(ValueError, match="expected_radius_um is for a circle or an ellipse, not a line"):
        FitParams(points=[(0.0, 0.0), (1.0, 1.0)], model="line", expected_radius_um=5.0)


def _fit_step(registry, points: np.ndarray, **given: object) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """The ``fit`` step's outputs on ``points`` (in pixels of 1 um), run as a recipe runs it."""
    params = {"points": points.tolist(), "model": "ellipse", "ransac_threshold_um": 0.3, **given}
    outputs, _ = run_alone(registry, "fit", params)
    return outputs


@pytest.mark.parametrize(("tilt", "azimuth"), [(0.0, 0.0), (25.0, 140.0), (58.0, 87.0), (80.0, -30.0)])
def test_a_rim_seen_as_expected_passes(registry, tilt: float, azimuth: float) -> None:
    """A 10 um circle tilted ``tilt`` towards the image direction ``azimuth``: half-axes 10 and
    10 cos(tilt), the major axis across that direction."""
    b = 10.0 * math.cos(math.radians(tilt))
    pts = _ellipse_points((5.0, 7.0), 10.0, b, azimuth + 90.0, 150, np.random.default_rng(4))
    out = _fit_step(
        registry, pts, expected_radius_um=10, expected_tilt_deg=tilt, expected_azimuth_deg=azimuth
    )
    assert out["half_axes_um"][1] == pytest.approx(b, abs=0.05)  # type: ignore[index]


@pytest.mark.parametrize("tilt", [30.0, 45.0, 65.0])
def test_a_round_ring_where_an_oblique_rim_is_expected_is_refused(registry, tilt: float) -> None:
    """A dust ring (round, 10 um) where the view says the rim is foreshortened to cos(tilt)."""
    pts = _ellipse_points((0.0, 0.0), 10.0, 10.0, 0.0, 120, np.random.default_rng(5))
    lo, hi = (math.cos(math.radians(tilt + 10)) - 0.03, math.cos(math.radians(tilt - 10)) + 0.03)
    with pytest.raises(
        FitError,
        match=rf"^ellipse fit: half-axes (9|10)(\.\d+)? x (9|10)(\.\d+)? at \(-?0\.\d+, -?0\.\d+\), axis ratio "
        rf"(0\.9\d\d|1\.000) outside the expected {lo:.3f} \.\. {hi:.3f} \(\d+ of 120 points\): not a circle seen "
        "from the side expected",
    ):
        _fit_step(registry, pts, expected_radius_um=10, expected_tilt_deg=tilt)


def test_the_foreshortened_rim_wins_over_a_round_ring_of_its_size(registry) -> None:
    """A 10 x 5 um rim (tilt 60 deg, 80 points) and, overlapping it, a round 10 um dust ring with
    more points (130): the size alone cannot tell them apart, the view can."""
    rng = np.random.default_rng(6)
    rim = _ellipse_points((20.0, 20.0), 10.0, 5.0, 30.0, 80, rng)
    ring = _ellipse_points((24.0, 18.0), 10.0, 10.0, 0.0, 130, rng)
    pts = np.vstack([rim, ring])
    blind = fit_ellipse(pts, ransac_threshold=0.3, major_half_axis_range=(8.0, 12.0))
    assert blind.half_axes[1] > 9.0  # the ring, by count
    out = _fit_step(registry, pts, expected_radius_um=10, expected_tilt_deg=60, expected_azimuth_deg=120)
    assert math.dist(out["center_px"], (20.0, 20.0)) < 0.05  # type: ignore[arg-type]
    assert out["inliers"] <= 84  # type: ignore[operator]


def test_a_rim_turned_the_wrong_way_is_refused(registry) -> None:
    """The right shape (tilt 50 deg) with its minor axis 40 deg from the normal's image direction."""
    b = 10.0 * math.cos(math.radians(50))
    pts = _ellipse_points((0.0, 0.0), 10.0, b, 90.0 + 40.0, 150, np.random.default_rng(7))
    with pytest.raises(
        FitError,
        match=r"^ellipse fit 'fit': half-axes (9|10)(\.\d+)? x 6\.\d+, its minor axis at 40\.\d deg, 40\.\d deg from the "
        r"expected 0\.0 deg \(allowed 1\d\.\d\): not a circle seen from the side expected",
    ):
        _fit_step(registry, pts, expected_radius_um=10, expected_tilt_deg=50, expected_azimuth_deg=0)


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ({"model": "circle", "expected_tilt_deg": 30}, "expected_tilt_deg is for an ellipse"),
        ({"model": "line", "expected_azimuth_deg": 30}, "expected_azimuth_deg is for an ellipse"),
        ({"model": "ellipse", "expected_azimuth_deg": 30}, "expected_azimuth_deg needs expected_tilt_deg"),
        ({"model": "ellipse", "expected_tilt_deg": 91}, "less than or equal to 90"),
    ],
)
def test_a_view_where_it_means_nothing_is_refused_when_the_recipe_is_checked(
    given: dict[str, object], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        FitParams(points=[(0.0, 0.0), (1.0, 1.0)], **given)  # type: ignore[arg-type]
