"""The fits that run on scipy.optimize.least_squares and scipy.special.erf: recovery of a known truth
(exactly without noise, within a few reported sigmas with it) and invariance of the results under
the transformations that must not change them (shift, scale, rotation of the inputs). The old
hand-written solvers met the same bounds; these tests keep the scipy ones to them."""

from __future__ import annotations

import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "sim"))

from simhelpers import QUIET, build_rig, ncdf

from microalign.engine._core.errors import FitError
from microalign.plugins.geometry.calibrate import _right_jacobian, _rodrigues, solve_camera
from microalign.plugins.vision.fit import fit_circle, fit_ellipse
from microalign.plugins.vision.lsq import levenberg_marquardt
from microalign.plugins.vision.tip import _ncdf, _Patch, locate_tip


def ring(center, a: float, b: float, angle_deg: float, t: np.ndarray) -> np.ndarray:
    th = math.radians(angle_deg)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    return np.asarray(center) + np.column_stack([a * np.cos(t), b * np.sin(t)]) @ rot.T


# ------------------------------------------------------------------------------ the shared solver


def test_an_invalid_trial_point_is_refused_not_fatal() -> None:
    """``fun`` returns None where the model is undefined: the first Gauss-Newton step from 10
    lands at x < 0, and the solver must shorten it, not stop, and reach the minimum at 2."""

    def fun(x: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        if x[0] <= 0:
            return None
        return np.array([math.log(x[0] / 2.0)]), np.array([[1.0 / x[0]]])

    x, iterations = levenberg_marquardt(fun, np.array([10.0]))
    assert x[0] == pytest.approx(2.0, rel=1e-12)
    assert iterations >= 2


def test_an_invalid_start_and_no_convergence_raise_fit_error() -> None:
    def rosenbrock(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]]), np.array([[-20 * x[0], 10.0], [-1.0, 0.0]])

    with pytest.raises(FitError, match="starting point is invalid"):
        levenberg_marquardt(lambda x: None, np.zeros(2))
    with pytest.raises(FitError, match="did not converge in 3 evaluations"):
        levenberg_marquardt(rosenbrock, np.array([-1.2, 1.0]), max_iter=3)
    x, _ = levenberg_marquardt(rosenbrock, np.array([-1.2, 1.0]))
    assert np.allclose(x, 1.0, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------ circles, ellipses


@pytest.mark.parametrize("seed", range(5))
def test_noisy_circles_land_within_their_sigmas_and_exact_ones_on_the_truth(seed: int) -> None:
    rng = np.random.default_rng(seed)
    center, radius = rng.uniform(-500, 500, 2), float(10 ** rng.uniform(0, 3))
    t = np.radians(rng.uniform(0, 360) + np.sort(rng.uniform(0, rng.uniform(90, 360), 80)))
    clean = ring(center, radius, radius, 0.0, t)
    exact = fit_circle(clean)
    assert np.hypot(*np.subtract(exact.center, center)) <= 1e-10 * radius + 1e-13 * 500
    assert abs(exact.radius - radius) <= 1e-10 * radius + 1e-13 * 500
    f = fit_circle(clean + rng.normal(0, 1e-3 * radius, clean.shape))
    assert np.all(np.abs(np.subtract(f.center, center)) < 5 * np.asarray(f.center_sigma))
    assert abs(f.radius - radius) < 5 * f.radius_sigma
    assert f.iterations >= 1


def test_the_circle_fit_moves_and_scales_with_its_points() -> None:
    rng = np.random.default_rng(3)
    p = ring((0.0, 0.0), 1.0, 1.0, 0.0, np.radians(np.sort(rng.uniform(0, 150, 60))))
    p = p + rng.normal(0, 0.01, p.shape)
    base = fit_circle(p)
    for shift, scale in (((1e4, -3e3), 1.0), ((0.0, 0.0), 250.0), ((-7.5, 2.0), 1e-3)):
        f = fit_circle(np.asarray(shift) + scale * p)
        assert np.allclose(
            f.center, np.asarray(shift) + scale * np.asarray(base.center), rtol=0, atol=1e-9 * scale
        )
        assert f.radius == pytest.approx(scale * base.radius, rel=1e-9)
        assert np.allclose(f.center_sigma, scale * np.asarray(base.center_sigma), rtol=1e-6)
        assert f.radius_sigma == pytest.approx(scale * base.radius_sigma, rel=1e-6)


@pytest.mark.parametrize("ratio", [0.4, 0.8, 0.99])
def test_noisy_ellipses_land_within_their_sigmas(ratio: float) -> None:
    rng = np.random.default_rng(int(100 * ratio))
    t = np.sort(rng.uniform(0, 2 * np.pi, 150))
    a = 40.0
    p = ring((300.0, 200.0), a, ratio * a, 30.0, t) + rng.normal(0, 0.05, (150, 2))
    f = fit_ellipse(p)
    assert np.all(np.abs(np.subtract(f.center, (300.0, 200.0))) < 5 * np.asarray(f.center_sigma))
    assert np.all(np.abs(np.subtract(f.half_axes, (a, ratio * a))) < 5 * np.asarray(f.half_axes_sigma))


def test_the_ellipse_fit_moves_scales_and_turns_with_its_points() -> None:
    rng = np.random.default_rng(4)
    p = ring((0.0, 0.0), 2.0, 1.0, 20.0, np.sort(rng.uniform(0, 2 * np.pi, 80))) + rng.normal(
        0, 0.01, (80, 2)
    )
    base = fit_ellipse(p)
    for shift, scale, turn_deg in (
        ((5e3, 1e3), 1.0, 0.0),
        ((0.0, 0.0), 30.0, 0.0),
        ((10.0, -4.0), 3.0, 50.0),
    ):
        th = math.radians(turn_deg)
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        f = fit_ellipse(np.asarray(shift) + scale * p @ rot.T)
        expect = np.asarray(shift) + scale * rot @ np.asarray(base.center)
        assert np.allclose(f.center, expect, rtol=0, atol=1e-8 * scale)
        assert np.allclose(f.half_axes, scale * np.asarray(base.half_axes), rtol=1e-8)
        assert abs((f.angle_deg - base.angle_deg - turn_deg + 90.0) % 180.0 - 90.0) < 1e-6
        assert np.allclose(
            f.center_sigma[0] ** 2 + f.center_sigma[1] ** 2,
            scale**2 * np.sum(np.square(base.center_sigma)),
            rtol=1e-5,
        )


# ------------------------------------------------------------------------------ the tip


def test_the_normal_cdf_matches_the_standard_library_erf() -> None:
    x = np.linspace(-9.0, 9.0, 2001).reshape(3, 667)
    expect = np.vectorize(lambda v: 0.5 * (1.0 + math.erf(v / math.sqrt(2.0))))(x)
    got = _ncdf(x)
    assert got.shape == x.shape
    assert np.max(np.abs(got - expect)) < 1e-15
    assert np.max(np.abs(got - ncdf(x))) < 1e-7  # the tests' independent erfc


def step_profile(m0: float, a0: float, s: float, c: float, s1: float, noise: float, seed: int):
    """The integrated darkness the step fit models, on the patch's grid (0.25 px of 0.31 um)."""
    a = np.arange(-90, 117) * 0.0775
    m = m0 * ncdf((a - a0) / np.maximum(s + s1 * (a - a0), 0.05)) + c
    return types.SimpleNamespace(
        a=a, mass=m + np.random.default_rng(seed).normal(0, noise, len(a)), radius=8.5
    )


@pytest.mark.parametrize(
    "truth", [(2.9, 0.0, 0.45, 0.0, -0.08), (3.5, 1.3, 0.9, 0.02, 0.04), (2.2, -1.1, 0.3, -0.01, 0.0)]
)
def test_the_step_fit_recovers_a_synthetic_profile(truth: tuple[float, float, float, float, float]) -> None:
    exact = _Patch.step_fit(step_profile(*truth, noise=0.0, seed=0))  # type: ignore[arg-type]
    assert np.allclose([exact.m0, exact.a0, exact.s, exact.c, exact.s1], truth, rtol=0, atol=1e-6)
    errors = []
    for seed in range(20):
        f = _Patch.step_fit(step_profile(*truth, noise=0.003, seed=seed))  # type: ignore[arg-type]
        errors.append(f.a0 - truth[1])
    # the step's position to ~1/1000 um from a profile with 0.3 % noise, and unbiased
    assert float(np.std(errors)) < 2e-3
    assert abs(float(np.mean(errors))) < 3 * float(np.std(errors)) / math.sqrt(20) + 1e-4


def test_the_step_fit_follows_a_shifted_profile() -> None:
    base = _Patch.step_fit(step_profile(2.9, 0.2, 0.5, 0.01, -0.05, 0.002, 1))  # type: ignore[arg-type]
    moved = step_profile(2.9, 0.2, 0.5, 0.01, -0.05, 0.002, 1)
    moved.a = moved.a + 0.8  # the same samples, 0.8 um further along
    f = _Patch.step_fit(moved)  # type: ignore[arg-type]
    assert f.a0 == pytest.approx(base.a0 + 0.8, abs=1e-6)
    assert f.s == pytest.approx(base.s, abs=1e-6)


def test_the_tip_moves_with_the_image() -> None:
    """The noise-free simulated tip, then the same frame shifted by whole pixels (roi, excluded
    circle and hint shifted too): the tip moves by exactly that, and stays on the truth."""
    rig = build_rig(dict(QUIET))
    t = rig.truth()
    cam = t["cameras"]["L"]
    img = rig.grab_at("L", cam["focus_tube_tip_um"])
    (cu, cv), r = cam["sphere_centre_px"], cam["sphere_radius_px"][0]
    w, h = cam["image_size_px"]
    u, v = cam["tube_tip_px"]
    box = (int(u) - 150, int(v) - 120, int(u) + 150, int(v) + 500)
    kw = {
        "scale_um_per_px": tuple(cam["scale_um_per_px"]),
        "direction_hint": ((w - 1) / 2 - cu, (h - 1) / 2 - cv),
    }
    base = locate_tip(img, roi=box, exclude_circle=((cu, cv), r + 30), **kw)
    assert math.hypot(base.tip_px[0] - u, base.tip_px[1] - v) < 0.01
    du, dv = 7, -5
    moved = np.roll(img, (dv, du), axis=(0, 1))
    box2 = (box[0] + du, box[1] + dv, box[2] + du, box[3] + dv)
    f = locate_tip(moved, roi=box2, exclude_circle=((cu + du, cv + dv), r + 30), **kw)
    assert np.allclose(np.subtract(f.tip_px, base.tip_px), (du, dv), rtol=0, atol=1e-3)
    assert f.along_sigma_px == pytest.approx(base.along_sigma_px, rel=1e-3)


# ------------------------------------------------------------------------------ calibration


def test_the_right_jacobian_maps_rotation_vector_changes() -> None:
    """``exp([w + dw]) = exp([w]) exp([J_r(w) dw])`` to first order, checked by central differences
    (large and tiny rotations: the series branch too)."""
    for w in (np.array([0.4, -0.9, 0.3]), np.array([2e-9, -1e-9, 3e-9])):
        h = 1e-6
        for j in range(3):
            dw = np.zeros(3)
            dw[j] = h
            delta = _rodrigues(w).T @ (_rodrigues(w + dw) - _rodrigues(w - dw)) / (2 * h)
            axis = np.array([delta[2, 1], delta[0, 2], delta[1, 0]])
            assert np.allclose(axis, _right_jacobian(w)[:, j], rtol=0, atol=1e-8)


def random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def camera_data(rot: np.ndarray, p: np.ndarray, scales: tuple[float, float], noise: float, seed: int):
    rng = np.random.default_rng(seed)
    uv = np.column_stack([320.0 + p @ rot[:, 0] / scales[0], 240.0 + p @ rot[:, 1] / scales[1]])
    return uv + rng.normal(0, noise, uv.shape), 100.0 + p @ rot[:, 2] + rng.normal(0, 0.2, len(p))


@pytest.mark.parametrize("seed", range(4))
def test_calibrations_land_within_their_sigmas(seed: int) -> None:
    rot, scales = random_rotation(seed), (0.31, 0.33)
    p = np.random.default_rng(seed).uniform(-50, 50, (12, 3)) + 4000.0
    exact_uv, _ = camera_data(rot, p, scales, 0.0, seed)
    exact = solve_camera("L", p, exact_uv)
    assert np.abs(exact.camera.rotation - rot).max() < 1e-9
    assert np.allclose(exact.camera.scale_um_per_px, scales, rtol=1e-9)
    uv, f = camera_data(rot, p, scales, 0.05, seed)
    for focus in (None, f):
        cal = solve_camera("L", p, uv, focus_um=focus)
        got = cal.camera.rotation
        err = np.degrees(
            np.arctan2(np.linalg.norm(np.cross(got.T, rot.T), axis=1), np.sum(got * rot, axis=0))
        )
        assert np.all(err < 5 * np.asarray(cal.axis_sigma_deg))
        rel = np.abs(np.asarray(cal.camera.scale_um_per_px) / scales - 1) * 100
        assert np.all(rel < 5 * np.asarray(cal.scale_sigma_pct))


def test_the_calibration_turns_and_moves_with_the_manipulator_frame() -> None:
    """Positions given in a frame turned by Q and shifted: the camera's axes turn by Q, the scales,
    residuals and sigmas stay; the positions in mm instead of um scale the scales by 1000."""
    rot, scales = random_rotation(11), (0.31, 0.313)
    p = np.random.default_rng(11).uniform(-40, 40, (15, 3))
    uv, f = camera_data(rot, p, scales, 0.05, 11)
    base = solve_camera("L", p, uv, focus_um=f)
    q = random_rotation(12)
    turned = solve_camera("L", (p + 2500.0) @ q.T, uv, focus_um=f)
    assert np.allclose(turned.camera.rotation, q @ base.camera.rotation, rtol=0, atol=1e-9)
    assert np.allclose(turned.camera.scale_um_per_px, base.camera.scale_um_per_px, rtol=1e-9)
    assert np.allclose(turned.residuals_px, base.residuals_px, rtol=0, atol=1e-8)
    assert np.allclose(turned.axis_sigma_deg, base.axis_sigma_deg, rtol=1e-6)
    mm = solve_camera("L", p / 1000.0, uv)
    um = solve_camera("L", p, uv)
    assert np.allclose(np.asarray(mm.camera.scale_um_per_px) * 1000.0, um.camera.scale_um_per_px, rtol=1e-9)
    assert np.allclose(mm.camera.rotation, um.camera.rotation, rtol=0, atol=1e-9)
    assert np.allclose(mm.scale_sigma_pct, um.scale_sigma_pct, rtol=1e-6)
