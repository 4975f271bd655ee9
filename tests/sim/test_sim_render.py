"""The renderer's building blocks and its purity, noise model and optional knobs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from simhelpers import QUIET, build_rig, erfc_nr

from microalign.devices.sim.params import BenchParams
from microalign.devices.sim.render import render
from microalign.devices.sim.scene import ellipse_nearest, eval_box, phi, stride
from microalign.devices.sim.world import World


def test_phi_matches_the_normal_cdf() -> None:
    x = np.linspace(-8, 8, 20001)
    ref = 0.5 * erfc_nr(-x / math.sqrt(2))
    assert np.abs(phi(x) - ref).max() < 2e-7
    assert np.abs(phi(x.astype(np.float32)) - ref).max() < 3e-7
    assert phi(x.astype(np.float32)).dtype == np.float32


@pytest.mark.parametrize(
    ("a", "b", "tol"), [(32.0, 19.0, 1e-5), (10.0, 10.0, 1e-5), (10.0, 3.0, 3e-5), (10.0, 0.5, 3e-3)]
)
def test_ellipse_nearest_point_is_the_nearest(a: float, b: float, tol: float) -> None:
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-2 * a, 2 * a, 3000), rng.uniform(-2 * a, 2 * a, 3000)
    qx, qy, d = ellipse_nearest(x, y, a, b)
    assert np.allclose((qx / a) ** 2 + (qy / b) ** 2, 1.0, atol=1e-6)
    t = np.linspace(0, 2 * np.pi, 400001)
    dense = np.stack([a * np.cos(t), b * np.sin(t)], axis=1)
    for i in range(0, 3000, 61):
        ref = np.hypot(dense[:, 0] - x[i], dense[:, 1] - y[i]).min()
        assert abs(abs(d[i]) - ref) < tol * a
        assert (d[i] < 0) == ((x[i] / a) ** 2 + (y[i] / b) ** 2 < 1)


@pytest.mark.parametrize("st", [2, 4, 16])
def test_coarse_evaluation_is_aligned_and_accurate(st: int) -> None:
    def ramp(uu: np.ndarray, vv: np.ndarray) -> np.ndarray:
        return (0.3 * uu - 0.7 * vv + 5).astype(np.float32)

    got = eval_box(ramp, 37, 11, 101, 53, st)
    vv, uu = np.mgrid[11:64, 37:138].astype(np.float32)
    assert got.shape == (53, 101)
    assert np.abs(got - ramp(uu, vv)).max() < 1e-3  # bilinear: exact on a linear field

    sigma = 3.0 * st  # the renderer's rule: stride <= sigma / 3

    def edge(uu: np.ndarray, vv: np.ndarray) -> np.ndarray:  # a circle's edge, centre outside
        return phi((np.hypot(uu + 200.0, vv + 100.0) - 300.0) / sigma).astype(np.float32)

    assert stride(sigma) == st
    gu, gv = np.meshgrid(np.arange(120.0), np.arange(60.0))
    assert np.abs(eval_box(edge, 0, 0, 120, 60, st) - edge(gu, gv)).max() < 0.01


def test_render_is_pure_and_caches_are_read_only() -> None:
    world = World(BenchParams())
    scene, view, sensor = world.scene(), world.views["L"], world._sensors["L"]
    a = render(scene, view, sensor, 150.0, np.random.default_rng(3))
    b = render(scene, view, sensor, 150.0, np.random.default_rng(3))
    assert a.tobytes() == b.tobytes() and a is not b
    a[:] = 0  # the caller owns its frame
    assert render(scene, view, sensor, 150.0, np.random.default_rng(3)).tobytes() == b.tobytes()
    c = render(scene, view, sensor, 150.0, np.random.default_rng(4))
    assert c.tobytes() != b.tobytes()


def test_noise_follows_shot_and_read_noise() -> None:
    rig = build_rig()
    quiet = build_rig(QUIET)
    img = rig.cams["L"].grab().image[700:900, 100:400].astype(float)
    mean = quiet.cams["L"].grab().image[700:900, 100:400].astype(float) * 255 / 65535
    e_per_dn = 8000 / 255
    expected = np.sqrt(mean / e_per_dn + (30 / e_per_dn) ** 2)
    resid = img - mean
    assert abs(resid.mean()) < 0.05
    assert resid.std() == pytest.approx(math.sqrt((expected**2).mean() + 1 / 12), rel=0.03)


def test_optional_knobs_are_off_by_default_and_change_the_frame() -> None:
    base = build_rig(QUIET).cams["L"].grab().image.astype(float)
    for knob in ({"dust_specks": 20}, {"vignetting": 0.2}):
        other = build_rig({"sensor": {**QUIET["sensor"], **knob}}).cams["L"].grab().image
        assert np.abs(other - base).max() > 500
    deep = {"cameras": {"L": {"equator_focus_um": 1000.0}}}  # the sphere 1 mm from p_c
    persp = build_rig({**QUIET, **deep, "optics": {"perspective_distance_um": 2e5}})
    cam0 = build_rig({**QUIET, **deep}).truth()["cameras"]["L"]
    cam1 = persp.truth()["cameras"]["L"]
    assert cam1["sphere_radius_px"][0] == pytest.approx(cam0["sphere_radius_px"][0] * 200 / 201)
    assert cam1["hole_centre_px"] != pytest.approx(cam0["hole_centre_px"], abs=0.1)
    assert np.abs(persp.cams["L"].grab().image - base).max() > 500


def test_bit_depths() -> None:
    assert build_rig().cams["L"].grab().image.dtype == np.uint8
    img = build_rig({"sensor": {"bit_depth": 12}}).cams["R"].grab().image
    assert img.dtype == np.uint16 and 2000 < img.max() < 4096


def test_strongly_defocused_frames_stay_smooth_and_bounded() -> None:
    """Far from every object (coarse grids everywhere) the frame has no seams: neighbouring
    pixels differ by little more than noise-free quantisation."""
    rig = build_rig(QUIET)
    for f in (-600.0, 900.0):
        img = rig.grab_at("L", f).astype(float)
        assert np.abs(np.diff(img, axis=0)).max() < 200  # of 65535
        assert np.abs(np.diff(img, axis=1)).max() < 200
