"""More image-model families of the simulator: the glass capillary (a lumen above background, a
refraction halo, the inner wall's line), a bright ring on the sphere's limb, the sensor's fixed
pattern (PRNU, DSNU, hot pixels), and the sensor sizes and bit depths.

Rendered profiles are checked against formulas written here from the physical description in
docs/simulator.md (zones of constant transmission, blurred by a Gaussian of the defocus blur,
with an independent erf), not taken from the renderer. A layer's own profile is read off as the
ratio of two noise-free 16-bit frames that differ only in that layer: the layers multiply, so
the background and every other layer cancel.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError
from simhelpers import ncdf, project_truth
from support import run_cli

from microalign.devices.sim.params import BenchParams
from microalign.devices.sim.render import render
from microalign.devices.sim.scene import Tube
from microalign.devices.sim.world import World

NA, LAMBDA = 0.28, 0.55  # the defaults
SIGMA0, BETA = 0.21 * LAMBDA / NA, NA / (2 * math.sqrt(1 - NA * NA))
QUIET = {"noise": False, "bit_depth": 16, "gradient": [0.0, 0.0]}
FULL16 = 65535
HIDDEN_TUBE = {"wall_transmission": 1.0, "lumen_transmission": 1.0}
R_O, WALL = 8.5, 1.2  # the default tube: outer radius, wall thickness (um)


def grab(w: World, focus_um: float, camera: str = "L") -> np.ndarray:
    w.move_focus(camera, focus_um, "test")
    return w.grab(camera)


def blur_sigma_um(dz: float, scale: tuple[float, float] = (0.310, 0.313)) -> float:
    """The default Gaussian's blur at defocus dz, with the pixel's own width added."""
    return math.sqrt(SIGMA0**2 + (scale[0] ** 2 + scale[1] ** 2) / 24 + (BETA * dz) ** 2)


def blurred_zones(zones: list[tuple[float, float]], d: np.ndarray, sigma: np.ndarray | float) -> np.ndarray:
    """A profile symmetric about ``d = 0``, transmission ``t`` where ``r_next < |d| < r`` for
    each zone ``(r, t)`` listed from the outside in (1 beyond the first), blurred by a Gaussian:
    each zone is the pair of intervals it covers, each interval a difference of two erfs."""
    radii = [r for r, _ in zones] + [0.0]
    out = 1.0 - (ncdf((radii[0] - d) / sigma) - ncdf((-radii[0] - d) / sigma))
    for (r, t), r_in in zip(zones, radii[1:], strict=True):
        right = ncdf((r - d) / sigma) - ncdf((r_in - d) / sigma)
        left = ncdf((-r_in - d) / sigma) - ncdf((-r - d) / sigma)
        out = out + t * (right + left)
    return out


# ---------------------------------------------------------------- the capillary tube


class TubePatch:
    """Camera L's pixels around the tube's axis ``s_um`` up from its tip: each pixel's distance
    ``d`` (um, image plane) from the projected axis, its position ``along`` it (um, image plane,
    from the patch's centre) and the depth of the axis there; from the truth's calibration."""

    def __init__(self, w: World, s_um: float, half_px: int = 40) -> None:
        truth = w.truth()
        cam = truth["cameras"]["L"]
        tip, t = np.asarray(truth["tube_tip_um"]), np.asarray(truth["tube_vector"])
        uc, vc, self.depth_um = project_truth(cam, tip + s_um * t)
        u1, v1, z1 = project_truth(cam, tip + (s_um + 10.0) * t)
        kx, ky = cam["scale_um_per_px"]
        gx, gy = (u1 - uc) * kx, (v1 - vc) * ky
        gl = math.hypot(gx, gy)  # um of image per 10 um of tube
        hx, hy = gx / gl, gy / gl
        self.depth_per_um_image = (z1 - self.depth_um) / gl
        u0, v0 = round(uc) - half_px, round(vc) - half_px
        self.box = (slice(v0, v0 + 2 * half_px + 1), slice(u0, u0 + 2 * half_px + 1))
        vv, uu = np.mgrid[self.box]
        x, y = (uu - uc) * kx, (vv - vc) * ky
        self.along, self.d = x * hx + y * hy, y * hx - x * hy

    def sigma_um(self, dz: float = 0.0) -> np.ndarray:
        """The blur at each pixel when focused ``dz`` beyond the patch's centre: the defocus of
        the tube's axis at the pixel's position along it."""
        return np.vectorize(blur_sigma_um)(self.depth_per_um_image * self.along - dz)

    def take(self, img: np.ndarray) -> np.ndarray:
        return img[self.box].astype(float)


def tube_ratio(tube: dict[str, Any], s_um: float = 60.0, dz: float = 0.0) -> tuple[TubePatch, np.ndarray]:
    """The tube's own profile around ``s_um`` up its axis, focused ``dz`` beyond it: the frame
    with the tube over the frame with a tube of transmission 1 (noise-free, 16 bits)."""
    base = {"seed": 2, "sensor": QUIET}
    w = World(BenchParams(**base, tube=tube))
    plain = World(BenchParams(**base, tube=HIDDEN_TUBE))
    patch = TubePatch(w, s_um)
    focus = patch.depth_um + dz
    ratio = patch.take(grab(w, focus)) / patch.take(grab(plain, focus))
    return patch, ratio


def capillary_zones(tube: dict[str, Any]) -> list[tuple[float, float]]:
    """The capillary's zones across it, outside in, from docs/simulator.md: halo, outer dark band
    (the whole wall unless wall_edge_width_um), the wall's clearer glass, the inner wall's line
    (the factor 1 - c on both sides of the inner wall), the lumen."""
    r_o = tube.get("outer_diameter_um", 17.0) / 2
    wall = tube.get("wall_thickness_um", WALL)
    r_i = r_o - wall
    t_wall, t_lumen = tube.get("wall_transmission", 0.3), tube.get("lumen_transmission", 0.92)
    edge = tube.get("wall_edge_width_um")
    t_glass = tube.get("wall_glass_transmission", 0.9) if edge is not None else t_wall
    c, hw = tube.get("inner_wall_contrast", 0.0), tube.get("inner_wall_width_um", 0.4) / 2
    zones = []  # (r, t): transmission t from radius r in to the next zone's
    if tube.get("halo_contrast", 0.0) > 0:
        zones.append((r_o + tube.get("halo_width_um", 1.5), 1.0 + tube["halo_contrast"]))
    zones.append((r_o, t_wall))
    if edge is not None:
        zones.append((r_o - edge, t_glass))
    if c > 0:
        zones += [(r_i + hw, t_glass * (1 - c)), (r_i, t_lumen * (1 - c)), (r_i - hw, t_lumen)]
    else:
        zones.append((r_i, t_lumen))
    # a zone of no width (the clear glass, when half the line fills the wall inside the band)
    return [z for i, z in enumerate(zones) if i == 0 or z[0] < zones[i - 1][0]]


CAPILLARIES = {
    "default": {},
    "bright lumen": {"lumen_transmission": 1.2},
    "halo": {"halo_contrast": 0.25, "halo_width_um": 1.5},
    "inner wall": {"inner_wall_contrast": 0.6, "inner_wall_width_um": 0.5},
    "thick-walled capillary": {
        "wall_thickness_um": 2.4,
        "wall_edge_width_um": 0.9,
        "wall_glass_transmission": 1.0,
        "lumen_transmission": 1.15,
        "halo_contrast": 0.2,
        "inner_wall_contrast": 0.7,
        "inner_wall_width_um": 0.5,
    },
}


@pytest.mark.parametrize("name", list(CAPILLARIES))
@pytest.mark.parametrize(("dz", "tolerance"), [(0.0, 0.001), (12.0, 0.01)])
def test_the_tube_renders_its_zones(name: str, dz: float, tolerance: float) -> None:
    """Across the tube, within 1 um along it of the point focused on (or 12 um beyond it,
    drawn on a grid of stride 2), the profile is the capillary's zones blurred by the defocus
    blur, to 0.1 % (1 % on the coarse grid) of the background."""
    tube = CAPILLARIES[name]
    patch, ratio = tube_ratio(tube, dz=dz)
    near = np.abs(patch.along) < 1.0
    want = blurred_zones(capillary_zones(tube), patch.d, patch.sigma_um(dz))
    err = np.abs(ratio - want)[near]
    print(f"{name} at dz {dz}: zones {capillary_zones(tube)}; |profile - model| <= {err.max():.5f}")
    assert err.max() < tolerance


def profile_by_distance(patch: TubePatch, img: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """Mean of ``img`` over both sides of the tube, in bins of |d| (um), within 1 um along it."""
    near = np.abs(patch.along) < 1.0
    idx = np.digitize(np.abs(patch.d[near]), bins)
    vals = img[near]
    return np.array([vals[idx == i].mean() for i in range(1, len(bins))])


def test_a_focusing_lumen_is_brighter_than_the_background() -> None:
    """lumen_transmission 1.2: the tube's middle is 1.2 times the background (which the ratio
    is); in a real frame its pixels are brighter than the background's beside the tube."""
    patch, ratio = tube_ratio({"lumen_transmission": 1.2})
    middle = (np.abs(patch.d) < 3.0) & (np.abs(patch.along) < 1.0)
    assert ratio[middle].min() > 1.19
    w = World(BenchParams(seed=4, tube={"lumen_transmission": 1.2}))
    img = patch.take(grab(w, patch.depth_um))
    beside = (np.abs(patch.d) > R_O + 4) & (np.abs(patch.d) < R_O + 8) & (np.abs(patch.along) < 1.0)
    assert img[middle].mean() > 1.15 * img[beside].mean()


def test_a_lumen_brighter_than_full_scale_clips() -> None:
    """0.78 of full scale times 1.45 is beyond full scale: the sensor saturates at 255."""
    w = World(BenchParams(seed=4, tube={"lumen_transmission": 1.45}))
    patch = TubePatch(w, 60.0)
    img = patch.take(grab(w, patch.depth_um))
    middle = (np.abs(patch.d) < 3.0) & (np.abs(patch.along) < 1.0)
    assert np.all(img[middle] == 255)


@pytest.mark.parametrize("contrast", [0.0, 0.3])
def test_the_halo_makes_the_pixels_just_outside_the_wall_brighter(contrast: float) -> None:
    """Noisy 8-bit frames: 0.3 to 1.2 um outside the wall, brighter than the background 4 to
    8 um out by more than half the halo's contrast (less than all of it: the dark wall's blur
    reaches into the halo); without a halo, not brighter (the wall's blur only darkens)."""
    w = World(BenchParams(seed=5, tube={"halo_contrast": contrast, "halo_width_um": 1.5}))
    patch = TubePatch(w, 60.0)
    img = patch.take(grab(w, patch.depth_um))
    ad, near = np.abs(patch.d), np.abs(patch.along) < 3.0
    halo = img[near & (ad > R_O + 0.3) & (ad < R_O + 1.2)].mean()
    background = img[near & (ad > R_O + 4) & (ad < R_O + 8)].mean()
    print(f"halo_contrast {contrast}: halo {halo:.1f}, background {background:.1f}")
    if contrast:
        assert background * (1 + 0.5 * contrast) < halo < background * (1 + contrast)
    else:
        assert halo < background


def test_the_inner_wall_is_a_second_thinner_dark_line() -> None:
    """A thick-walled capillary (dark only at the outer surface, clear glass within): from the
    axis outwards the profile has two dark minima, the inner wall's at R_i (thinner, so less
    deep once blurred) and the outer band's, with clear glass between them; the lumen is brighter
    than both. Without the line, one minimum."""
    tube = CAPILLARIES["thick-walled capillary"]
    bins = np.arange(0.0, 12.01, 0.1)
    centres = (bins[1:] + bins[:-1]) / 2
    minima = {}
    for c in (0.7, 0.0):
        patch, ratio = tube_ratio({**tube, "inner_wall_contrast": c})
        prof = profile_by_distance(patch, ratio, bins)
        is_min = (prof[1:-1] < prof[:-2]) & (prof[1:-1] < prof[2:]) & (prof[1:-1] < 0.9)
        minima[c] = [
            (round(float(centres[1:-1][i]), 2), round(float(prof[1:-1][i]), 3))
            for i in np.flatnonzero(is_min)
        ]
    print("minima (|d| um, ratio):", minima)
    r_i = R_O - 2.4
    (inner, t_inner), (outer, t_outer) = minima[0.7]
    assert inner == pytest.approx(r_i, abs=0.3)
    assert outer == pytest.approx(R_O - 0.9 / 2, abs=0.3)
    assert t_outer < t_inner < 0.9
    assert len(minima[0.0]) == 1 and minima[0.0][0][0] == pytest.approx(outer, abs=0.2)


def test_the_tube_steps_without_the_extras_are_the_two_it_always_had() -> None:
    """The renderer draws the default tube from exactly the terms it always drew (so that its
    frames stay bit for bit what they were)."""
    tube = Tube((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 8.5, 7.3, 3000.0, 0.3, 0.92)
    assert tube.cross_steps() == ((8.5, 0.3 - 1.0), (7.3, 0.92 - 0.3))
    assert tube.outer_extent_um() == 8.5


# ---------------------------------------------------------------- the limb's bright ring

SMALL = {"L": {"image_size_px": [320, 240], "sphere_centre_px": [160.0, 120.0 - 250 / 0.313]}}
"""Camera L on a 320 x 240 frame with the bottom of the silhouette at its centre."""
BARE = {
    "hole": {"rim_contrast": 0.0, "bottom_contrast": 0.0, "wall_contrast": 0.0, "interior_gain": 0.0},
    "tube": HIDDEN_TUBE,
}
"""Hole and tube out of the way."""


def limb_profile(sphere: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance from the silhouette (um, from the truth) down the middle column, and
    the transmission there (the frame over the background), focused on the equator."""
    sensor = {**QUIET, "background_level": DIM}
    w = World(BenchParams(seed=3, sensor=sensor, cameras=SMALL, sphere=sphere, **BARE))
    cam = w.truth()["cameras"]["L"]
    img = grab(w, cam["focus_equator_um"])
    (cu, cv), (kx, ky) = cam["sphere_centre_px"], cam["scale_um_per_px"]
    s = np.hypot((160 - cu) * kx, (np.arange(240) - cv) * ky) - w.truth()["sphere_radius_um"]
    return s, img[:, 160].astype(float) / (DIM * FULL16)


DIM = 0.6
"""A background dim enough that a ring of +0.3 stays below full scale (at 0.78 it clips)."""


LIMB = {"shell_thickness_um": 100.0, "edge_transmission": 0.5, "interior_transmission": 0.5}
"""One step from 1 to 0.5 at the silhouette, the inner wall's ring far inside."""


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_the_limb_ring_is_where_its_side_says(side: str) -> None:
    """A ring of +0.3 over 2 um: outside, from the silhouette out; inside, just within the
    2 x 2.5 um refraction band. The profile is the zones blurred, to 0.3 %; the ring's middle
    is brighter than what it lies on by nearly its contrast; the silhouette (the step into the
    band) stays where it was."""
    c, width, band = 0.3, 2.0, 2.5
    sphere = {**LIMB, "limb_halo_contrast": c, "limb_halo_width_um": width, "limb_halo_side": side}
    s, t = limb_profile(sphere)
    sigma = blur_sigma_um(0.0)
    if side == "outside":  # zones in s (um), outside in: the ring, then the sphere at 0.5
        want = 1.0 + c * (ncdf((width - s) / sigma) - ncdf(-s / sigma)) - 0.5 * ncdf(-s / sigma)
        middle, under = width / 2, 1.0
    else:
        lo, hi = -2 * band - width, -2 * band
        want = 1.0 - 0.5 * ncdf(-s / sigma) + c * (ncdf((hi - s) / sigma) - ncdf((lo - s) / sigma))
        middle, under = (lo + hi) / 2, 0.5
    assert np.abs(t - want).max() < 0.003
    ring = np.abs(s - middle) < 0.4
    assert ring.sum() >= 2 and t[ring].min() > under + 0.8 * c
    plain_s, plain_t = limb_profile(LIMB)
    half = (1.0 + c + 0.5) / 2 if side == "outside" else 0.75  # half-way down the silhouette's step
    edge = (s > -1.5) & (s < 0.7)  # down the column, inside to outside: the step rises
    assert np.all(np.diff(t[edge]) > 0) and np.all(np.diff(plain_t[edge]) > 0)
    crossing = np.interp(half, t[edge], s[edge])
    plain_crossing = np.interp(0.75, plain_t[edge], plain_s[edge])
    assert crossing == pytest.approx(plain_crossing, abs=0.03) and abs(crossing) < 0.03


@pytest.mark.parametrize("psf", ["gaussian", "disc", "halo"])
@pytest.mark.parametrize("side", ["outside", "inside"])
def test_the_limb_ring_adds_its_light_at_every_blur(psf: str, side: str) -> None:
    """Blur spreads the ring but keeps its light: down the middle column (radial there, one
    pixel is k_y um of s), the frame with the ring exceeds the frame without by c x width um of
    background, in focus and defocused (coarse grids), for every point-spread family."""
    c, width = 0.3, 2.0
    ring = {"limb_halo_contrast": c, "limb_halo_width_um": width, "limb_halo_side": side}
    for dz in (0.0, 4.0, 10.0):
        cols = []
        for sphere in ({**LIMB, **ring}, LIMB):
            sensor = {**QUIET, "background_level": DIM}
            w = World(
                BenchParams(seed=3, optics={"psf": psf}, sensor=sensor, cameras=SMALL, sphere=sphere, **BARE)
            )
            cols.append(grab(w, w.truth()["cameras"]["L"]["focus_equator_um"] + dz)[:, 160].astype(float))
        excess = (cols[0] - cols[1]) / (DIM * FULL16)
        light = excess.sum() * 0.313
        print(f"{psf} {side} dz {dz}: light {light:.4f} um (c x width = {c * width})")
        assert excess.min() > -1e-4 and light == pytest.approx(c * width, rel=0.002)


# ---------------------------------------------------------------- the fixed pattern

PATTERN_CAMERAS = {c: {"image_size_px": [320, 240]} for c in ("L", "R")}


def pattern_world(sensor: dict[str, Any], seed: int = 11, **extra: Any) -> World:
    return World(BenchParams(seed=seed, sensor={**QUIET, **sensor}, cameras=PATTERN_CAMERAS, **extra))


def frames(w: World, camera: str = "L") -> list[np.ndarray]:
    """Two grabs of ``camera``: focused on its hole, then 40 um off."""
    f = w.truth()["cameras"][camera]["focus_hole_um"]
    return [grab(w, f, camera).astype(float), grab(w, f + 40.0, camera).astype(float)]


def test_prnu_is_a_fixed_gain_per_camera() -> None:
    """The frame over the plain frame is the pixels' gain: rms prnu, the same on every grab
    (whatever the focus), the same for the same seed, other for the other camera and seed."""
    prnu = 0.02
    plain = {c: frames(pattern_world({}), c) for c in ("L", "R")}
    gains = {}
    for c in ("L", "R"):
        got = frames(pattern_world({"prnu": prnu}), c)
        gains[c] = [g / p for g, p in zip(got, plain[c], strict=True)]
    g0, g1 = gains["L"]
    assert np.abs(g0 - g1).max() < 1e-4  # the same pattern on the second grab, 40 um off focus
    assert (g0 - 1).std() == pytest.approx(prnu, rel=0.03) and abs((g0 - 1).mean()) < 0.001
    again = frames(pattern_world({"prnu": prnu}))[0] / plain["L"][0]
    assert np.abs(again - g0).max() < 1e-4  # a new bench with the same seed
    other_seed = frames(pattern_world({"prnu": prnu}, seed=12))[0] / frames(pattern_world({}, seed=12))[0]
    for other in (gains["R"][0], other_seed):
        assert abs(np.corrcoef((g0 - 1).ravel(), (other - 1).ravel())[0, 1]) < 0.03


def test_dsnu_is_a_fixed_offset_per_camera() -> None:
    """The frame minus the plain frame is the pixels' offset: rms dsnu of full scale, zero
    mean, the same on every grab, other for the other camera."""
    dsnu = 0.004
    plain = {c: frames(pattern_world({}), c) for c in ("L", "R")}
    offsets = {
        c: [g - p for g, p in zip(frames(pattern_world({"dsnu": dsnu}), c), plain[c], strict=True)]
        for c in ("L", "R")
    }
    o0, o1 = offsets["L"]
    assert np.abs(o0 - o1).max() <= 1.0  # rounding to whole DN only
    assert o0.std() == pytest.approx(dsnu * FULL16, rel=0.03) and abs(o0.mean()) < 0.02 * o0.std()
    assert abs(np.corrcoef(o0.ravel(), offsets["R"][0].ravel())[0, 1]) < 0.03


def test_hot_pixels_are_fixed_per_camera() -> None:
    """Exactly hot_pixels pixels stand 5 % of full scale or more above the plain frame (or at
    full scale), at the same places on every grab, at other places in the other camera."""
    n = 60
    plain = {c: frames(pattern_world({}), c) for c in ("L", "R")}
    where = {}
    for c in ("L", "R"):
        got = frames(pattern_world({"hot_pixels": n}), c)
        sets = []
        for g, p in zip(got, plain[c], strict=True):
            diff = g - p
            hot = diff > 0.04 * FULL16
            assert hot.sum() == n
            assert np.all(diff[~hot] == 0)
            assert np.all(diff[hot] >= np.minimum(0.05 * FULL16, FULL16 - p[hot]) - 1)
            sets.append(set(np.flatnonzero(hot).tolist()))
        assert sets[0] == sets[1]
        where[c] = sets[0]
    assert len(where["L"] & where["R"]) <= 1


def test_each_pattern_keeps_its_own_stream() -> None:
    """Turning on one pattern leaves the others as they were: the gain with dust, offsets and
    hot pixels on is the gain alone (away from the hot pixels), and the dust the dust alone."""
    base = frames(pattern_world({}))[0]
    gain = frames(pattern_world({"prnu": 0.02}))[0] / base
    dust = frames(pattern_world({"dust_specks": 30}))[0] / base
    both = frames(pattern_world({"prnu": 0.02, "dust_specks": 30}))[0] / base
    assert np.abs(both - gain * dust).max() < 1e-4
    everything = pattern_world({"prnu": 0.02, "hot_pixels": 40})
    hot = frames(pattern_world({"hot_pixels": 40}))[0] != base
    assert np.abs((frames(everything)[0] / base - gain)[~hot]).max() < 1e-4


def test_the_patterns_draw_nothing_from_the_frame_generator() -> None:
    """The fixed patterns come from the camera's seed: a frame with them uses up exactly the
    random bytes of one without, so every frame's noise stays what it was."""
    states = []
    for sensor in ({}, {"prnu": 0.01, "dsnu": 0.002, "hot_pixels": 20}):
        w = World(BenchParams(seed=1, sensor=sensor, cameras=PATTERN_CAMERAS))
        rng = np.random.default_rng(9)
        render(w.scene(), w.views["L"], w._sensors["L"], 150.0, rng)
        states.append(rng.bit_generator.state["state"])
    assert states[0] == states[1]


# ---------------------------------------------------------------- defaults, sizes, parameters

OFF = {
    "tube": {
        "lumen_transmission": 0.92,
        "halo_contrast": 0.0,
        "halo_width_um": 3.0,
        "inner_wall_contrast": 0.0,
        "inner_wall_width_um": 0.8,
    },
    "sphere": {"limb_halo_contrast": 0.0, "limb_halo_width_um": 5.0, "limb_halo_side": "inside"},
    "sensor": {"prnu": 0.0, "dsnu": 0.0, "hot_pixels": 0},
}
"""Every new parameter given, at a value that turns its family off (widths are then unused)."""


def test_the_new_parameters_off_draw_the_default_frames_bit_for_bit() -> None:
    default, explicit = World(BenchParams()), World(BenchParams(**OFF))
    for cam, t in default.truth()["cameras"].items():
        for f in (t["focus_equator_um"], t["focus_hole_um"] - 2.0, t["focus_tube_tip_um"] + 20.0, 600.0):
            assert np.array_equal(grab(default, f, cam), grab(explicit, f, cam))


ALL_ON = {
    "tube": {"lumen_transmission": 1.2, "halo_contrast": 0.3, "inner_wall_contrast": 0.4},
    "sphere": {"limb_halo_contrast": 0.25},
    "sensor": {"prnu": 0.01, "dsnu": 0.003, "hot_pixels": 200, "dust_specks": 10, "vignetting": 0.2},
}


@pytest.mark.parametrize("size", [(640, 480), (2048, 1536)])
@pytest.mark.parametrize("bits", [8, 12, 16])
@pytest.mark.parametrize("options", ["default", "all new options"])
def test_sensor_sizes_and_bit_depths_render(size: tuple[int, int], bits: int, options: str) -> None:
    """Both sizes at 8, 12 and 16 bits: the frame has the size and type, stays within full
    scale with a bright background, and the hole's rim and the tube's tip are in the frame and
    show as dark."""
    extra = ALL_ON if options != "default" else {}
    sensor = {**extra.get("sensor", {}), "bit_depth": bits}
    cameras = {c: {"image_size_px": list(size)} for c in ("L", "R")}
    w = World(BenchParams(seed=6, **{**extra, "sensor": sensor, "cameras": cameras}))
    full = (1 << bits) - 1
    cam = w.truth()["cameras"]["L"]
    img = grab(w, cam["focus_hole_um"])
    assert img.shape == (size[1], size[0]) and img.dtype == (np.uint8 if bits == 8 else np.uint16)
    assert img.max() <= full and 0.55 * full < np.median(img) < 0.9 * full
    for key in ("hole_centre_px", "tube_tip_px"):
        u, v = cam[key]
        assert 0 <= u < size[0] and 0 <= v < size[1]
    hu, hv = (round(x) for x in cam["hole_centre_px"])
    near_hole = img[max(0, hv - 40) : hv + 40, hu - 40 : hu + 40].astype(float)
    assert np.percentile(near_hole, 2) < 0.8 * np.median(img)


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"tube": {"lumen_transmission": 1.6}}, "less than or equal to 1.5"),
        ({"tube": {"lumen_transmission": -0.1}}, "greater than or equal to 0"),
        ({"tube": {"halo_contrast": -0.1}}, "greater than or equal to 0"),
        ({"tube": {"halo_contrast": 1.5}}, "less than or equal to 1"),
        ({"tube": {"halo_width_um": 0.0}}, "greater than 0"),
        ({"tube": {"inner_wall_contrast": 1.2}}, "less than or equal to 1"),
        ({"tube": {"inner_wall_width_um": -1.0}}, "greater than 0"),
        (
            {"tube": {"inner_wall_contrast": 0.5, "inner_wall_width_um": 1.5}},
            "inner_wall_width_um 1.5 must be at most tube.wall_thickness_um 1.2",
        ),
        ({"tube": {"wall_edge_width_um": 1.2}}, "wall_edge_width_um 1.2 must be less than"),
        ({"tube": {"wall_glass_transmission": 0.8}}, "wall_glass_transmission is used only with"),
        (
            {"tube": {"wall_edge_width_um": 1.0, "inner_wall_contrast": 0.5, "inner_wall_width_um": 0.6}},
            "must fit in wall_thickness_um",
        ),
        ({"sphere": {"limb_halo_contrast": -0.2}}, "greater than or equal to 0"),
        ({"sphere": {"limb_halo_width_um": 0.0}}, "greater than 0"),
        ({"sphere": {"limb_halo_side": "above"}}, "'outside' or 'inside'"),
        (
            {
                "sphere": {
                    "radius_um": 5.0,
                    "edge_band_um": 2.0,
                    "limb_halo_contrast": 0.2,
                    "limb_halo_side": "inside",
                },
                "hole": {"diameter_um": 4.0},
            },
            "the inside limb ring reaches 6.0 um in",
        ),
        ({"sensor": {"prnu": 0.5}}, "less than or equal to 0.2"),
        ({"sensor": {"prnu": -0.01}}, "greater than or equal to 0"),
        ({"sensor": {"dsnu": 0.2}}, "less than or equal to 0.1"),
        ({"sensor": {"hot_pixels": -1}}, "greater than or equal to 0"),
        (
            {"sensor": {"hot_pixels": 5000}, "cameras": {"R": {"image_size_px": [640, 480]}}},
            "more than one pixel in a hundred of camera 'R'",
        ),
    ],
)
def test_new_parameters_are_checked(params: dict[str, Any], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        BenchParams(**params)


RECIPE = """\
name: capillary
description: One frame of camera L with the capillary, limb ring and fixed-pattern families on.
devices:
  bench:
    use: sim.bench
    with:
      seed: 2
      tube: {lumen_transmission: 1.2, halo_contrast: 0.3, inner_wall_contrast: 0.4}
      sphere: {limb_halo_contrast: 0.2, limb_halo_side: inside}
      sensor: {prnu: 0.01, dsnu: 0.002, hot_pixels: 50}
      cameras: {L: {image_size_px: [320, 240]}}
  cam_L: {use: sim.camera, with: {camera: L}}
steps:
  - id: shot
    use: grab
    with: {camera: cam_L}
outputs:
  width: ${shot.width_px}
"""


def test_a_recipe_selects_the_new_families(tmp_path: Path) -> None:
    recipe = tmp_path / "capillary.yaml"
    recipe.write_text(RECIPE)
    checked = run_cli("validate", str(recipe))
    assert checked.returncode == 0, checked.stderr
    broken = tmp_path / "broken.yaml"
    broken.write_text(RECIPE.replace("halo_contrast: 0.3", "halo_contrast: -0.3"))
    refused = run_cli("validate", str(broken))
    assert refused.returncode != 0 and "halo_contrast" in refused.stdout + refused.stderr


# ---------------------------------------------------------------- the pictures in the docs

DOCS = Path(__file__).resolve().parents[2] / "docs"


def test_the_pictures_the_docs_show_exist_and_are_small() -> None:
    """Every picture docs/simulator.md shows is in docs/images/, an 8-bit greyscale PNG under
    60 KB, and every picture there is shown; the script's parameters are valid bench
    parameters (the pictures are made from them: ``docs/images/make_pictures.py``)."""
    import importlib.util
    import re

    text = (DOCS / "simulator.md").read_text(encoding="utf-8")
    shown = set(re.findall(r"!\[[^\]]*\]\(images/([^)]+)\)", text))
    made = {p.name for p in (DOCS / "images").glob("*.png")}
    assert shown == made and len(made) == 9
    for name in made:
        data = (DOCS / "images" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 60_000, name
        assert data[24] == 8 and data[25] == 0, f"{name}: not 8-bit greyscale"  # IHDR depth, colour type
    spec = importlib.util.spec_from_file_location("make_pictures", DOCS / "images" / "make_pictures.py")
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    for params in (*script.FAMILIES.values(), script.FIXED_PATTERN):
        BenchParams(seed=script.SEED, **params)
