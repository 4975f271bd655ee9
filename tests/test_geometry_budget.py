"""The error budget of a pose measurement (plugins/geometry/budget.py) against the
figures and sensitivities of docs/method.md.

The paper's tube example uses the printed matrices (R_R corrected to 0.482) as printed, with a
loose ``orthonormal_tol``, as tests/test_geometry_pose.py does; the sensitivities ("vertical
hole, paper geometry") use their nearest rotations, the simulated bench's calibration.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from microalign.plugins.geometry.budget import error_budget, shifted_error_deg
from microalign.plugins.geometry.camera import CameraModel, angle_between_deg
from microalign.plugins.geometry.pose import measure_pose, monte_carlo_error_deg, worst_case_error_deg

R_L = [[-0.999, 0.012, -0.054], [-0.051, -0.514, 0.856], [-0.019, 0.858, 0.514]]
R_R = [[0.031, 0.482, -0.876], [-0.999, 0.010, -0.033], [0.012, 0.876, 0.482]]  # 0.0482 -> 0.482
K_L, K_R = (0.310, 0.313), (0.310, 0.311)
TUBE = ((16.0, -623.0), (-12.0, -660.0))

HALF_NORMAL_MEAN = math.sqrt(2 / math.pi)  # E|z| for z ~ N(0, 1)
RAYLEIGH_MEAN = math.sqrt(math.pi / 2)  # E|(z1, z2)| for two independent N(0, 1)


def polar(m: list[list[float]]) -> np.ndarray:
    u, _, vt = np.linalg.svd(np.array(m))
    return u @ vt


def printed() -> tuple[CameraModel, CameraModel]:
    return (
        CameraModel("L", np.array(R_L), K_L, orthonormal_tol=0.02),
        CameraModel("R", np.array(R_R), K_R, orthonormal_tol=0.02),
    )


def nearest() -> tuple[CameraModel, CameraModel]:
    return CameraModel("L", polar(R_L), K_L), CameraModel("R", polar(R_R), K_R)


def vertical_hole(cams: tuple[CameraModel, CameraModel]) -> tuple[np.ndarray, np.ndarray]:
    """Image vectors of a vertical hole seen from the sphere centre, 249.8 um long (docs/method.md)."""
    v = np.array([0.0, 0.0, 249.8])
    return cams[0].world_to_image(v), cams[1].world_to_image(v)


def rotated(cam: CameraModel, w_deg: np.ndarray) -> CameraModel:
    """``cam`` with its rotation turned by the small rotation ``w_deg`` about its own n, o, a
    (written independently of the code under test: Rodrigues via the matrix exponential series)."""
    w = np.radians(w_deg)
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    exp = np.eye(3)
    term = np.eye(3)
    for i in range(1, 20):
        term = term @ k / i
        exp = exp + term
    return CameraModel(cam.name, cam.rotation @ exp, cam.scale_um_per_px)


def unit_directions(count: int, seed: int) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_the_papers_plus4_figure() -> None:
    """docs/method.md: (16, -623) L, (-12, -660) R, +4 px on all four: 0.4349 deg (paper 0.4354)."""
    assert shifted_error_deg(printed(), TUBE) == pytest.approx(0.4349, abs=0.0001)
    assert shifted_error_deg(printed(), TUBE, (4.0, 4.0, 4.0, 4.0)) == shifted_error_deg(printed(), TUBE)
    assert shifted_error_deg(printed(), TUBE, (0.0, 0.0, 0.0, 0.0)) == 0.0


def test_the_worst_case_of_the_tube_example() -> None:
    """docs/method.md: the worst case over the 16 sign combinations of +-4 px is 0.462 deg, above
    +4 on all four."""
    budget = error_budget(printed(), TUBE, samples=100)
    assert budget.worst_case_deg == pytest.approx(0.462, abs=0.001)
    assert budget.worst_case_deg == worst_case_error_deg(printed(), TUBE, 4.0)
    by_hand = max(shifted_error_deg(printed(), TUBE, s) for s in itertools.product((-4.0, 4.0), repeat=4))
    assert budget.worst_case_deg == pytest.approx(by_hand, abs=1e-12)
    assert budget.e_px == 4.0


def test_point_noise_alone_gives_methods_sensitivity() -> None:
    """docs/method.md: 0.1 px sigma on each point gives 0.013 deg mean pose error (vertical hole). With
    the calibration exact the budget's point Monte-Carlo is pose.monte_carlo_error_deg itself
    (same draws for the same seed)."""
    cams = nearest()
    images = vertical_hole(cams)
    budget = error_budget(cams, images, sigma_px=0.1, samples=4000, seed=1)
    assert budget.points_only_mean_deg == pytest.approx(0.013, abs=0.0015)
    mean, p95, worst = monte_carlo_error_deg(cams, images, 0.1, n=4000, seed=1)
    assert budget.points_only_mean_deg == pytest.approx(mean, rel=1e-12)
    # nothing else switched on: the combined run is the points-only run
    assert budget.monte_carlo_mean_deg == pytest.approx(mean, rel=1e-12)
    assert budget.monte_carlo_p95_deg == pytest.approx(p95, rel=1e-12)
    assert budget.monte_carlo_max_deg == pytest.approx(worst, rel=1e-12)
    assert budget.calibration_only_mean_deg == 0.0
    assert budget.samples == 4000


def test_a_rotation_error_of_01_deg_gives_methods_figures() -> None:
    """docs/method.md: a 0.1 deg error in one camera's rotation gives up to 0.10 deg, in both up
    to 0.14 deg.

    What is compared: (1) "up to" is checked directly: a fixed 0.1 deg rotation of one camera
    (of both) about the worst of many axes, measured with measure_pose. (2) The budget's
    calibration-only mean for a per-axis sigma of 0.1 deg: a camera's rotation error moves the
    pose almost only along one direction with gain 1.0 (about-n rotations do nothing, o and a
    combine to the 0.10 deg), so its error is |z| 0.10 deg, whose mean is sqrt(2/pi) 0.10 =
    0.080 deg; the two cameras push along perpendicular directions (0.14 = sqrt(2) 0.10), so
    with both the error is Rayleigh with mean sqrt(pi/2) 0.10 = 0.125 deg."""
    cams = nearest()
    images = vertical_hole(cams)
    nominal = measure_pose(cams, images).vector

    def error(left: CameraModel, right: CameraModel) -> float:
        return angle_between_deg(measure_pose((left, right), images).vector, nominal)

    axes = unit_directions(400, seed=2)
    one_left = max(error(rotated(cams[0], 0.1 * d), cams[1]) for d in axes)
    one_right = max(error(cams[0], rotated(cams[1], 0.1 * d)) for d in axes)
    both = max(
        error(rotated(cams[0], 0.1 * d), rotated(cams[1], 0.1 * e)) for d in axes[:80] for e in axes[:80]
    )
    assert one_left == pytest.approx(0.10, abs=0.005)
    assert one_right == pytest.approx(0.10, abs=0.005)
    assert both == pytest.approx(0.14, abs=0.01)
    assert error(rotated(cams[0], np.array([0.1, 0.0, 0.0])), cams[1]) < 0.002  # about n: nothing

    left_only = error_budget(cams, images, sigma_px=0.0, axis_sigma_deg=(0.1, 0.0), samples=20000)
    right_only = error_budget(cams, images, sigma_px=0.0, axis_sigma_deg=(0.0, 0.1), samples=20000)
    both_cams = error_budget(cams, images, sigma_px=0.0, axis_sigma_deg=0.1, samples=20000)
    assert left_only.calibration_only_mean_deg == pytest.approx(HALF_NORMAL_MEAN * one_left, rel=0.03)
    assert right_only.calibration_only_mean_deg == pytest.approx(HALF_NORMAL_MEAN * one_right, rel=0.03)
    assert both_cams.calibration_only_mean_deg == pytest.approx(RAYLEIGH_MEAN * 0.10, rel=0.03)
    assert both_cams.points_only_mean_deg == 0.0


def test_a_one_percent_scale_error_gives_about_001_deg() -> None:
    """docs/method.md: a 1 % scale error on one axis gives about 0.01 deg. Checked directly (camera L's k_x
    or k_y 1 % off; camera R's axes matter less here: its image vector is nearly along v) and
    as the budget's calibration-only mean for a 1 % sigma on L's k_x alone: sqrt(2/pi) times
    the fixed-error figure, the error being linear in the scale error."""
    cams = nearest()
    images = vertical_hole(cams)
    nominal = measure_pose(cams, images).vector

    def scaled(which: int, axis: int) -> float:
        k = list(cams[which].scale_um_per_px)
        k[axis] *= 1.01
        moved = list(cams)
        moved[which] = CameraModel(cams[which].name, cams[which].rotation, (k[0], k[1]))
        return angle_between_deg(measure_pose((moved[0], moved[1]), images).vector, nominal)

    left_kx, left_ky = scaled(0, 0), scaled(0, 1)
    assert left_kx == pytest.approx(0.010, abs=0.002)
    assert left_ky == pytest.approx(0.010, abs=0.002)
    assert scaled(1, 0) < left_kx and scaled(1, 1) < left_kx
    budget = error_budget(cams, images, sigma_px=0.0, scale_sigma_pct=((1.0, 0.0), 0.0), samples=20000)
    assert budget.calibration_only_mean_deg == pytest.approx(HALF_NORMAL_MEAN * left_kx, rel=0.03)


def test_the_sources_combine() -> None:
    """Point noise and calibration errors together give more than either alone and less than
    their sum; with sub-pixel points the calibration dominates (docs/method.md)."""
    cams = nearest()
    images = vertical_hole(cams)
    b = error_budget(cams, images, sigma_px=0.1, axis_sigma_deg=0.05, scale_sigma_pct=0.5, samples=8000)
    assert b.calibration_only_mean_deg > 2 * b.points_only_mean_deg
    assert max(b.points_only_mean_deg, b.calibration_only_mean_deg) < b.monte_carlo_mean_deg
    assert b.monte_carlo_mean_deg < b.points_only_mean_deg + b.calibration_only_mean_deg
    assert b.monte_carlo_mean_deg < b.monte_carlo_p95_deg < b.monte_carlo_max_deg
    # independent errors add in quadrature: for Rayleigh-like angles so do their means, roughly
    quad = math.hypot(b.points_only_mean_deg, b.calibration_only_mean_deg)
    assert b.monte_carlo_mean_deg == pytest.approx(quad, rel=0.1)
    again = error_budget(cams, images, sigma_px=0.1, axis_sigma_deg=0.05, scale_sigma_pct=0.5, samples=8000)
    assert again == b  # seeded


def test_per_camera_sigmas_and_their_checks() -> None:
    cams = nearest()
    images = vertical_hole(cams)
    flat = error_budget(cams, images, sigma_px=0.0, axis_sigma_deg=0.1, samples=2000)
    triples = error_budget(
        cams, images, sigma_px=0.0, axis_sigma_deg=((0.1, 0.1, 0.1), (0.1, 0.1, 0.1)), samples=2000
    )
    assert triples == flat
    # about n the rotation error does nothing (see above): only o and a count
    about_n = error_budget(cams, images, sigma_px=0.0, axis_sigma_deg=((0.1, 0.0, 0.0), 0.0), samples=2000)
    assert about_n.calibration_only_mean_deg < 0.002
    with pytest.raises(ValueError, match=r"axis_sigma_deg: camera 'R': sigmas must be finite and >= 0"):
        error_budget(cams, images, axis_sigma_deg=(0.1, -0.1))
    with pytest.raises(ValueError, match="axis_sigma_deg: give one number, or one per camera"):
        error_budget(cams, images, axis_sigma_deg=(0.1, 0.1, 0.1))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"scale_sigma_pct: camera 'L': expected a number or 2 numbers"):
        error_budget(cams, images, scale_sigma_pct=((1.0, 1.0, 1.0), 0.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="samples must be >= 1"):
        error_budget(cams, images, samples=0)
