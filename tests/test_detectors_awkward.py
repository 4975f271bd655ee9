"""No detector raises anything but a MeasurementError, whatever the frame.

Each detector meets frames made here at test time that no bench renders on purpose: blank,
saturated, black and pure-noise frames; a dark band along a frame border, partly out of the
field, crossing the whole frame or ending in it; a dark half-plane; a dust ring; a tiny frame; a
frame of another bit depth. A detector either finds something, with finite numbers, or says what
it saw with a MeasurementError: an IndexError, TypeError or ValueError from inside it would reach
the user as "internal error".
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import run_cli

from microalign.engine._core.errors import MeasurementError
from microalign.plugins.vision.hole import find_hole_rim, locate_hole
from microalign.plugins.vision.sphere import find_sphere_edge
from microalign.plugins.vision.tip import locate_tip
from microalign.plugins.vision.tube import find_tube

SCALE = (0.310, 0.313)
H, W = 480, 640
BG = 0.78


def _band(theta_deg: float, offset_px: float, width_px: float, depth: float = 0.5) -> np.ndarray:
    """A straight dark band (a tube seen sharp) at angle ``theta_deg``, ``offset_px`` from the
    frame's centre, ``width_px`` across; its walls darker than its lumen."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    t = np.radians(theta_deg)
    d = (u - W / 2) * -np.sin(t) + (v - H / 2) * np.cos(t) - offset_px
    wall = np.exp(-0.5 * ((np.abs(d) - width_px / 2) / 2.0) ** 2)
    return BG * (1 - depth * wall)


def _half(theta_deg: float, offset_px: float) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    t = np.radians(theta_deg)
    d = (u - W / 2) * -np.sin(t) + (v - H / 2) * np.cos(t) - offset_px
    return np.where(d > 0, 0.25, BG)


def _ring(cu: float, cv: float, r: float, width: float = 2.0) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rr = np.hypot(u - cu, v - cv)
    return BG * (1 - 0.6 * np.exp(-0.5 * ((rr - r) / width) ** 2))


def _noise(seed: int, sigma: float = 0.05) -> np.ndarray:
    return np.clip(BG + np.random.default_rng(seed).normal(0, sigma, (H, W)), 0, 1)


def _ending_band() -> np.ndarray:
    img = _band(80, 0, 55)
    img[: H // 2] = BG  # the tube ends in mid-frame (no tip model: a cut)
    return img


@dataclass(frozen=True)
class Frame:
    id: str
    make: Callable[[], np.ndarray]


FRAMES = [
    Frame("blank", lambda: np.full((H, W), BG)),
    Frame("saturated", lambda: np.ones((H, W))),
    Frame("black", lambda: np.zeros((H, W))),
    Frame("noise", lambda: _noise(1)),
    Frame("strong-noise", lambda: _noise(2, 0.3)),
    Frame("band-along-top-border", lambda: _band(0, -H / 2 + 3, 55)),
    Frame("band-along-left-border", lambda: _band(90, -W / 2 + 5, 55)),
    Frame("band-half-out", lambda: _band(0, -H / 2, 55)),
    Frame("band-across", lambda: _band(75, 10, 55)),
    Frame("band-diagonal-corner", lambda: _band(45, 380, 55)),
    Frame("thin-line", lambda: _band(30, 0, 3)),
    Frame("band-ending-in-frame", _ending_band),
    Frame("half-plane", lambda: _half(10, 40)),
    Frame("half-plane-corner", lambda: _half(45, 350)),
    Frame("dust-ring", lambda: _ring(300, 200, 30)),
    Frame("huge-ring", lambda: _ring(320, 1000, 900)),
    Frame("tiny", lambda: np.full((8, 8), BG)),
    Frame("one-row", lambda: np.full((1, W), BG)),
    Frame("uint8-band", lambda: (255 * _band(60, 0, 55)).astype(np.uint8)),
    Frame("uint16-noise", lambda: (65535 * _noise(3)).astype(np.uint16)),
]


def _sphere(img: np.ndarray) -> Any:
    return find_sphere_edge(img, scale_um_per_px=SCALE)


def _hole_position(img: np.ndarray) -> Any:
    return locate_hole(img, scale_um_per_px=SCALE, within=((W / 2, H / 2), 0.4 * W))


def _hole_rim(img: np.ndarray) -> Any:
    return find_hole_rim([img, img, img], scale_um_per_px=SCALE)


def _hole_rim_at(img: np.ndarray) -> Any:
    return find_hole_rim([img, img], scale_um_per_px=SCALE, rough_center_px=(W / 2, H / 2))


def _tube(img: np.ndarray) -> Any:
    return find_tube(img, scale_um_per_px=SCALE, direction_hint=(0.0, 1.0))


def _tube_excluding(img: np.ndarray) -> Any:
    return find_tube(
        img, scale_um_per_px=SCALE, exclude_circle=((W / 2, H + 300), 400.0), roi=(10, 10, W - 10, H - 10)
    )


def _tip(img: np.ndarray) -> Any:
    return locate_tip(img, scale_um_per_px=SCALE, direction_hint=(0.0, -1.0))


DETECTORS: dict[str, Callable[[np.ndarray], Any]] = {
    "sphere_edge": _sphere,
    "hole_position": _hole_position,
    "hole_rim": _hole_rim,
    "hole_rim_at": _hole_rim_at,
    "tube": _tube,
    "tube_excluding": _tube_excluding,
    "tip": _tip,
}


def _numbers(value: Any) -> list[float]:
    """Every number in a detector's result (dataclass fields, tuples, arrays)."""
    if isinstance(value, (int, float, np.integer, np.floating)):
        return [float(value)]
    if isinstance(value, np.ndarray):
        return [float(x) for x in value.ravel()] if value.dtype.kind in "fiu" else []
    if isinstance(value, (tuple, list)):
        return [x for item in value for x in _numbers(item)]
    fields = getattr(value, "__dataclass_fields__", None)
    if fields:
        return [x for name in fields for x in _numbers(getattr(value, name))]
    return []


@pytest.mark.parametrize("frame", FRAMES, ids=[f.id for f in FRAMES])
@pytest.mark.parametrize("detector", list(DETECTORS), ids=list(DETECTORS))
def test_a_detector_finds_something_finite_or_says_what_it_saw(detector: str, frame: Frame) -> None:
    img = frame.make()
    try:
        result = DETECTORS[detector](img)
    except MeasurementError as exc:
        assert str(exc).strip(), "a MeasurementError must say what was seen"
        return
    numbers = _numbers(result)
    assert numbers, f"{detector} returned nothing measurable: {result!r}"
    assert all(np.isfinite(numbers)), f"{detector} returned non-finite numbers on {frame.id}"


def _composite(seed: int) -> np.ndarray:
    """A frame of random clutter: bands of random width, angle and contrast, rings, a dark
    half-plane, a gradient, saturation and noise, each present or not."""
    rng = np.random.default_rng(seed)
    img = np.full((H, W), BG)
    for _ in range(int(rng.integers(0, 3))):
        img *= (
            _band(rng.uniform(0, 180), rng.uniform(-400, 400), rng.uniform(2, 120), rng.uniform(0.05, 0.9))
            / BG
        )
    for _ in range(int(rng.integers(0, 3))):
        img *= (
            _ring(
                rng.uniform(-200, W + 200), rng.uniform(-200, H + 200), rng.uniform(5, 900), rng.uniform(1, 8)
            )
            / BG
        )
    if rng.random() < 0.3:
        img = np.minimum(img, _half(rng.uniform(0, 360), rng.uniform(-300, 300)))
    v, u = np.mgrid[0:H, 0:W]
    img = img * (1 + rng.uniform(-0.3, 0.3) * (u / W - 0.5) + rng.uniform(-0.3, 0.3) * (v / H - 0.5))
    img = img * rng.uniform(0.5, 1.6) + rng.normal(0, rng.uniform(0, 0.1), img.shape)
    return np.clip(img, 0, 1)


@pytest.mark.parametrize("seed", range(24))
def test_no_detector_fails_inside_on_random_clutter(seed: int) -> None:
    img = _composite(seed)
    for name, detector in DETECTORS.items():
        try:
            result = detector(img)
        except MeasurementError as exc:
            assert str(exc).strip(), f"{name}: an empty message"
            continue
        assert all(np.isfinite(_numbers(result))), f"{name} returned non-finite numbers on clutter {seed}"


def _elliptic_ring(a_um: float, b_um: float, angle_deg: float, centre_px: tuple[float, float]) -> np.ndarray:
    """A thin dark elliptic line (a rim seen obliquely, or a decoy of another size), in um."""
    kx, ky = SCALE
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x, y = (u - centre_px[0]) * kx, (v - centre_px[1]) * ky
    t = np.radians(angle_deg)
    xr, yr = x * np.cos(t) + y * np.sin(t), -x * np.sin(t) + y * np.cos(t)
    rho = np.hypot(xr / a_um, yr / b_um)
    grad = np.hypot(xr / a_um**2, yr / b_um**2) / np.maximum(rho, 1e-9)
    d = (rho - 1) / np.maximum(grad, 1e-9)  # about the distance to the ellipse, um
    img = BG * (1 - 0.6 * np.exp(-0.5 * (d / 0.8) ** 2))
    return np.clip(img + np.random.default_rng(0).normal(0, 0.01, img.shape), 0, 1)


@pytest.mark.parametrize(("a_um", "b_um"), [(10, 5), (10, 9), (10, 3), (9, 4.5), (11, 5)])
def test_a_rim_of_the_holes_size_is_measured(a_um: float, b_um: float) -> None:
    centre = (320.4, 239.7)
    img = _elliptic_ring(a_um, b_um, 30, centre)
    rim = find_hole_rim([img, img], scale_um_per_px=SCALE, rough_center_px=(323, 236))
    assert np.hypot(*(np.array(rim.center_px) - centre)) < 0.3
    assert rim.half_axes_px[0] * min(SCALE) == pytest.approx(a_um, rel=0.03)


@pytest.mark.parametrize(("a_um", "b_um"), [(14, 6), (6, 3), (13, 12), (21.7, 8.6)], ids=str)
def test_a_ring_of_another_size_is_refused_not_taken_for_the_rim(a_um: float, b_um: float) -> None:
    """A tube's tip end inside the disc, or a dust ring, is not a 20 um hole: say so."""
    img = _elliptic_ring(a_um, b_um, 30, (320.0, 240.0))
    with pytest.raises(MeasurementError, match=r"^hole: ") as info:
        find_hole_rim([img, img], scale_um_per_px=SCALE, rough_center_px=(322, 238))
    assert "10 um" in str(info.value)


def test_a_darker_ring_of_another_size_beside_the_hole_gives_way_to_the_hole() -> None:
    """A tube's tip end (a ring 12.5 x 8.5 um, darker and thicker than the rim) 40 um from a 20 um
    hole: the darkest blob of about a hole's size is the tip, whose ring fails the size check;
    the next one is the hole, measured as if alone."""
    kx, ky = SCALE
    hole_centre = (300.4, 239.7)
    hole = _elliptic_ring(10.0, 5.5, 30, hole_centre)
    tip = _elliptic_ring(12.5, 8.5, 0, (hole_centre[0] + 40 / kx, hole_centre[1] + 5 / ky))
    img = np.clip(hole * tip / BG * (1 - 0.3 * (tip < 0.5 * BG)), 0, 1)  # the tip's ring darker
    rim = find_hole_rim([img, img], scale_um_per_px=SCALE)
    assert np.hypot(*(np.array(rim.center_px) - hole_centre)) < 0.3
    assert rim.half_axes_px[0] * min(SCALE) == pytest.approx(10.0, rel=0.03)


def test_only_rings_of_other_sizes_are_each_refused_and_named() -> None:
    kx = SCALE[0]
    one = _elliptic_ring(14.0, 6.0, 30, (250.0, 240.0))
    two = _elliptic_ring(6.0, 3.0, 0, (250.0 + 45 / kx, 240.0))
    with pytest.raises(
        MeasurementError,
        match=r"^hole: none of the 2 dark structures of about its size is its rim: hole: the ring found",
    ):
        find_hole_rim([one * two / BG] * 2, scale_um_per_px=SCALE)


FAILING = """\
name: fail_select
devices:
  bench: {use: sim.bench, with: {seed: 1}}
  cam_L: {use: sim.camera, with: {camera: L}}
steps:
  - id: edge
    use: select
    with:
      camera: cam_L
      detector: sphere_edge
      scale_um_per_px: [0.31, 0.313]
      region: {box_px: [0, 0, 60, 60], inside: {center_px: [30, 30], radius_px: 20}}
"""


def test_a_failed_detection_leaves_what_it_searched_and_why_in_the_record(tmp_path: Path) -> None:
    recipe = tmp_path / "fail.yaml"
    recipe.write_text(FAILING)
    out = run_cli("run", str(recipe), "--no-rrd", "--no-frames", "--logs", str(tmp_path / "logs"), "--json")
    assert out.returncode == 1
    result = out.json()
    assert result["error"]["message"].startswith("step 'edge' (select): no sphere silhouette found: ")
    why = result["error"]["message"].removeprefix("step 'edge' (select): ")
    events = [
        json.loads(line) for line in (Path(result["run_dir"]) / "events.jsonl").read_text().splitlines()
    ]
    values = {
        (e["kind"], e["value"].get("label") if isinstance(e["value"], dict) else None): e
        for e in events
        if e["event"] == "value"
    }
    box = values[("Line2D", "sphere_edge_searched_box")]["value"]
    assert box["points_uv"] == [[0.0, 0.0], [60.0, 0.0], [60.0, 60.0], [0.0, 60.0], [0.0, 0.0]]
    inside = values[("Circle2D", "sphere_edge_searched_inside")]["value"]
    assert (inside["center_uv"], inside["radius_px"]) == ([30.0, 30.0], 20.0)
    texts = [e["value"] for e in events if e["event"] == "value" and e["kind"] == "Text"]
    assert any(f"edge: sphere_edge on cam_L found nothing: {why}" in str(t) for t in texts)
