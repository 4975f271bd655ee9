"""Fits that know the size of what they fit: a circle's radius, an ellipse's major half-axis.

A circle seen from any side projects to an ellipse whose major half-axis is its radius. When the
points hold a second ring (a tube's end seen inside the sphere's disc, a dust ring, the bore's
bottom edge), RANSAC by count alone may give the consensus to the wrong one; drawing only
candidates of the known size gives it to the right one, and a fit of another size is refused.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from microalign.engine.errors import FitError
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
