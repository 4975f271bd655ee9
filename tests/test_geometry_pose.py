"""The camera model and the two-camera pose measurement (docs/method.md, Eqs. 1-5), against the
paper's figures as docs/method.md recomputes them, exact round trips and a Monte-Carlo check of the
propagated uncertainty.

The recomputed figures of docs/method.md (0.4349 deg, the tube vector, hole 0.355 deg, worst cases 0.385
and 0.462 deg) come from the paper's matrices used as printed (R_R corrected to 0.482), not
from their nearest rotations: those cameras are built here with a loose ``orthonormal_tol``.
With the nearest rotations (the simulated bench's calibration) the same inputs give slightly
different numbers, pinned below as our own.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from microalign.engine._core.errors import MeasurementError
from microalign.plugins.geometry.camera import (
    CameraModel,
    angle_between_deg,
    nearest_rotation,
    platform_rotation,
    rotation_x,
    rotation_y,
)
from microalign.plugins.geometry.pose import (
    PointSigma,
    measure_pose,
    monte_carlo_error_deg,
    worst_case_error_deg,
)

R_L = [[-0.999, 0.012, -0.054], [-0.051, -0.514, 0.856], [-0.019, 0.858, 0.514]]
R_R = [[0.031, 0.482, -0.876], [-0.999, 0.010, -0.033], [0.012, 0.876, 0.482]]  # 0.0482 -> 0.482
R_R_PRINTED = [[0.031, 0.0482, -0.876], [-0.999, 0.010, -0.033], [0.012, 0.876, 0.482]]
K_L, K_R = (0.310, 0.313), (0.310, 0.311)
TUBE = ((16.0, -623.0), (-12.0, -660.0))
HOLE = ((19.0, -761.0), (-27.0, -796.0))


def polar(m: list[list[float]] | np.ndarray) -> np.ndarray:
    """The SVD polar factor with det +1, written here independently of the code under test."""
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=float))
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return r


def cameras(kind: str) -> tuple[CameraModel, CameraModel]:
    """'nearest': the nearest rotations; 'printed': the corrected matrices as printed;
    'typo': R_R with the printed 0.0482, as printed."""
    if kind == "nearest":
        return CameraModel("L", polar(R_L), K_L), CameraModel("R", polar(R_R), K_R)
    right = R_R if kind == "printed" else R_R_PRINTED
    tol = 0.02 if kind == "printed" else 0.5
    return (
        CameraModel("L", np.array(R_L), K_L, orthonormal_tol=tol),
        CameraModel("R", np.array(right), K_R, orthonormal_tol=tol),
    )


def plus4_error(cams: tuple[CameraModel, CameraModel], vectors: tuple[tuple[float, float], ...]) -> float:
    nominal = measure_pose(cams, (vectors[0], vectors[1])).vector
    moved = measure_pose(cams, (np.add(vectors[0], 4.0), np.add(vectors[1], 4.0))).vector
    return angle_between_deg(nominal, moved)


@dataclass(frozen=True)
class Figure:
    id: str
    kind: str
    value: float
    tol: float
    measure: str  # "plus4" or "worst"
    vectors: tuple[tuple[float, float], ...]


FIGURES = [
    Figure("tube-plus4-corrected", "printed", 0.4349, 0.001, "plus4", TUBE),
    Figure("tube-plus4-typo", "typo", 0.491, 0.001, "plus4", TUBE),
    Figure("hole-plus4-corrected", "printed", 0.355, 0.001, "plus4", HOLE),
    Figure("hole-worst-corrected", "printed", 0.385, 0.002, "worst", HOLE),
    Figure("tube-worst-corrected", "printed", 0.462, 0.002, "worst", TUBE),
    # ours: the same with the nearest rotations
    Figure("tube-plus4-nearest", "nearest", 0.4335, 0.0005, "plus4", TUBE),
    Figure("hole-plus4-nearest", "nearest", 0.3540, 0.0005, "plus4", HOLE),
    Figure("hole-worst-nearest", "nearest", 0.385, 0.002, "worst", HOLE),
    Figure("tube-worst-nearest", "nearest", 0.461, 0.002, "worst", TUBE),
]


@pytest.mark.parametrize("fig", FIGURES, ids=[f.id for f in FIGURES])
def test_the_papers_error_figures(fig: Figure) -> None:
    cams = cameras(fig.kind)
    if fig.measure == "plus4":
        got = plus4_error(cams, fig.vectors)
    else:
        got = worst_case_error_deg(cams, (fig.vectors[0], fig.vectors[1]), 4.0)
    assert got == pytest.approx(fig.value, abs=fig.tol)


def test_worst_case_is_the_max_over_the_16_sign_combinations() -> None:
    cams = cameras("printed")
    nominal = measure_pose(cams, TUBE).vector
    by_hand = max(
        angle_between_deg(
            nominal, measure_pose(cams, (np.add(TUBE[0], s[:2]), np.add(TUBE[1], s[2:]))).vector
        )
        for s in itertools.product((-4.0, 4.0), repeat=4)
    )
    assert worst_case_error_deg(cams, TUBE, 4.0) == pytest.approx(by_hand, abs=1e-12)
    assert by_hand > plus4_error(cams, TUBE)


def test_the_tube_vector_of_the_error_example() -> None:
    v = measure_pose(cameras("printed"), TUBE).vector
    line = np.array([0.0058, -0.0229, 0.9997])
    assert min(angle_between_deg(v, line), angle_between_deg(-v, line)) < 0.02
    # the paper's (du, dv) run from the upper point to the lower one, so taken as our image
    # vectors they give the downward direction: its projection points along each image vector
    assert v[2] < 0
    for cam, d in zip(cameras("printed"), TUBE, strict=True):
        assert cam.world_to_image(v) @ np.array(d) > 0


@pytest.mark.parametrize("direction", [(0.03, -0.02, 1.0), (0.03, -0.02, -1.0), (0.4, 0.3, 0.5)])
def test_round_trip_recovers_the_vector_with_its_sign(direction: tuple[float, float, float]) -> None:
    cams = cameras("nearest")
    v = np.array(direction) / np.linalg.norm(direction)
    images = (cams[0].world_to_image(250.0 * v), cams[1].world_to_image(250.0 * v))
    m = measure_pose(cams, images)
    assert np.abs(m.vector - v).max() < 1e-12
    assert np.linalg.norm(m.vector) == pytest.approx(1.0, abs=1e-15)
    for cam in cams:
        w = m.image_vectors_um[cam.name]
        assert np.abs(w - (250.0 * (v - (v @ cam.a) * cam.a))).max() < 1e-10  # Eq. 1: the projection
        assert abs(m.normals[cam.name] @ v) < 1e-12
        assert abs(m.normals[cam.name] @ cam.a) < 1e-12
        assert np.linalg.norm(m.normals[cam.name]) == pytest.approx(1.0)
    assert 0 < m.plane_angle_deg <= 90


def test_two_cameras_along_the_same_axis_are_refused_with_the_angle() -> None:
    left = CameraModel("L", np.eye(3), (0.31, 0.31))
    # turned 90 deg about the same optical axis z
    right = CameraModel("R", np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), (0.31, 0.31))
    v = np.array([0.6, 0.0, 0.8])
    images = (left.world_to_image(100 * v), right.world_to_image(100 * v) + np.array([0.0, 0.3]))
    with pytest.raises(
        MeasurementError, match=r"the two planes nearly coincide: .* are 0\.\d+ deg apart, under 5 deg"
    ):
        measure_pose((left, right), images)


def test_a_zero_image_vector_names_the_camera() -> None:
    with pytest.raises(MeasurementError, match=r"camera 'R': the image vector \(0, 0\) px is 0 px long"):
        measure_pose(cameras("nearest"), (TUBE[0], (0.0, 0.0)))
    with pytest.raises(MeasurementError, match=r"camera 'L': .* under 1 px"):
        measure_pose(cameras("nearest"), ((0.3, 0.2), TUBE[1]))


def test_cameras_that_disagree_on_the_sign_are_refused_with_both_dot_products() -> None:
    reversed_right = (TUBE[0], (-TUBE[1][0], -TUBE[1][1]))
    expected = (
        r"the two cameras disagree on the orientation: oriented by camera 'L', .* has a dot product of "
        r"\d+ px\^2 with camera L's image vector but -\d+ px\^2 with camera R's"
    )
    with pytest.raises(MeasurementError, match=expected):
        measure_pose(cameras("nearest"), reversed_right)


def covariance_by_differences(cams: tuple[CameraModel, CameraModel], d: np.ndarray, var: float) -> np.ndarray:
    jac = np.zeros((3, 4))
    h = 1e-4
    for i in range(4):
        step = np.zeros(4)
        step[i] = h
        plus = measure_pose(cams, ((d + step)[:2], (d + step)[2:])).vector
        minus = measure_pose(cams, ((d - step)[:2], (d - step)[2:])).vector
        jac[:, i] = (plus - minus) / (2 * h)
    return var * jac @ jac.T


def test_the_covariance_is_the_propagated_jacobian() -> None:
    cams = cameras("nearest")
    m = measure_pose(cams, HOLE, point_sigma_px=0.1)
    expected = covariance_by_differences(cams, np.array(HOLE).ravel(), 2 * 0.1**2)
    assert np.abs(m.covariance - expected).max() < 1e-6 * np.abs(expected).max()
    assert abs(m.vector @ m.covariance @ m.vector) < 1e-15  # no error along the unit vector
    assert m.uncertainty_deg == pytest.approx(math.degrees(math.sqrt(np.trace(expected))), rel=1e-6)


def test_the_uncertainty_matches_a_monte_carlo_run() -> None:
    cams = cameras("nearest")
    sigma = 0.5
    m = measure_pose(cams, HOLE, point_sigma_px=sigma)
    rng = np.random.default_rng(7)
    d = np.array(HOLE).ravel()
    angles = []
    for _ in range(4000):
        # each image vector is the difference of two points, each with sigma px per coordinate
        noisy = d + rng.normal(0, sigma, 4) - rng.normal(0, sigma, 4)
        angles.append(angle_between_deg(measure_pose(cams, (noisy[:2], noisy[2:])).vector, m.vector))
    rms = math.sqrt(np.mean(np.square(angles)))
    assert m.uncertainty_deg == pytest.approx(rms, rel=0.1)


def test_point_sigmas_per_camera_and_per_point() -> None:
    cams = cameras("nearest")

    def u(sigma: PointSigma) -> float:
        return measure_pose(cams, HOLE, point_sigma_px=sigma).uncertainty_deg

    assert u(0.1) == pytest.approx(u((0.1, 0.1))) == pytest.approx(u(((0.1, 0.1), (0.1, 0.1))))
    assert u(0.2) == pytest.approx(2 * u(0.1))
    # an image vector's variance is the sum of its two points': 0.05^2 + 0.0175 = 0.1^2 + 0.1^2
    assert u(((0.1, 0.1), (0.05, math.sqrt(0.0175)))) == pytest.approx(u((0.1, 0.1)))
    assert u(0.0) == 0.0
    with pytest.raises(ValueError, match="camera 'R'"):
        u((0.1, -0.1))


def test_monte_carlo_for_a_vertical_hole_gives_methods_sensitivity() -> None:
    """docs/method.md: 0.1 px sigma on each point gives 0.013 deg mean pose error (vertical hole)."""
    cams = cameras("nearest")
    v = np.array([0.0, 0.0, 249.8])
    images = (cams[0].world_to_image(v), cams[1].world_to_image(v))
    mean, p95, worst = monte_carlo_error_deg(cams, images, 0.1, n=4000, seed=1)
    assert mean == pytest.approx(0.013, abs=0.0015)
    assert mean < p95 < worst
    assert monte_carlo_error_deg(cams, images, 0.1, n=4000, seed=1) == (mean, p95, worst)


def test_camera_model_checks_its_rotation_and_scales() -> None:
    with pytest.raises(
        MeasurementError, match=r"camera 'R': rotation columns are orthonormal only to 0\.0155"
    ):
        CameraModel("R", np.array(R_R), K_R)
    with pytest.raises(MeasurementError, match=r"determinant -1\.0000 <= 0"):
        CameraModel("X", np.diag([1.0, 1.0, -1.0]), K_R)
    with pytest.raises(MeasurementError, match="scale_um_per_px must be two finite numbers > 0"):
        CameraModel("X", np.eye(3), (0.31, 0.0))
    with pytest.raises(ValueError, match="3x3"):
        CameraModel("X", np.eye(2), K_R)
    cam = CameraModel("L", polar(R_L), K_L, principal_point_px=(640, 480))
    assert cam.principal_point_px == (640.0, 480.0)
    assert not cam.rotation.flags.writeable
    assert np.allclose(np.cross(cam.n, cam.o), cam.a)


def test_image_to_world_is_eq1_and_world_to_image_its_inverse_on_the_image_plane() -> None:
    cam = CameraModel("L", polar(R_L), K_L)
    w = cam.image_to_world((16.0, -623.0))
    assert np.allclose(w, 0.310 * 16.0 * cam.n + 0.313 * -623.0 * cam.o)
    assert np.allclose(cam.world_to_image(w), (16.0, -623.0))
    assert np.allclose(cam.world_to_image(w + 37.0 * cam.a), (16.0, -623.0))  # depth does not image
    batch = cam.image_to_world(np.array([[1.0, 0.0], [0.0, 1.0]]))
    assert batch.shape == (2, 3)


def test_nearest_rotation_is_the_polar_factor_and_reports_the_column_turn() -> None:
    rot, turned = nearest_rotation(R_R)
    assert np.abs(rot - polar(R_R)).max() < 1e-14
    assert np.abs(rot.T @ rot - np.eye(3)).max() < 1e-14
    assert np.linalg.det(rot) == pytest.approx(1.0)
    m = np.array(R_R)
    assert turned == pytest.approx(max(angle_between_deg(m[:, i], rot[:, i]) for i in range(3)))
    assert 0.5 < turned < 0.6
    assert nearest_rotation(np.eye(3))[1] == 0.0
    reflected, _ = nearest_rotation(np.diag([1.0, 1.0, -1.0]))
    assert np.linalg.det(reflected) == pytest.approx(1.0)
    with pytest.raises(MeasurementError, match="rank < 2"):
        nearest_rotation(np.zeros((3, 3)))


def test_angles_are_exact_near_0_and_180() -> None:
    a = np.array([1.0, 0.0, 0.0])
    tiny = np.array([1.0, 1e-10, 0.0])
    assert angle_between_deg(a, tiny) == pytest.approx(math.degrees(1e-10), rel=1e-9)
    assert angle_between_deg(a, -tiny) == pytest.approx(180 - math.degrees(1e-10), abs=1e-12)
    assert angle_between_deg(a, [0.0, 2.0, 0.0]) == pytest.approx(90.0)
    with pytest.raises(MeasurementError, match="zero vector"):
        angle_between_deg(a, [0.0, 0.0, 0.0])


def test_rotations_are_right_handed_and_stack_as_named() -> None:
    x, y, z = np.eye(3)
    assert np.allclose(rotation_x(90) @ y, z)
    assert np.allclose(rotation_y(90) @ z, x)
    assert np.allclose(platform_rotation((10.0, 20.0), "Rx.Ry"), rotation_x(10) @ rotation_y(20))
    assert np.allclose(platform_rotation((10.0, 20.0), "Ry.Rx"), rotation_y(20) @ rotation_x(10))
    with pytest.raises(ValueError, match="unknown platform stacking"):
        platform_rotation((0.0, 0.0), "Rz")


def random_rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = np.array(q) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


Quaternion = tuple[float, float, float, float]
Pair = tuple[float, float]
Pair3 = tuple[float, float, float]
quaternions = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2)
unit_vectors = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda v: np.linalg.norm(v) > 0.2)
scales = st.tuples(st.floats(0.05, 5.0), st.floats(0.05, 5.0))


@settings(max_examples=300, deadline=None)
@given(quaternions, quaternions, scales, scales, unit_vectors, st.floats(10.0, 1000.0))
def test_round_trip_for_random_cameras_and_vectors(
    qa: Quaternion, qb: Quaternion, ka: Pair, kb: Pair, direction: Pair3, length_um: float
) -> None:
    cams = (CameraModel("A", random_rotation(qa), ka), CameraModel("B", random_rotation(qb), kb))
    v = np.array(direction) / np.linalg.norm(direction)
    assume(all(20 < angle_between_deg(v, c.a) < 160 for c in cams))
    normals = [np.cross(v, c.a) / np.linalg.norm(np.cross(v, c.a)) for c in cams]
    assume(angle_between_deg(normals[0], normals[1]) > 10 and angle_between_deg(normals[0], -normals[1]) > 10)
    images = (cams[0].world_to_image(length_um * v), cams[1].world_to_image(length_um * v))
    assume(all(np.hypot(*d) > 1.0 for d in images))
    m = measure_pose(cams, images)
    assert np.abs(m.vector - v).max() < 1e-10
