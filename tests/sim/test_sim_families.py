"""Point-spread families of the simulator (``optics.psf``) and its depth-of-field plateau.

The edge responses are checked as functions, then in real renders against formulas written
here from their definitions (docs/simulator.md), not taken from the renderer: a bare sphere
(hole, tube and inner ring out of the way, one step from transmission 1 to 0.5) imaged with no
noise on a small frame whose silhouette crosses the middle column.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydantic import ValidationError
from simhelpers import ncdf
from support import run_cli

from microalign.devices.sim.params import BenchParams
from microalign.devices.sim.scene import Optics
from microalign.devices.sim.world import World

NA, LAMBDA = 0.28, 0.55  # the defaults
SIGMA0, BETA = 0.21 * LAMBDA / NA, NA / (2 * math.sqrt(1 - NA * NA))
DISC_SLOPE = NA / math.sqrt(1 - NA * NA)  # geometric defocus disc: r = tan(asin NA) |dz|
SIZE = (320, 240)
SMALL = {"L": {"image_size_px": list(SIZE), "sphere_centre_px": [160.0, 120.0 - 250 / 0.313]}}
"""Camera L on a 320 x 240 frame with the bottom of the silhouette at its centre."""
QUIET = {"noise": False, "bit_depth": 16, "gradient": [0.0, 0.0]}
BARE = {
    "hole": {"rim_contrast": 0.0, "bottom_contrast": 0.0, "wall_contrast": 0.0, "interior_gain": 0.0},
    "tube": {"wall_transmission": 1.0, "lumen_transmission": 1.0},
    "sphere": {"shell_thickness_um": 100.0, "edge_transmission": 0.5, "interior_transmission": 0.5},
}
FAMILIES = ["gaussian", "disc", "halo"]


def world(optics: dict | None = None, *, quiet: bool = False, bare: bool = False, seed: int = 3) -> World:
    params: dict = {"seed": seed, "optics": optics or {}, "cameras": SMALL}
    if quiet:
        params["sensor"] = QUIET
    if bare:
        params.update(BARE)
    return World(BenchParams(**params))


def grab(w: World, focus_um: float, camera: str = "L") -> np.ndarray:
    w.move_focus(camera, focus_um, "test")
    return w.grab(camera)


# ---------------------------------------------------------------- the edge responses as functions


def optics(psf: str, **kw: float) -> Optics:
    return Optics(SIGMA0, BETA, psf=psf, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("psf", FAMILIES)
@pytest.mark.parametrize("sigma", [0.3, 2.0, 25.0])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_every_edge_response_is_monotone_half_at_the_edge_and_saturates(
    psf: str, sigma: float, dtype: type
) -> None:
    edge = optics(psf).edge_response()
    reach = 5 * float(optics(psf).extent_um(sigma))
    d = np.linspace(-2 * reach, 2 * reach, 64 * 1024).astype(dtype)
    for x in (d, d.reshape(64, 1024)):  # 1-D: computed; 2-D float32: the tables of cv2.remap
        e = edge(x, sigma).ravel()
        assert e.dtype == dtype
        assert np.all(np.diff(e) >= -1e-6)
        assert np.all((e >= -1e-6) & (e <= 1 + 1e-6))
        assert e[0] < 1e-6 and e[-1] > 1 - 1e-6
        assert e[: len(e) // 4].max() < 3e-6 and e[-len(e) // 4 :].min() > 1 - 3e-6  # beyond the reach
    zero = np.zeros(3, dtype)
    assert edge(zero, sigma) == pytest.approx(0.5, abs=1e-7)
    # per-pixel blur sizes, as on the hole's rim and along the tube
    sig = np.full((32, 64), sigma, np.float32)
    assert np.allclose(edge(np.zeros((32, 64), np.float32), sig), 0.5, atol=1e-6)


def disc_area_fraction(x: np.ndarray) -> np.ndarray:
    """Area of the unit disc on the side t < x of a line, over pi, integrated here afresh."""
    x = np.clip(x, -1, 1)
    return (x * np.sqrt(1 - x * x) + np.arcsin(x) + math.pi / 2) / math.pi


def halo_response(d: np.ndarray, sigma: float, h: float = 0.35, k: float = 3.0, c: float = 2.0) -> np.ndarray:
    return (1 - h) * ncdf(d / sigma) + h * ncdf(d / (k * sigma + c))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_the_edge_responses_follow_their_definitions(dtype: type) -> None:
    sigma = 1.7
    d = np.linspace(-12, 12, 96 * 1024).reshape(96, 1024)
    dd = d.astype(dtype)
    assert np.abs(optics("gaussian").edge_response()(dd, sigma) - ncdf(d / sigma)).max() < 1e-6
    radius = 2 * sigma  # the disc whose rms width is sigma
    disc = optics("disc").edge_response()(dd, sigma)
    assert np.abs(disc - disc_area_fraction(d / radius)).max() < 1e-6
    assert np.all(disc[d <= -radius] == 0) and np.all(disc[d >= radius] == 1)  # a disc has an end
    halo = optics("halo", halo_fraction=0.2, halo_scale=4.0, halo_offset_um=1.0).edge_response()
    assert np.abs(halo(dd, sigma) - halo_response(d, sigma, 0.2, 4.0, 1.0)).max() < 1e-6


def test_the_plateau_takes_half_its_depth_off_either_side_of_focus() -> None:
    flat, plain = optics("gaussian", dof_plateau_um=4.0), optics("gaussian")
    dz = np.array([-9.0, -2.0, -1.0, 0.0, 1.5, 2.0, 7.0])
    expect = plain.sigma_um(np.array([-7.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0]), 0.01)
    assert np.array_equal(flat.sigma_um(dz, 0.01), expect)
    assert flat.sigma_um(np.float32(3.0), 0.01).dtype == np.float32


# ---------------------------------------------------------------- rendered frames


def radial_profile(w: World, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance from the silhouette (um, from the truth's projection) down the middle
    column, and the fraction of the step (0 inside the sphere, 1 in the background)."""
    cam = w.truth()["cameras"]["L"]
    (cu, cv), (kx, ky) = cam["sphere_centre_px"], cam["scale_um_per_px"]
    col = img[:, SIZE[0] // 2].astype(float)
    s = np.hypot((SIZE[0] // 2 - cu) * kx, (np.arange(SIZE[1]) - cv) * ky) - w.truth()["sphere_radius_um"]
    return s, (col - col[0]) / (col[-1] - col[0])


def blur_sigma_um(dz: float, plateau_um: float = 0.0) -> float:
    pix = (0.310**2 + 0.313**2) / 24
    return math.sqrt(SIGMA0**2 + pix + (BETA * max(abs(dz) - plateau_um / 2, 0.0)) ** 2)


MODELS = {
    "gaussian": lambda s, sigma: ncdf(s / sigma),
    "disc": lambda s, sigma: disc_area_fraction(s / (2 * sigma)),
    "halo": halo_response,
}


@pytest.mark.parametrize("psf", FAMILIES)
@pytest.mark.parametrize("dz", [0.0, 3.0, 25.0])
def test_each_family_renders_its_own_edge(psf: str, dz: float) -> None:
    """The silhouette's profile is the family's edge response at the blur of its defocus, to
    0.5 % of the step (drawn at full resolution in focus, on a grid of stride 2 or 4 beyond)."""
    w = world({"psf": psf}, quiet=True, bare=True)
    focus = w.truth()["cameras"]["L"]["focus_equator_um"] + dz
    s, frac = radial_profile(w, grab(w, focus))
    sigma = blur_sigma_um(dz)
    err = np.abs(frac - MODELS[psf](s, sigma))
    others = {f: np.abs(frac - MODELS[f](s, sigma)).max() for f in FAMILIES if f != psf}
    print(f"{psf} at dz {dz}: |profile - model| <= {err.max():.4f}, other models {others}")
    assert err.max() < 0.005
    assert min(others.values()) > 0.02  # the families are told apart by the same test


def test_every_family_renders_a_whole_default_frame() -> None:
    """Both cameras, default size and noise, focused on the equator, the hole and the tube."""
    frames = {}
    for psf in FAMILIES:
        w = World(BenchParams(optics={"psf": psf}))
        for cam, t in w.truth()["cameras"].items():
            for key in ("focus_equator_um", "focus_hole_um", "focus_tube_tip_um"):
                img = grab(w, t[key], cam)
                assert img.shape == (960, 1280) and img.dtype == np.uint8
                assert 150 < img.mean() < 210
                frames[psf, cam, key] = img.astype(float)
    for psf in ("disc", "halo"):  # same seed, same noise: what differs is the point spread
        for cam, key in {k[1:] for k in frames}:
            diff = np.abs(frames[psf, cam, key] - frames["gaussian", cam, key])
            assert diff.max() > 5 and (diff > 3).sum() > 1000


def test_the_default_is_the_gaussian_bit_for_bit() -> None:
    """Every family's off switch given explicitly (the point spread here, the capillary, the
    limb's ring and the fixed pattern of test_sim_families2) draws the default frames."""
    explicit = World(
        BenchParams(
            optics={"psf": "gaussian", "dof_plateau_um": 0.0},
            tube={"lumen_transmission": 0.92, "halo_contrast": 0.0, "inner_wall_contrast": 0.0},
            sphere={"limb_halo_contrast": 0.0},
            sensor={"prnu": 0.0, "dsnu": 0.0, "hot_pixels": 0},
        )
    )
    default = World(BenchParams())
    for cam, t in default.truth()["cameras"].items():
        for f in (t["focus_equator_um"], t["focus_hole_um"] - 2.0, t["focus_tube_tip_um"] + 20.0, 600.0):
            assert np.array_equal(grab(default, f, cam), grab(explicit, f, cam))


@pytest.mark.parametrize("dz", [20.0, 40.0])
def test_the_defocus_disc_spreads_an_edge_over_its_diameter(dz: float) -> None:
    """At defocus dz the disc's radius is r = tan(asin NA) dz: the edge leaves its plateaus
    (by more than 0.1 % of the step) over 2r; a Gaussian of the same rms width over 3.1 r."""
    r = DISC_SLOPE * dz
    widths = {}
    for psf in ("disc", "gaussian"):
        w = world({"psf": psf}, quiet=True, bare=True)
        s, frac = radial_profile(w, grab(w, w.truth()["cameras"]["L"]["focus_equator_um"] - dz))
        moving = np.flatnonzero((frac > 1e-3) & (frac < 1 - 1e-3))
        widths[psf] = (s[moving[-1]] - s[moving[0]]) / r
    print(f"edge width at dz {dz} um (r = {r:.2f} um): {widths} r")
    assert widths["disc"] == pytest.approx(2.0, abs=0.1)
    assert widths["gaussian"] > 3.0


def tenengrad(w: World, img: np.ndarray) -> float:
    """Sum of squared Sobel gradients within 40 px of the sphere's silhouette."""
    cam = w.truth()["cameras"]["L"]
    (cu, cv), (rx, ry) = cam["sphere_centre_px"], cam["sphere_radius_px"]
    f = img.astype(np.float32)
    gx, gy = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    vv, uu = np.mgrid[0 : f.shape[0], 0 : f.shape[1]]
    band = np.abs(np.hypot((uu - cu) / rx, (vv - cv) / ry) - 1) * ry < 40
    return float((gx * gx + gy * gy)[band].sum())


def test_a_halo_with_a_plateau_has_a_flat_topped_focus_curve() -> None:
    """Seeded noisy 8-bit frames: with dof_plateau_um 6 the silhouette's sharpness stays within
    2 % of its value at focus over +-3 um and falls beyond; the Gaussian's falls by a quarter."""
    plateau = 6.0
    dzs = np.array([-6.0, -4.5, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.5, 6.0])
    curves = {}
    for name, opt in (("halo", {"psf": "halo", "dof_plateau_um": plateau}), ("gaussian", {})):
        w = world(opt)
        f0 = w.truth()["cameras"]["L"]["focus_equator_um"]
        vals = np.array([tenengrad(w, grab(w, f0 + dz)) for dz in dzs])
        curves[name] = vals / vals[dzs == 0.0][0]
        print(name, dict(zip(dzs.tolist(), np.round(curves[name], 3).tolist(), strict=True)))
    top = np.abs(dzs) <= plateau / 2
    assert np.abs(curves["halo"][top] - 1).max() < 0.02
    assert curves["halo"][np.abs(dzs) == 6.0].max() < 0.85  # beyond the plateau it falls
    assert curves["gaussian"][np.abs(dzs) == 3.0].max() < 0.8


# ---------------------------------------------------------------- parameters and recipes


@pytest.mark.parametrize(
    ("optics_", "message"),
    [
        ({"psf": "airy"}, "'gaussian', 'disc' or 'halo'"),
        ({"psf": "disc", "halo_fraction": 0.2}, "halo_fraction is used only with psf: halo"),
        (
            {"halo_scale": 2.0, "halo_offset_um": 1.0},
            "halo_offset_um, halo_scale are used only with psf: halo",
        ),
        ({"psf": "halo", "halo_fraction": 1.5}, "less than or equal to 1"),
        ({"psf": "halo", "halo_scale": 0.5}, "greater than or equal to 1"),
        ({"dof_plateau_um": -1.0}, "greater than or equal to 0"),
    ],
)
def test_optics_parameters_are_checked(optics_: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        BenchParams(optics=optics_)


RECIPE = """\
name: disc_psf
description: One frame of camera L through a defocus-disc point spread.
devices:
  bench:
    use: sim.bench
    with:
      seed: 2
      optics: {psf: disc, dof_plateau_um: 2.0}
      cameras: {L: {image_size_px: [320, 240]}}
  cam_L: {use: sim.camera, with: {camera: L}}
steps:
  - id: shot
    use: grab
    with: {camera: cam_L}
outputs:
  width: ${shot.width_px}
  mean_grey: ${shot.mean}
"""


def test_a_recipe_selects_a_family(tmp_path: Path) -> None:
    recipe = tmp_path / "disc_psf.yaml"
    recipe.write_text(RECIPE)
    checked = run_cli("validate", str(recipe))
    assert checked.returncode == 0, checked.stderr
    out = run_cli(
        "run", str(recipe), "--dry-run", "--no-rrd", "--no-frames", "--json", "--logs", str(tmp_path / "logs")
    )
    assert out.returncode == 0, out.stderr
    result = out.json()
    assert result["status"] == "succeeded"
    assert result["outputs"]["width"] == 320 and 100 < result["outputs"]["mean_grey"] < 250
    broken = tmp_path / "broken.yaml"
    broken.write_text(RECIPE.replace("psf: disc", "psf: airy"))
    refused = run_cli("validate", str(broken))
    assert refused.returncode != 0 and "psf" in refused.stdout + refused.stderr
