"""Circle, ellipse and line fits: exact recovery (also far from the origin and at tiny scale),
the known biases of the algebraic circle fits, honest sigmas against Monte Carlo scatter, RANSAC
against gross outliers, and one FitError per degenerate input."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microalign.engine._core.errors import FitError, MeasurementError
from microalign.plugins.vision.fit import fit_circle, fit_ellipse, fit_line


def arc(center: tuple[float, float], radius: float, start_deg: float, span_deg: float, n: int) -> np.ndarray:
    t = np.radians(np.linspace(start_deg, start_deg + span_deg, n, endpoint=span_deg < 360))
    return np.asarray(center) + radius * np.column_stack([np.cos(t), np.sin(t)])


def ellipse_points(
    center: tuple[float, float], a: float, b: float, angle_deg: float, t: np.ndarray
) -> np.ndarray:
    th = math.radians(angle_deg)
    x, y = a * np.cos(t), b * np.sin(t)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    return np.asarray(center) + np.column_stack([x, y]) @ rot.T


def angle_diff_deg(a: float, b: float) -> float:
    """Difference of two axis angles, modulo 180 deg."""
    return abs((a - b + 90.0) % 180.0 - 90.0)


# ---------------------------------------------------------------------------------- circles


@dataclass(frozen=True)
class ExactCircle:
    id: str
    center: tuple[float, float]
    radius: float
    start_deg: float
    span_deg: float
    n: int


EXACT_CIRCLES = [
    ExactCircle("full-ring-at-origin", (0.0, 0.0), 1.0, 0.0, 360.0, 12),
    ExactCircle("short-arc-far-away", (1e4, -5e3), 250.0, 10.0, 100.0, 50),
    ExactCircle("tiny-scale", (3e-6, 1e-6), 2e-7, 30.0, 180.0, 20),
    ExactCircle("three-points", (5.0, -7.0), 3.0, 0.0, 240.0, 3),
]


@pytest.mark.parametrize("method", ["kasa", "pratt", "taubin", "hyper", "geometric"])
@pytest.mark.parametrize("case", EXACT_CIRCLES, ids=lambda c: c.id)
def test_an_exact_circle_is_recovered(case: ExactCircle, method: str) -> None:
    f = fit_circle(arc(case.center, case.radius, case.start_deg, case.span_deg, case.n), method=method)
    assert np.hypot(*np.subtract(f.center, case.center)) <= 1e-9 * case.radius
    assert abs(f.radius - case.radius) <= 1e-9 * case.radius
    assert np.max(np.abs(f.residuals)) <= 1e-9 * case.radius
    assert f.inliers.all() and f.method == method


@settings(max_examples=60, deadline=None)
@given(
    cx=st.floats(-1e4, 1e4),
    cy=st.floats(-1e4, 1e4),
    radius=st.floats(1e-3, 1e4),
    start=st.floats(0, 360),
    span=st.floats(30, 360),
    n=st.integers(4, 60),
)
def test_noise_free_circles_are_exact(
    cx: float, cy: float, radius: float, start: float, span: float, n: int
) -> None:
    f = fit_circle(arc((cx, cy), radius, start, span, n))
    # far-shifted points carry only ~16 digits of their absolute position
    tol = 1e-9 * radius + 1e-12 * max(abs(cx), abs(cy))
    assert np.hypot(f.center[0] - cx, f.center[1] - cy) <= tol
    assert abs(f.radius - radius) <= tol


def noisy_arc(seed: int, center: tuple[float, float], radius: float, span_deg: float, n: int, noise: float):
    rng = np.random.default_rng(seed)
    return arc(center, radius, 0.0, span_deg, n) + rng.normal(0.0, noise, (n, 2))


def test_kasa_shrinks_the_radius_on_a_partial_arc_and_hyper_does_not() -> None:
    """Expected bias on a 120 deg arc: Kasa about -29 s^2/R (-2.6 here), Hyper about 0."""
    radius, noise = 100.0, 3.0
    kasa, hyper = [], []
    for seed in range(200):
        p = noisy_arc(seed, (0.0, 0.0), radius, 120.0, 100, noise)
        kasa.append(fit_circle(p, method="kasa").radius - radius)
        hyper.append(fit_circle(p, method="hyper").radius - radius)
    kasa_bias, hyper_bias = float(np.mean(kasa)), float(np.mean(hyper))
    stderr = float(np.std(hyper)) / math.sqrt(len(hyper))
    print(f"radius bias over 200 trials: kasa {kasa_bias:+.3f}, hyper {hyper_bias:+.3f} (+-{stderr:.3f})")
    assert kasa_bias < -15 * stderr
    assert -0.7 * 29 * noise**2 / radius > kasa_bias > -1.3 * 29 * noise**2 / radius
    assert abs(hyper_bias) < 3 * stderr
    assert abs(hyper_bias) < 0.1 * abs(kasa_bias)


def test_pratt_and_hyper_give_the_same_centre_but_not_the_same_radius() -> None:
    p = noisy_arc(7, (40.0, -20.0), 30.0, 150.0, 80, 0.5)
    pratt, hyper = fit_circle(p, method="pratt"), fit_circle(p, method="hyper")
    assert np.allclose(pratt.center, hyper.center, rtol=0, atol=1e-9 * 30)
    assert abs(pratt.radius - hyper.radius) > 1e-6


def test_the_geometric_centre_sigma_matches_the_scatter_on_a_short_far_arc() -> None:
    """The bench's case: a 100 deg arc of radius 250 at (1e4, -5e3), noise 0.02 (same angles every
    trial, so that the sigma is one number to compare with the scatter)."""
    center = (1e4, -5e3)
    errors, sigmas, radius_err, radius_sig = [], [], [], []
    for seed in range(200):
        f = fit_circle(noisy_arc(seed, center, 250.0, 100.0, 200, 0.02))
        errors.append(np.subtract(f.center, center))
        sigmas.append(f.center_sigma)
        radius_err.append(f.radius - 250.0)
        radius_sig.append(f.radius_sigma)
    scatter, predicted = np.std(errors, axis=0), np.mean(sigmas, axis=0)
    print(
        f"centre scatter {scatter} vs sigma {predicted}; radius {np.std(radius_err):.4f} vs {np.mean(radius_sig):.4f}"
    )
    assert np.all(np.abs(scatter / predicted - 1) < 0.2)
    assert abs(np.std(radius_err) / np.mean(radius_sig) - 1) < 0.2
    assert np.all(np.abs(np.mean(errors, axis=0)) < 3 * predicted / math.sqrt(200))


def with_outliers(p: np.ndarray, fraction: float, seed: int, center, spread: float):
    rng = np.random.default_rng(seed)
    bad = rng.random(len(p)) < fraction
    q = p.copy()
    q[bad] = np.asarray(center) + rng.uniform(-spread, spread, (int(bad.sum()), 2))
    return q, bad


@pytest.mark.parametrize("method", ["geometric", "hyper"])
def test_ransac_recovers_the_circle_through_30_percent_outliers(method: str) -> None:
    center = (1e4, -5e3)
    clean = noisy_arc(3, center, 250.0, 100.0, 300, 0.02)
    p, bad = with_outliers(clean, 0.3, 4, center, 300.0)
    with pytest.raises(AssertionError):  # without RANSAC the outliers ruin the fit
        assert np.hypot(*np.subtract(fit_circle(p, method=method).center, center)) < 1.0
    f = fit_circle(p, method=method, ransac_threshold=0.1, seed=5)
    err = np.subtract(f.center, center)
    assert np.all(np.abs(err) < 4 * np.asarray(f.center_sigma))
    assert np.mean(f.inliers == ~bad) > 0.99
    assert f.residuals.shape == (len(p),) and f.inliers.shape == (len(p),)
    assert f.rms < 0.03
    again = fit_circle(p, method=method, ransac_threshold=0.1, seed=5)
    assert again.center == f.center  # seeded: deterministic


@dataclass(frozen=True)
class BadInput:
    id: str
    points: list[list[float]]
    message: str
    ransac_threshold: float | None = None


LINE_OF_POINTS = [[float(i), 2.0 * i + 1.0] for i in range(6)]
SPARSE_CIRCLE = [[10 * math.cos(t), 10 * math.sin(t)] for t in np.linspace(0, 3, 5)] + [
    [float(x), float(y)] for x, y in np.random.default_rng(0).uniform(-100, 100, (45, 2))
]

BAD_CIRCLES = [
    BadInput("two-points", [[0, 0], [1, 1]], "circle fit needs at least 3 points, got 2"),
    BadInput("non-finite", [[0, 0], [1, math.nan], [2, 1], [3, math.inf]], "2 of 4 points have non-finite"),
    BadInput("coincident", [[1e4, 5.0]] * 4, "all 4 points coincide"),
    BadInput("collinear", LINE_OF_POINTS, "the 6 points are collinear"),
    BadInput("bad-shape", [[0, 0, 0], [1, 1, 1], [2, 0, 1]], "expected points of shape (N, 2)"),
    BadInput("ransac-too-few", SPARSE_CIRCLE, "lie within the threshold", ransac_threshold=1e-3),
    BadInput("ransac-bad-threshold", [*LINE_OF_POINTS[:3], [0, 5]], "must be positive", ransac_threshold=0.0),
]


@pytest.mark.parametrize("case", BAD_CIRCLES, ids=lambda c: c.id)
def test_degenerate_circle_input_raises_fit_error(case: BadInput) -> None:
    with pytest.raises(FitError, match="circle") as info:
        fit_circle(case.points, ransac_threshold=case.ransac_threshold)
    assert case.message in str(info.value)
    assert isinstance(info.value, MeasurementError)


def test_ransac_rejects_a_consensus_below_the_inlier_fraction() -> None:
    points = arc((0.0, 0.0), 10.0, 0.0, 180.0, 10).tolist() + SPARSE_CIRCLE[5:]
    with pytest.raises(
        FitError, match=r"only \d+ of 55 points lie within the threshold \(need at least 3 and 20%\)"
    ):
        fit_circle(points, ransac_threshold=0.01)
    fit_circle(points, ransac_threshold=0.01, min_inlier_fraction=0.1)  # allowed when asked for


# ---------------------------------------------------------------------------------- ellipses


@dataclass(frozen=True)
class ExactEllipse:
    id: str
    center: tuple[float, float]
    a: float
    b: float
    angle_deg: float
    expect_half_axes: tuple[float, float]
    expect_angle_deg: float
    span_deg: float = 360.0


EXACT_ELLIPSES = [
    ExactEllipse("axis-aligned", (0.0, 0.0), 2.0, 1.0, 0.0, (2.0, 1.0), 0.0),
    ExactEllipse("rotated-far", (1e4, -5e3), 30.0, 15.0, 35.0, (30.0, 15.0), 35.0),
    ExactEllipse("angle-wraps", (5.0, 5.0), 30.0, 15.0, 100.0, (30.0, 15.0), -80.0),
    ExactEllipse("axes-swapped", (5.0, 5.0), 10.0, 20.0, 10.0, (20.0, 10.0), -80.0),
    ExactEllipse("vertical", (0.0, 0.0), 3.0, 1.0, 90.0, (3.0, 1.0), 90.0),
    ExactEllipse("tiny-half-arc", (1e-5, 2e-5), 3e-7, 2e-7, -20.0, (3e-7, 2e-7), -20.0, 180.0),
]


@pytest.mark.parametrize("method", ["direct", "geometric"])
@pytest.mark.parametrize("case", EXACT_ELLIPSES, ids=lambda c: c.id)
def test_an_exact_ellipse_is_recovered(case: ExactEllipse, method: str) -> None:
    t = np.radians(np.linspace(0, case.span_deg, 40, endpoint=case.span_deg < 360))
    f = fit_ellipse(ellipse_points(case.center, case.a, case.b, case.angle_deg, t), method=method)
    tol = 1e-9 * case.a
    assert np.hypot(*np.subtract(f.center, case.center)) <= tol
    assert np.allclose(f.half_axes, case.expect_half_axes, rtol=1e-9, atol=0)
    assert abs(f.angle_deg - case.expect_angle_deg) < 1e-7
    assert -90 < f.angle_deg <= 90 and f.half_axes[0] >= f.half_axes[1]
    assert np.max(np.abs(f.residuals)) <= tol


@settings(max_examples=25, deadline=None)
@given(
    cx=st.floats(-1e3, 1e3),
    cy=st.floats(-1e3, 1e3),
    a=st.floats(1.0, 100.0),
    ratio=st.floats(0.2, 0.95),
    angle=st.floats(-180, 180),
    n=st.integers(6, 80),
)
def test_noise_free_ellipses_are_exact(
    cx: float, cy: float, a: float, ratio: float, angle: float, n: int
) -> None:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.1
    f = fit_ellipse(ellipse_points((cx, cy), a, ratio * a, angle, t))
    assert np.hypot(f.center[0] - cx, f.center[1] - cy) <= 1e-8 * a
    assert np.allclose(f.half_axes, (a, ratio * a), rtol=1e-8)
    assert angle_diff_deg(f.angle_deg, angle) < 1e-6


def test_the_ellipse_centre_is_good_to_a_hundredth_of_a_pixel_and_its_sigma_is_honest() -> None:
    """The hole rim's case: full ring, axis ratio 0.5, semi-axes 30 and 15 px, 200 points with
    0.05 px noise (the same angles every trial)."""
    center = (612.3, 401.7)
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    clean = ellipse_points(center, 30.0, 15.0, 25.0, t)
    errors, sigmas = [], []
    for seed in range(100):
        p = clean + np.random.default_rng(seed).normal(0, 0.05, clean.shape)
        f = fit_ellipse(p)
        errors.append(np.subtract(f.center, center))
        sigmas.append(f.center_sigma)
    errors_a = np.asarray(errors)
    scatter, predicted = errors_a.std(axis=0), np.mean(sigmas, axis=0)
    rms = float(np.sqrt(np.mean(np.sum(errors_a**2, axis=1))))
    print(
        f"ellipse centre: rms error {rms:.4f} px, max {np.max(np.abs(errors_a)):.4f}; scatter {scatter} vs sigma {predicted}"
    )
    assert rms < 0.01
    assert np.all(np.abs(scatter / predicted - 1) < 0.25)


def test_ellipse_ransac_recovers_the_ellipse_through_30_percent_outliers() -> None:
    center = (500.0, 300.0)
    t = np.random.default_rng(1).uniform(0, 2 * np.pi, 250)
    clean = ellipse_points(center, 30.0, 15.0, -40.0, t) + np.random.default_rng(2).normal(0, 0.05, (250, 2))
    p, bad = with_outliers(clean, 0.3, 3, center, 40.0)
    f = fit_ellipse(p, ransac_threshold=0.25, seed=1)
    assert np.all(np.abs(np.subtract(f.center, center)) < 4 * np.asarray(f.center_sigma))
    assert np.mean(f.inliers == ~bad) > 0.98
    assert angle_diff_deg(f.angle_deg, -40.0) < 0.5


TS = np.linspace(-1.5, 1.5, 40)
BAD_ELLIPSES = [
    BadInput("four-points", [[0, 0], [1, 0], [0, 1], [1, 1]], "ellipse fit needs at least 5 points, got 4"),
    BadInput("collinear", LINE_OF_POINTS, "the 6 points are collinear"),
    BadInput("coincident", [[2.0, 3.0]] * 6, "all 6 points coincide"),
    BadInput(
        "hyperbola", np.column_stack([np.cosh(TS), np.sinh(TS)]).tolist(), "hyperbola, parabola or line pair"
    ),
    BadInput(
        "line-pair", np.vstack([np.column_stack([TS, TS]), np.column_stack([TS, -TS])]).tolist(), "line pair"
    ),
    BadInput("parabola", np.column_stack([TS, TS * TS]).tolist(), "open curve"),
    BadInput("ransac-too-few", SPARSE_CIRCLE, "lie within the threshold", ransac_threshold=1e-3),
]


@pytest.mark.parametrize("case", BAD_ELLIPSES, ids=lambda c: c.id)
def test_degenerate_ellipse_input_raises_fit_error(case: BadInput) -> None:
    with pytest.raises(FitError, match="ellipse") as info:
        fit_ellipse(case.points, ransac_threshold=case.ransac_threshold)
    assert case.message in str(info.value)


def test_a_too_short_noisy_arc_is_refused_not_fitted_wildly() -> None:
    rng = np.random.default_rng(1)
    t = np.radians(rng.uniform(0, 30, 100)) + rng.uniform(0, 6.3)
    p = ellipse_points((0.0, 0.0), 30.0, 15.0, 0.0, t) + rng.normal(0, 0.05, (100, 2))
    with pytest.raises(FitError, match="too short to determine an ellipse"):
        fit_ellipse(p)


# ---------------------------------------------------------------------------------- lines


def noisy_line(seed: int, n: int, noise: float, offset=(1e5, -2e5), angle_deg: float = 17.0):
    rng = np.random.default_rng(seed)
    d = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    t = np.linspace(-40, 40, n)
    return np.asarray(offset) + t[:, None] * d + rng.normal(0, noise, n)[:, None] * np.array([-d[1], d[0]]), d


def test_an_exact_line_is_recovered_far_from_the_origin() -> None:
    p, d = noisy_line(0, 10, 0.0)
    f = fit_line(p)
    assert abs(abs(float(np.dot(f.direction, d))) - 1) < 1e-15
    assert math.isclose(math.hypot(*f.direction), 1.0, rel_tol=1e-15)
    assert np.max(np.abs(f.residuals)) < 1e-9
    # the point lies on the line through the data
    dp = np.subtract(f.point, p[0])
    assert abs(dp[0] * d[1] - dp[1] * d[0]) < 1e-9


def test_line_residuals_are_signed_to_the_left_of_the_direction() -> None:
    f = fit_line([[0, 0], [1, 0], [2, 0], [1, 1], [1, -1.0]], weights=[1, 1, 1, 0, 0])
    left = np.sign(f.direction[0])  # +1 when the direction is +x: then +y is to the left
    assert f.residuals[3] == pytest.approx(left * 1.0) and f.residuals[4] == pytest.approx(-left * 1.0)
    assert f.rms == pytest.approx(0.0, abs=1e-12)


def test_line_sigmas_match_the_scatter() -> None:
    angles, offsets, angle_sig, offset_sig = [], [], [], []
    for seed in range(200):
        p, d = noisy_line(seed, 60, 0.1)
        f = fit_line(p)
        u = np.sign(np.dot(f.direction, d)) * np.asarray(f.direction)
        angles.append(math.degrees(math.atan2(u[1], u[0])) - 17.0)
        offsets.append(float(np.dot(np.subtract(f.point, (1e5, -2e5)), [-d[1], d[0]])))
        angle_sig.append(f.angle_sigma_deg)
        offset_sig.append(f.offset_sigma)
    print(
        f"line: angle {np.std(angles):.5f} vs {np.mean(angle_sig):.5f} deg, offset {np.std(offsets):.5f} vs {np.mean(offset_sig):.5f}"
    )
    assert abs(np.std(angles) / np.mean(angle_sig) - 1) < 0.2
    assert abs(np.std(offsets) / np.mean(offset_sig) - 1) < 0.2


def test_weights_are_relative_and_a_zero_weight_removes_a_point() -> None:
    p, _ = noisy_line(1, 30, 0.1)
    p_out = np.vstack([p, p[0] + [0.0, 50.0]])
    w = np.r_[np.ones(30), 0.0]
    f0, f1, f2 = fit_line(p), fit_line(p_out, weights=w), fit_line(p_out, weights=7.5 * w)
    assert np.allclose(f0.point, f1.point, rtol=0, atol=1e-9) and np.allclose(f0.direction, f1.direction)
    assert f1.angle_sigma_deg == pytest.approx(f2.angle_sigma_deg) and f1.offset_sigma == pytest.approx(
        f0.offset_sigma
    )
    assert abs(f1.residuals[-1]) > 40  # residuals cover every point


def test_line_ransac_recovers_the_line_through_30_percent_outliers() -> None:
    clean, d = noisy_line(2, 200, 0.05)
    p, bad = with_outliers(clean, 0.3, 5, (1e5, -2e5), 40.0)
    f = fit_line(p, ransac_threshold=0.2)
    assert np.mean(f.inliers == ~bad) > 0.98
    assert abs(abs(float(np.dot(f.direction, d))) - 1) < 1e-6
    offset = float(np.dot(np.subtract(f.point, (1e5, -2e5)), [-d[1], d[0]]))
    assert abs(offset) < 4 * f.offset_sigma


BAD_LINES = [
    BadInput("one-point", [[0, 0]], "line fit needs at least 2 points, got 1"),
    BadInput("coincident", [[1e3, 1e3]] * 3, "all 3 points coincide"),
    BadInput("non-finite", [[0, 0], [1, math.nan], [2, 2]], "1 of 3 points have non-finite"),
    BadInput("ransac-too-few", SPARSE_CIRCLE, "lie within the threshold", ransac_threshold=1e-6),
]


@pytest.mark.parametrize("case", BAD_LINES, ids=lambda c: c.id)
def test_degenerate_line_input_raises_fit_error(case: BadInput) -> None:
    with pytest.raises(FitError, match="line") as info:
        fit_line(case.points, ransac_threshold=case.ransac_threshold)
    assert case.message in str(info.value)


@pytest.mark.parametrize(
    ("weights", "message"),
    [([1.0, -1.0, 1.0], "weights must be 3 finite values >= 0"), ([1.0, 0.0, 0.0], "non-zero weight, got 1")],
    ids=["negative", "one-weighted"],
)
def test_bad_line_weights_raise_fit_error(weights: list[float], message: str) -> None:
    with pytest.raises(FitError, match=message):
        fit_line([[0, 0], [1, 1], [2, 0]], weights=weights)
