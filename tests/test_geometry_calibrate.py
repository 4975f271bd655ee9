"""Solving a camera's calibration from known moves (plugins/geometry/calibrate.py).

All data are generated here from the orthographic model of docs/method.md, written out
independently of the code under test (and never with the project's simulator):
``u = u0' + n.p / k_x``, ``v = v0' + o.p / k_y``, ``f = f0 + a.p``, for a random proper rotation
``[n o a]``, scales 0.31 / 0.313 um/px and a 3x3x3 grid of tip positions +-50 um about a
manipulator position.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microalign.engine._core.errors import FitError
from microalign.plugins.calibration import Calibration, CalibrationInfo, load_calibration, save_calibration
from microalign.plugins.geometry.calibrate import CameraCalibration, solve_camera, solve_two_moves

SCALES = (0.31, 0.313)
OFFSET_PX = (640.0, 480.0)
FOCUS0_UM = 1234.5


def random_rotation(seed: int) -> np.ndarray:
    """A random proper rotation (QR of a Gaussian matrix, signs fixed, det +1)."""
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def grid(half_um: float = 50.0, centre_um: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """The 27 positions of a 3x3x3 grid, +-half_um about centre_um, (27, 3) um."""
    steps = (-half_um, 0.0, half_um)
    return np.array(list(itertools.product(steps, repeat=3))) + np.array(centre_um)


def project(rot: np.ndarray, p: np.ndarray, scales: tuple[float, float] = SCALES) -> np.ndarray:
    """Image positions (N, 2) px of positions p (N, 3) um."""
    return np.column_stack(
        [OFFSET_PX[0] + p @ rot[:, 0] / scales[0], OFFSET_PX[1] + p @ rot[:, 1] / scales[1]]
    )


def focus_readings(rot: np.ndarray, p: np.ndarray) -> np.ndarray:
    return FOCUS0_UM + p @ rot[:, 2]


def axis_errors_deg(cal: CameraCalibration, rot: np.ndarray) -> np.ndarray:
    """Angles (3,) between the solved and the true n, o, a."""
    got = cal.camera.rotation
    cosines = np.clip(np.sum(got * rot, axis=0), -1.0, 1.0)
    return np.degrees(np.arccos(cosines))


@dataclass(frozen=True)
class Layout:
    id: str
    half_um: float
    centre_um: tuple[float, float, float]


LAYOUTS = [
    Layout("centred", 50.0, (0.0, 0.0, 0.0)),
    Layout("far-shifted", 50.0, (12700.0, -8000.0, 3000.0)),  # half the MP-285's travel away
    Layout("tiny-moves", 0.5, (5000.0, 5000.0, 5000.0)),  # steps of a few pixels
]


@pytest.mark.parametrize("layout", LAYOUTS, ids=[c.id for c in LAYOUTS])
@pytest.mark.parametrize("with_focus", [False, True], ids=["pixels", "pixels+focus"])
def test_noise_free_data_are_solved_exactly(layout: Layout, with_focus: bool) -> None:
    rot = random_rotation(3)
    p = grid(layout.half_um, layout.centre_um)
    cal = solve_camera("L", p, project(rot, p), focus_um=focus_readings(rot, p) if with_focus else None)
    assert np.abs(cal.camera.rotation - rot).max() < 1e-9
    assert np.allclose(cal.camera.scale_um_per_px, SCALES, rtol=1e-9, atol=0)
    # the offsets are the image of the manipulator origin, possibly far outside the frame
    assert np.allclose(cal.offset_px, OFFSET_PX, rtol=0, atol=1e-9 * max(1.0, max(layout.centre_um) / 0.31))
    assert cal.residuals_px.shape == (27, 2)
    assert np.abs(cal.residuals_px).max() < 1e-9
    assert cal.rms_px < 1e-9
    assert cal.points == 27
    assert cal.orthogonality_deg < 1e-6
    assert abs(np.linalg.det(cal.camera.rotation) - 1.0) < 1e-12
    if with_focus:
        assert cal.focus_offset_um == pytest.approx(FOCUS0_UM, abs=1e-7)
        assert cal.focus_residuals_um is not None
        assert np.abs(cal.focus_residuals_um).max() < 1e-9
    else:
        assert cal.focus_offset_um is None and cal.focus_residuals_um is None and cal.focus_sigma_um is None


def test_four_positions_are_enough() -> None:
    rot = random_rotation(4)
    p = np.array([[0.0, 0.0, 0.0], [40.0, 0.0, 0.0], [0.0, 40.0, 0.0], [0.0, 0.0, 40.0]])
    cal = solve_camera("R", p, project(rot, p))
    assert np.abs(cal.camera.rotation - rot).max() < 1e-9
    assert cal.points == 4


def test_noisy_data_are_recovered_within_three_sigma() -> None:
    rot = random_rotation(5)
    p = grid()
    rng = np.random.default_rng(11)
    cal = solve_camera("L", p, project(rot, p) + rng.normal(0.0, 0.05, (27, 2)))
    errors = axis_errors_deg(cal, rot)
    assert np.all(errors < 3 * np.array(cal.axis_sigma_deg))
    for got, true, sigma_pct in zip(cal.camera.scale_um_per_px, SCALES, cal.scale_sigma_pct, strict=True):
        assert abs(got / true - 1) * 100 < 3 * sigma_pct
    assert cal.sigma_px == pytest.approx(0.05, rel=0.25)
    assert cal.rms_px == pytest.approx(0.05, rel=0.25)
    assert 0 < cal.orthogonality_deg < 0.1
    # the rotation is proper to float precision and loads as a CameraModel without tolerance games
    assert np.abs(cal.camera.rotation.T @ cal.camera.rotation - np.eye(3)).max() < 1e-14
    assert "47 degrees of freedom" in cal.note and "estimated from the residuals" in cal.note


def monte_carlo(
    rot: np.ndarray, seeds: int, *, focus_sigma_um: float | None = None, point_sigma_px: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Over ``seeds`` noise draws (0.05 px per coordinate): RMS axis errors (3,) deg, mean
    reported axis sigmas (3,), RMS scale errors (2,) % and mean reported scale sigmas (2,)."""
    p = grid()
    axis_err, axis_sig, scale_err, scale_sig = [], [], [], []
    for seed in range(seeds):
        rng = np.random.default_rng(1000 + seed)
        uv = project(rot, p) + rng.normal(0.0, 0.05, (27, 2))
        focus = None
        if focus_sigma_um is not None:
            focus = focus_readings(rot, p) + rng.normal(0.0, focus_sigma_um, 27)
        cal = solve_camera("L", p, uv, focus_um=focus, point_sigma_px=point_sigma_px)
        axis_err.append(axis_errors_deg(cal, rot))
        axis_sig.append(cal.axis_sigma_deg)
        scale_err.append((np.array(cal.camera.scale_um_per_px) / SCALES - 1) * 100)
        scale_sig.append(cal.scale_sigma_pct)

    def rms(x: list[np.ndarray]) -> np.ndarray:
        return np.sqrt(np.mean(np.square(x), axis=0))

    return rms(axis_err), np.mean(axis_sig, axis=0), rms(scale_err), np.mean(scale_sig, axis=0)


def test_the_reported_sigmas_are_honest() -> None:
    """Over 200 noise draws the RMS angular error of each axis (and the RMS relative error of
    each scale) matches the mean reported 1-sigma within 25 %."""
    err, sig, scale_err, scale_sig = monte_carlo(random_rotation(6), 200)
    assert np.allclose(err, sig, rtol=0.25), (err, sig)
    assert np.allclose(scale_err, scale_sig, rtol=0.25), (scale_err, scale_sig)
    # orders of magnitude: 0.05 px on a +-50 um grid pins the axes to a few thousandths of a degree
    assert np.all((sig > 0.002) & (sig < 0.02))


def test_a_given_point_sigma_is_used_as_is() -> None:
    rot = random_rotation(7)
    p = grid()
    uv = project(rot, p) + np.random.default_rng(3).normal(0.0, 0.05, (27, 2))
    estimated = solve_camera("L", p, uv)
    given1 = solve_camera("L", p, uv, point_sigma_px=0.05)
    given2 = solve_camera("L", p, uv, point_sigma_px=0.10)
    assert np.allclose(given2.axis_sigma_deg, 2 * np.array(given1.axis_sigma_deg), rtol=1e-9)
    assert np.allclose(given1.camera.rotation, estimated.camera.rotation, atol=1e-14)  # weights are equal
    assert np.allclose(
        np.array(estimated.axis_sigma_deg) / np.array(given1.axis_sigma_deg), estimated.sigma_px / 0.05
    )
    assert given1.sigma_px == 0.05 and "0.05 px (given)" in given1.note
    # the honest-sigma check with the sigma given
    err, sig, _, _ = monte_carlo(rot, 100, point_sigma_px=0.05)
    assert np.allclose(err, sig, rtol=0.25)


def test_precise_focus_readings_sharpen_the_optical_axis() -> None:
    """Focus readings good to 0.01 um (the pixels are good to 0.05 px = 0.016 um) pin the tilts
    of a better than the pixels alone; the reported sigma of a falls with the true error."""
    rot = random_rotation(8)
    err0, sig0, _, _ = monte_carlo(rot, 200)
    err1, sig1, _, _ = monte_carlo(rot, 200, focus_sigma_um=0.01)
    assert err1[2] < 0.8 * err0[2]
    assert sig1[2] < 0.8 * sig0[2]
    assert np.allclose(err1, sig1, rtol=0.25), (err1, sig1)


def test_noisy_focus_readings_are_weighted_down_not_trusted() -> None:
    """Focus readings good only to 1 um (a fraction of the depth of field) must not spoil the
    axes: weighted by their own sigma they change almost nothing, while an unweighted nearest
    rotation of the raw least-squares rows [n o r_f] would turn a by a tenth of a degree."""
    rot = random_rotation(9)
    err0, _, _, _ = monte_carlo(rot, 100)
    err1, sig1, _, _ = monte_carlo(rot, 100, focus_sigma_um=1.0)
    assert np.all(err1 < 1.05 * err0)
    assert np.allclose(err1, sig1, rtol=0.25)
    p = grid()
    rng = np.random.default_rng(5)
    uv = project(rot, p) + rng.normal(0.0, 0.05, (27, 2))
    f = focus_readings(rot, p) + rng.normal(0.0, 1.0, 27)
    cal = solve_camera("L", p, uv, focus_um=f)
    assert cal.focus_sigma_um == pytest.approx(1.0, rel=0.3)
    assert "estimated from the residuals" in cal.note and "|r_f|" in cal.note
    design = np.column_stack([p - p.mean(axis=0), np.ones(27)])
    rows = np.linalg.lstsq(design, np.column_stack([uv, f]), rcond=None)[0][:3].T
    naive_u, _, naive_vt = np.linalg.svd((rows / np.linalg.norm(rows, axis=1, keepdims=True)).T)
    naive = naive_u @ naive_vt
    naive_a_err = math.degrees(math.acos(min(1.0, float(naive[:, 2] @ rot[:, 2]))))
    assert naive_a_err > 20 * axis_errors_deg(cal, rot)[2]


def test_a_given_focus_sigma_is_used() -> None:
    rot = random_rotation(10)
    p = grid()
    rng = np.random.default_rng(6)
    uv = project(rot, p) + rng.normal(0.0, 0.05, (27, 2))
    f = focus_readings(rot, p) + rng.normal(0.0, 0.01, 27)
    cal = solve_camera("L", p, uv, focus_um=f, point_sigma_px=0.05, focus_sigma_um=0.01)
    assert cal.focus_sigma_um == 0.01 and cal.sigma_px == 0.05
    assert "0.01 um (given)" in cal.note
    assert cal.covariance.shape == (8, 8)
    assert np.all(axis_errors_deg(cal, rot) < 3 * np.array(cal.axis_sigma_deg))


def test_focus_readings_that_run_against_a_are_refused() -> None:
    rot = random_rotation(11)
    p = grid()
    with pytest.raises(FitError, match=r"camera 'L': the focus readings decrease along .* negate the focus"):
        solve_camera("L", p, project(rot, p), focus_um=-focus_readings(rot, p))


def test_coplanar_moves_are_refused_with_the_rank() -> None:
    rot = random_rotation(12)
    steps = (-50.0, 0.0, 50.0)
    flat = np.array([[x, y, 0.0] for x in steps for y in steps]) @ random_rotation(13).T  # a tilted plane
    with pytest.raises(
        FitError,
        match=r"camera 'L': the manipulator displacements have rank 2 .*: the moves are coplanar: "
        r"give at least three non-coplanar displacements",
    ):
        solve_camera("L", flat, project(rot, flat))
    line = np.outer(np.arange(6.0), [1.0, 2.0, 3.0])
    with pytest.raises(FitError, match=r"rank 1 .* collinear"):
        solve_camera("L", line, project(rot, line))
    same = np.zeros((5, 3))
    with pytest.raises(FitError, match=r"rank 0 .* all positions coincide"):
        solve_camera("L", same, project(rot, same))


def test_three_positions_are_refused_with_the_count() -> None:
    p = grid()[:3]
    with pytest.raises(FitError, match=r"camera 'R': 3 positions given, a calibration needs at least 4"):
        solve_camera("R", p, project(random_rotation(1), p))


def test_bad_shapes_and_sigmas() -> None:
    p = grid()
    uv = project(random_rotation(1), p)
    with pytest.raises(ValueError, match=r"image_px must be \(N, 2\)"):
        solve_camera("L", p, uv[:-1])
    with pytest.raises(ValueError, match=r"positions_um must be \(N, 3\)"):
        solve_camera("L", p[:, :2], uv)
    with pytest.raises(ValueError, match=r"focus_um must be \(N,\)"):
        solve_camera("L", p, uv, focus_um=np.zeros(3))
    with pytest.raises(ValueError, match="point_sigma_px must be a finite number > 0"):
        solve_camera("L", p, uv, point_sigma_px=0.0)


def test_a_still_image_is_refused() -> None:
    p = grid()
    with pytest.raises(FitError, match="does not move along u"):
        solve_camera("L", p, np.tile([100.0, 200.0], (27, 1)))


def test_a_solved_calibration_saves_and_reloads_without_warnings(tmp_path) -> None:  # type: ignore[no-untyped-def]
    rot = random_rotation(14)
    p = grid()
    cal = solve_camera("L", p, project(rot, p) + np.random.default_rng(2).normal(0, 0.05, (27, 2)))
    made = CalibrationInfo(when="2024-05-01", how=cal.note, residuals_px={"L": cal.rms_px})
    path = tmp_path / "cal.yaml"
    save_calibration(Calibration(cameras={"L": cal.camera}, made=made), path)
    loaded = load_calibration(path)
    assert loaded.warnings == ()
    assert np.array_equal(loaded.cameras["L"].rotation, cal.camera.rotation)
    assert loaded.cameras["L"].scale_um_per_px == cal.camera.scale_um_per_px


quaternions = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2)


def quaternion_rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = np.array(q) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@settings(max_examples=60, deadline=None)
@given(
    quaternions,
    st.tuples(st.floats(0.05, 5.0), st.floats(0.05, 5.0)),
    st.tuples(*[st.floats(-10000.0, 10000.0)] * 3),
    st.floats(1.0, 200.0),
    st.integers(0, 2**31),
)
def test_random_exact_cameras_are_recovered(
    q: tuple[float, float, float, float],
    scales: tuple[float, float],
    centre: tuple[float, float, float],
    half: float,
    seed: int,
) -> None:
    rot = quaternion_rotation(q)
    # a random, not gridded, set of 8 positions: non-coplanar with probability 1
    p = np.array(centre) + np.random.default_rng(seed).uniform(-half, half, (8, 3))
    cal = solve_camera("X", p, project(rot, p, scales))
    assert np.abs(cal.camera.rotation - rot).max() < 1e-7
    assert np.allclose(cal.camera.scale_um_per_px, scales, rtol=1e-7)


# --- the paper's two-move calibration ------------------------------------------------------

R_L = [[-0.999, 0.012, -0.054], [-0.051, -0.514, 0.856], [-0.019, 0.858, 0.514]]
K_L = (0.310, 0.313)


def paper_camera() -> np.ndarray:
    u, _, vt = np.linalg.svd(np.array(R_L))
    return u @ vt  # the nearest rotation (det +1 for this matrix)


def in_focal_plane(rot: np.ndarray, step: list[float]) -> np.ndarray:
    s = np.array(step)
    return s - (s @ rot[:, 2]) * rot[:, 2]


def test_two_moves_in_the_focal_plane_give_the_paper_calibration_exactly() -> None:
    """docs/method.md: [k_x n, k_y o] = [m1 m2][d1 d2]^-1, a = n x o, for two known steps in the focal
    plane (autofocus keeps the tip sharp): 30 um steps along manipulator x and z, kept in the
    focal plane of the paper's camera L."""
    rot = paper_camera()
    m1, m2 = in_focal_plane(rot, [30.0, 0.0, 0.0]), in_focal_plane(rot, [0.0, 0.0, 30.0])
    d1 = np.array([m1 @ rot[:, 0] / K_L[0], m1 @ rot[:, 1] / K_L[1]])
    d2 = np.array([m2 @ rot[:, 0] / K_L[0], m2 @ rot[:, 1] / K_L[1]])
    cal = solve_two_moves(m1, m2, d1, d2, name="L")
    assert np.abs(cal.camera.rotation - rot).max() < 1e-12
    assert np.allclose(cal.camera.scale_um_per_px, K_L, rtol=1e-12)
    assert cal.orthogonality_deg < 1e-9
    assert cal.camera.name == "L"


def test_two_moves_cannot_see_a_step_out_of_the_focal_plane() -> None:
    """A 3 um component along a in one step (the autofocus lagging) turns the solved axes
    without a trace; three non-coplanar moves solved by least squares do not care."""
    rot = paper_camera()
    m1 = in_focal_plane(rot, [30.0, 0.0, 0.0]) + 3.0 * rot[:, 2]
    m2 = in_focal_plane(rot, [0.0, 0.0, 30.0])
    m3 = 20.0 * rot[:, 2] + 5.0 * rot[:, 0]
    moves = np.array([np.zeros(3), m1, m2, m3])
    images = np.column_stack([moves @ rot[:, 0] / K_L[0], moves @ rot[:, 1] / K_L[1]])
    two = solve_two_moves(m1, m2, images[1], images[2])
    turned = math.degrees(math.acos(min(1.0, float(two.camera.rotation[:, 2] @ rot[:, 2]))))
    assert turned > 1.0
    full = solve_camera("L", moves, images)
    assert np.abs(full.camera.rotation - rot).max() < 1e-9


def test_parallel_moves_are_refused() -> None:
    with pytest.raises(FitError, match="steps m1, m2 are parallel"):
        solve_two_moves([10.0, 0.0, 0.0], [20.0, 0.0, 0.0], [30.0, 1.0], [1.0, 30.0])
    with pytest.raises(FitError, match="image displacements d1, d2 are parallel"):
        solve_two_moves([10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [30.0, 1.0], [60.0, 2.0])
