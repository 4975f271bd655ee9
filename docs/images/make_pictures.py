"""Pictures of the simulated bench's image-model families, for docs/simulator.md.

Run from the repository root with the project's environment::

    .venv/bin/python docs/images/make_pictures.py

It writes ``docs/images/sim-<family>.png``: for each image-model family, camera L's frame
around the three things the measurement looks at, each focused on: the sphere's limb (360 px
square at half size, focused on the equator), the hole and the tube 40 um up from its tip (180 px
squares at full size); ``sim-fixed-pattern.png`` (the whole frame at a quarter size beside a
patch of pixels drawn 2 x 2), ``sim-12bit.png`` (8 and 12 bits with the contrast stretched) and
``sim-overview.png``, a whole frame with its parts labelled. They are rendered from the bench
parameters written below (seed 7), so they show what those parameters do, and the script reruns
to the same files. They are 8-bit greyscale (a deeper frame is scaled to 8 bits) and kept under
60 KB: the noise is what takes the space, and shrinking a crop by area averages it down.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from microalign.devices.sim.params import BenchParams
from microalign.devices.sim.scene import project
from microalign.devices.sim.world import World

OUT = Path(__file__).resolve().parent
SEED = 7
CAMERA = "L"
HALF = 180
"""Half the side of a crop (px of the frame)."""
SHRINK = 2
"""A crop is shown at 1/SHRINK of its size."""
TUBE_POINT_UM = 40.0
"""Where the tube crop is centred and focused: this far up the tube from its tip."""

FAMILIES: dict[str, dict[str, Any]] = {
    "default": {},
    "capillary": {
        "tube": {
            "wall_thickness_um": 2.4,
            "wall_edge_width_um": 0.9,
            "wall_glass_transmission": 1.0,
            "lumen_transmission": 1.15,
            "halo_contrast": 0.35,
            "halo_width_um": 1.5,
            "inner_wall_contrast": 0.7,
            "inner_wall_width_um": 0.5,
        }
    },
    "disc-psf": {"optics": {"psf": "disc"}},
    "halo-psf": {"optics": {"psf": "halo"}},
    "limb-halo": {"sphere": {"limb_halo_contrast": 0.3, "limb_halo_width_um": 2.0}},
    "limb-halo-inside": {
        "sphere": {"limb_halo_contrast": 0.3, "limb_halo_width_um": 2.0, "limb_halo_side": "inside"}
    },
}
"""Each family's bench parameters (on top of the seed), shown as limb, hole and tube crops."""

FIXED_PATTERN: dict[str, Any] = {
    "sensor": {"prnu": 0.03, "dsnu": 0.01, "hot_pixels": 3000, "dust_specks": 40, "vignetting": 0.3}
}
"""Exaggerated so that they show at 8 bits (the docs suggest prnu 0.01 and a few hot pixels)."""


def world(params: dict[str, Any]) -> World:
    return World(BenchParams(seed=SEED, **params))


def to8(img: NDArray[Any], bits: int) -> NDArray[np.uint8]:
    """An ``bits``-deep frame as 8 bits (full scale to 255)."""
    if bits == 8:
        return img.astype(np.uint8)
    return np.clip(np.rint(img.astype(np.float64) * 255 / ((1 << bits) - 1)), 0, 255).astype(np.uint8)


def crop(img: NDArray[Any], centre: tuple[float, float], half: int = HALF) -> NDArray[Any]:
    """The ``2 half`` square around ``centre`` (u, v), the frame's edge repeated beyond it."""
    u, v = round(centre[0]), round(centre[1])
    padded = cv2.copyMakeBorder(img, half, half, half, half, cv2.BORDER_REPLICATE)
    return padded[v : v + 2 * half, u : u + 2 * half]


def shrink(img: NDArray[np.uint8], factor: int = SHRINK) -> NDArray[np.uint8]:
    h, w = img.shape
    out: NDArray[np.uint8] = cv2.resize(img, (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    return out


def label(img: NDArray[np.uint8], text: str, org: tuple[int, int] = (5, 16), scale: float = 0.45) -> None:
    """White text on a dark box (``org`` its baseline's left end), readable on any grey."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = org
    cv2.rectangle(img, (x - 3, y - th - 3), (x + tw + 2, y + base), 30, cv2.FILLED)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, 255, 1, cv2.LINE_AA)


def side_by_side(panels: list[NDArray[np.uint8]], gap: int = 4) -> NDArray[np.uint8]:
    h = max(p.shape[0] for p in panels)
    parts: list[NDArray[np.uint8]] = []
    for i, p in enumerate(panels):
        if i:
            parts.append(np.full((h, gap), 255, np.uint8))
        parts.append(cv2.copyMakeBorder(p, 0, h - p.shape[0], 0, 0, cv2.BORDER_CONSTANT, value=255))
    return np.hstack(parts)


def tube_point(w: World, s_um: float) -> tuple[float, float, float]:
    """``(u, v, depth)`` in camera L of the tube's axis ``s_um`` up from its tip."""
    tip, axis = np.asarray(w.manipulator_um()), np.asarray(w.params.tube.vector)
    x, y, z = (float(c) for c in tip + s_um * axis)
    return project(w.views[CAMERA], w.optics, (x, y, z))


def limb_point(w: World) -> tuple[float, float]:
    """Where the silhouette crosses the frame's vertical through the sphere centre's image."""
    cam = w.truth()["cameras"][CAMERA]
    (cu, cv), (_, ry) = cam["sphere_centre_px"], cam["sphere_radius_px"]
    return cu, cv + ry


def grab(w: World, focus_um: float) -> NDArray[np.uint8]:
    w.move_focus(CAMERA, focus_um, "pictures")
    return to8(w.grab(CAMERA), w.bit_depth(CAMERA))


def three_crops(w: World) -> list[NDArray[np.uint8]]:
    """The limb (focused on the equator), the hole and the tube, each shrunk and labelled."""
    cam = w.truth()["cameras"][CAMERA]
    tu, tv, tz = tube_point(w, TUBE_POINT_UM)
    shots = (
        ("limb, 1/2", limb_point(w), cam["focus_equator_um"], SHRINK),
        ("hole, 1:1", tuple(cam["hole_centre_px"]), cam["focus_hole_um"], 1),
        ("tube, 1:1", (tu, tv), tz, 1),
    )
    panels = []
    for name, centre, focus, factor in shots:
        p = np.ascontiguousarray(shrink(crop(grab(w, focus), centre, HALF * factor // SHRINK), factor))
        label(p, name)
        panels.append(p)
    return panels


def save(name: str, img: NDArray[np.uint8]) -> None:
    path = OUT / f"sim-{name}.png"
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(
        f"{path.relative_to(OUT.parent.parent)}: {img.shape[1]} x {img.shape[0]}, {path.stat().st_size} bytes"
    )


def fixed_pattern() -> NDArray[np.uint8]:
    """The whole frame at a quarter size (vignetting, dust) and background near the tube with
    each pixel drawn 2 x 2 (hot pixels, the pixels' gain and offset spread)."""
    w = world(FIXED_PATTERN)
    cam = w.truth()["cameras"][CAMERA]
    frame = grab(w, cam["focus_hole_um"])
    whole = np.ascontiguousarray(shrink(frame, 4))
    label(whole, "whole frame, 1/4")
    tu, tv, _ = tube_point(w, TUBE_POINT_UM)
    near = crop(frame, (tu + 120, tv), half=60)
    near = np.ascontiguousarray(cv2.resize(near, (240, 240), interpolation=cv2.INTER_NEAREST))
    label(near, "pixels x2")
    return side_by_side([whole, near])


def bit_depths() -> NDArray[np.uint8]:
    """A limb defocused by 1 mm without noise, a grey range of about 12 8-bit levels stretched to
    the full 8 bits: an 8-bit frame shows bands where a 12-bit one is smooth (with noise on, the
    noise dithers the bands away in both); then a 12-bit frame as it is."""
    panels = []
    window: tuple[float, float] | None = None
    for bits in (8, 12):
        w = world({"sensor": {"bit_depth": bits, "noise": False}})
        cam = w.truth()["cameras"][CAMERA]
        w.move_focus(CAMERA, cam["focus_equator_um"] + 1000.0, "pictures")
        grey = crop(w.grab(CAMERA), limb_point(w)).astype(np.float64) * 255 / ((1 << bits) - 1)
        if window is None:  # the same grey window for both
            window = (float(np.percentile(grey, 1)), float(np.percentile(grey, 99)))
        lo, hi = window
        stretched = np.clip(np.rint((grey - lo) * 255 / (hi - lo)), 0, 255).astype(np.uint8)
        p = np.ascontiguousarray(shrink(stretched))
        label(p, f"{bits} bit, x{255 / (hi - lo):.0f} contrast")
        panels.append(p)
    w = world({"sensor": {"bit_depth": 12}})
    cam = w.truth()["cameras"][CAMERA]
    hole = crop(grab(w, cam["focus_hole_um"]), tuple(cam["hole_centre_px"]), HALF // SHRINK)
    p = np.ascontiguousarray(hole)
    label(p, "12 bit, hole, 1:1")
    panels.append(p)
    return side_by_side(panels)


def overview() -> NDArray[np.uint8]:
    """Camera L's whole default frame at 2/5 size, with the silhouette, the sphere, the hole and
    the tube labelled. The silhouette, the hole and the tube lie 150 to 200 um apart in depth,
    50 depths of field: no real frame shows them all sharp, so this one is drawn with a depth-of-
    field plateau (``optics.dof_plateau_um``) 600 um deep, focused midway, and without noise
    (which would make the file four times as large)."""
    w = world({"sensor": {"noise": False}, "optics": {"dof_plateau_um": 600.0}})
    cam = w.truth()["cameras"][CAMERA]
    f = 0.4
    frame = grab(w, (cam["focus_equator_um"] + cam["focus_tube_tip_um"]) / 2)
    h, wd = frame.shape
    img = np.ascontiguousarray(cv2.resize(frame, (round(wd * f), round(h * f)), interpolation=cv2.INTER_AREA))
    (cu, cv), (rx, ry) = cam["sphere_centre_px"], cam["sphere_radius_px"]
    hu, hv = cam["hole_centre_px"]
    tu, tv = cam["tube_tip_px"]
    bu, bv, _ = tube_point(w, 300.0)

    def at(u: float, v: float) -> tuple[int, int]:
        return round(u * f), round(v * f)

    def on_limb(u: float) -> tuple[float, float]:
        return u, cv + ry * math.sqrt(1 - ((u - cu) / rx) ** 2)

    def arrow(start: tuple[float, float], end: tuple[float, float]) -> None:
        for colour, thick in ((0, 3), (255, 1)):  # outlined: visible on bright and dark
            cv2.arrowedLine(img, at(*start), at(*end), colour, thick, cv2.LINE_AA, tipLength=0.15)

    su, sv = on_limb(960.0)
    arrow((su + 40, sv + 90), (su + 4, sv + 8))
    label(img, "silhouette: dark refraction band", at(su - 330, sv + 125))
    label(img, "sphere, 500 um", at(250, 170))
    for colour, thick in ((0, 3), (255, 1)):
        cv2.circle(img, at(hu, hv), round(24 / 0.31 * f), colour, thick, cv2.LINE_AA)
    label(img, "hole, 20 um", at(hu + 95, hv + 10))
    arrow((tu + 150, tv + 60), (tu + 14, tv + 4))
    label(img, "tube tip", at(tu + 160, tv + 75))
    mu, mv = (tu + bu) / 2, (tv + bv) / 2
    arrow((mu + 150, mv), (mu + 40, mv))
    label(img, "glass tube, 17 um", at(mu + 160, mv + 12))
    label(img, "background", at(40, 700))
    label(
        img,
        f"camera {CAMERA}: 1280 x 960 px at 2/5, 0.31 um/px; all in focus, no noise",
        (6, img.shape[0] - 8),
        0.38,
    )
    return img


def main() -> None:
    for name, params in FAMILIES.items():
        save(name, side_by_side(three_crops(world(params))))
    save("fixed-pattern", fixed_pattern())
    save("12bit", bit_depths())
    save("overview", overview())


if __name__ == "__main__":
    main()
