"""Focus measures (normalisation, roi and mask, the 1/sigma law the search relies on, speed) and
the frame-counting focus search (on a simulated focus curve over many seeded peaks, at the range's
edge, under a frame budget and stage limits, and on frames rendered by the simulated bench)."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from microalign.engine._core.errors import MeasurementError
from microalign.plugins.vision.focus import (
    MODELS,
    FocusMeasure,
    FocusSample,
    focus_measure,
    peak_from_samples,
    search_focus,
)

MEASURES: list[FocusMeasure] = ["tenengrad", "normalized_variance", "laplacian_variance", "brenner"]


def edge_image(sigma_px: float, shape: tuple[int, int] = (120, 160), contrast: float = 0.6) -> np.ndarray:
    """A vertical step edge blurred by a Gaussian of ``sigma_px`` (float in [0, 1])."""
    u = np.arange(shape[1]) - shape[1] / 2 + 0.3
    profile = 0.2 + contrast * 0.5 * (1 + np.vectorize(math.erf)(u / (sigma_px * math.sqrt(2))))
    return np.repeat(profile[None, :], shape[0], axis=0)


def texture(seed: int, shape: tuple[int, int] = (96, 128)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.random(shape), (0, 0), 1.5) * 0.8 + 0.1


# ---------------------------------------------------------------------------------- measures


@pytest.mark.parametrize("measure", MEASURES)
def test_the_value_does_not_depend_on_the_bit_depth(measure: FocusMeasure) -> None:
    img8 = np.round(texture(0) * 255).astype(np.uint8)
    img16 = img8.astype(np.uint16) * 257  # the same intensities at full 16-bit scale
    as_float = img8.astype(np.float64) / 255
    v8, v16, vf = (focus_measure(i, measure) for i in (img8, img16, as_float))
    assert v8 > 0
    assert v16 == pytest.approx(v8, rel=1e-5) and vf == pytest.approx(v8, rel=1e-5)


def test_a_ramp_gives_its_gradient_squared_whatever_the_size() -> None:
    """On ``I = gu u + gv v`` every interior pixel has the same gradient: the means are exact."""
    gu, gv = 0.001, 0.002
    for shape in [(40, 50), (400, 500)]:
        v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
        img = 0.1 + gu * u + gv * v
        interior = np.zeros(shape, dtype=bool)
        interior[2:-2, 2:-2] = True
        assert focus_measure(img, "tenengrad", mask=interior) == pytest.approx(gu**2 + gv**2, rel=1e-5)
        assert focus_measure(img, "brenner", mask=interior) == pytest.approx(4 * (gu**2 + gv**2), rel=1e-5)
        assert focus_measure(img, "laplacian_variance", mask=interior) == pytest.approx(0.0, abs=1e-12)
        sel = img[interior]
        assert focus_measure(img, "normalized_variance", mask=interior) == pytest.approx(
            sel.var() / sel.mean(), rel=1e-4
        )


def test_tenengrad_falls_as_one_over_the_blur() -> None:
    """The search's model: a gradient measure of an edge blurred by sigma goes as 1/sigma."""
    sigmas = np.array([2.0, 3.0, 4.0, 6.0, 8.0, 12.0])
    values = np.array([focus_measure(edge_image(s, (60, 240)), "tenengrad") for s in sigmas])
    product = values * sigmas
    assert np.all(np.diff(values) < 0)
    assert np.ptp(product) / product.mean() < 0.05
    brenner = [focus_measure(edge_image(s, (60, 240)), "brenner") for s in sigmas]
    assert np.all(np.diff(brenner) < 0)


def test_roi_is_clipped_and_an_empty_roi_is_an_error() -> None:
    img = texture(1)
    h, w = img.shape
    assert focus_measure(img, roi=(-10, -10, w + 10, h + 10)) == focus_measure(img)
    assert focus_measure(img, roi=(w - 30, h - 20, w + 50, h + 50)) == focus_measure(img[h - 20 :, w - 30 :])
    with pytest.raises(
        MeasurementError, match=r"roi \(200, 0, 300, 10\) clipped to the 128x96 image is 0x10 px"
    ):
        focus_measure(img, roi=(200, 0, 300, 10))
    with pytest.raises(MeasurementError, match=r"roi \(5, 5, 5, 50\)"):
        focus_measure(img, roi=(5, 5, 5, 50))


def test_the_mask_selects_pixels_inside_the_roi() -> None:
    img = texture(2)
    img[:, 64:] = 0.5  # flat right half
    right = np.zeros(img.shape, dtype=bool)
    right[:, 70:] = True
    assert focus_measure(img, "tenengrad", mask=right) == 0.0
    assert focus_measure(img, "tenengrad", mask=~right) > 0
    # the mask has the full image's shape and is cut with the roi
    assert focus_measure(img, "tenengrad", roi=(60, 0, 128, 96), mask=right) == 0.0
    with pytest.raises(MeasurementError, match="mask selects no pixel inside roi"):
        focus_measure(img, roi=(0, 0, 60, 96), mask=right)
    with pytest.raises(MeasurementError, match="mask shape"):
        focus_measure(img, mask=right[:10])


def test_smoothing_lowers_the_noise_floor() -> None:
    noise = np.random.default_rng(3).normal(0.5, 0.02, (200, 200))
    raw, smooth = focus_measure(noise), focus_measure(noise, smooth_px=1.5)
    assert smooth < 0.1 * raw


@pytest.mark.parametrize(
    ("image", "kwargs", "message"),
    [
        (np.zeros((10, 10, 3), np.uint8), {}, "expected a 2-D grayscale image"),
        (np.zeros((10, 10), np.int32), {}, "unsupported image dtype int32"),
        (np.zeros((10, 10), np.uint8), {"measure": "normalized_variance"}, "black image"),
        (np.zeros((10, 10), np.uint8), {"measure": "sharpness"}, "unknown measure 'sharpness'"),
    ],
    ids=["colour", "int32", "black", "unknown"],
)
def test_bad_images_raise_measurement_error(image: np.ndarray, kwargs: dict, message: str) -> None:
    with pytest.raises(MeasurementError, match=message):
        focus_measure(image, **kwargs)


def test_tenengrad_is_fast_on_a_full_frame() -> None:
    frame = np.round(texture(4, (960, 1280)) * 255).astype(np.uint8)
    focus_measure(frame)
    times = []
    for _ in range(15):
        t0 = time.perf_counter()
        focus_measure(frame)
        times.append(time.perf_counter() - t0)
    median_ms = 1e3 * float(np.median(times))
    print(f"tenengrad on 1280x960 uint8: {median_ms:.2f} ms")
    assert median_ms < 10.0  # ~1.2 ms here; a float64 numpy version takes ~20 ms


# ---------------------------------------------------------------------------------- the search


@dataclass(frozen=True)
class Curve:
    """``T(z) = s0 / sqrt(s0^2 + beta^2 (z - z0)^2) + B``, times ``1 + noise N(0, 1)``; an
    optional second peak ``(height, offset_um)``."""

    id: str
    noise: float = 0.015
    floor: float = 0.1
    second: tuple[float, float] | None = None
    s0: float = 0.5
    beta: float = 0.146
    trials: int = 40

    def measure(self, z0: float, rng: np.random.Generator, calls: list[float]) -> Callable[[float], float]:
        def at(z: float) -> float:
            calls.append(z)
            v = self.s0 / math.sqrt(self.s0**2 + self.beta**2 * (z - z0) ** 2) + self.floor
            if self.second is not None:
                h, dz = self.second
                v += h * self.s0 / math.sqrt(self.s0**2 + self.beta**2 * (z - z0 - dz) ** 2)
            return v * (1 + self.noise * float(rng.normal()))

        return at


CURVES = [
    Curve("noise-1.5%-floor-0.1", trials=100),
    Curve("noise-2%-floor-0.1", noise=0.02),
    Curve("noise-1%-floor-0.5", noise=0.01, floor=0.5),
]


@pytest.mark.parametrize("curve", CURVES, ids=lambda c: c.id)
def test_the_search_finds_the_peak_to_a_tenth_of_a_depth_of_field_in_12_frames(curve: Curve) -> None:
    errors, frames = [], []
    for seed in range(curve.trials):
        rng = np.random.default_rng(seed)
        z0 = 500.0 + rng.uniform(-100, 100)  # the start is up to 100 um off the peak
        calls: list[float] = []
        result = search_focus(curve.measure(z0, rng, calls), 500.0, 120.0, tolerance_um=0.35)
        errors.append(abs(result.best_um - z0))
        frames.append(len(calls))
        assert result.converged, result.message
        assert result.peak_fit in MODELS
        assert [s.position_um for s in result.samples] == calls
    print(
        f"{curve.id}: max error {max(errors):.3f} um, median {np.median(errors):.3f}, frames {min(frames)}-{max(frames)}"
    )
    assert max(errors) <= 0.35
    assert max(frames) <= 12


def test_a_peak_near_the_start_is_found_in_a_small_range_with_8_frames() -> None:
    curve = Curve("near")
    errors = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        z0 = rng.uniform(-10, 10)
        calls: list[float] = []
        result = search_focus(curve.measure(z0, rng, calls), 0.0, 15.0, tolerance_um=0.35, max_frames=8)
        errors.append(abs(result.best_um - z0))
        assert len(calls) <= 8 and result.converged
    print(f"small range: max error {max(errors):.3f} um")
    assert max(errors) <= 0.35


@pytest.mark.parametrize("side", [-1.0, 1.0], ids=["below", "above"])
def test_a_peak_beyond_the_range_is_reported_as_not_converged(side: float) -> None:
    rng = np.random.default_rng(5)
    calls: list[float] = []
    result = search_focus(
        Curve("edge").measure(side * 30.0, rng, calls), 0.0, 15.0, tolerance_um=0.35, max_frames=8
    )
    assert not result.converged
    assert "end of the range" in result.message
    assert result.best_um == pytest.approx(side * 15.0, abs=1.0)
    assert len(calls) <= 8


def test_a_weak_second_peak_does_not_capture_the_search() -> None:
    curve = Curve("second", second=(0.2, 40.0))
    ok = 0
    for seed in range(30):
        rng = np.random.default_rng(seed)
        z0 = rng.uniform(-100, 60)
        result = search_focus(curve.measure(z0, rng, []), 0.0, 120.0, tolerance_um=0.35)
        ok += abs(result.best_um - z0) <= 0.35
    print(f"second peak of 0.2 at +40 um: {ok}/30 within 0.35 um")
    assert ok >= 28


@pytest.mark.parametrize("max_frames", [3, 4, 5, 8, 12, 20])
def test_the_search_keeps_to_its_frame_budget_and_the_limits(max_frames: int) -> None:
    limits = (-30.0, 45.0)
    for seed in range(5):
        rng = np.random.default_rng(seed)
        calls: list[float] = []
        measure = Curve("budget").measure(rng.uniform(-40, 60), rng, calls)
        result = search_focus(
            measure, 10.0, 120.0, tolerance_um=0.35, max_frames=max_frames, limits_um=limits
        )
        assert len(calls) <= max_frames
        assert all(limits[0] <= z <= limits[1] for z in calls)
        assert limits[0] <= result.best_um <= limits[1]


def test_search_arguments_are_checked() -> None:
    with pytest.raises(MeasurementError, match="max_frames >= 3"):
        search_focus(lambda z: 1.0, 0.0, 10.0, tolerance_um=0.1, max_frames=2)
    with pytest.raises(MeasurementError, match="outside the limits"):
        search_focus(lambda z: 1.0, 0.0, 10.0, tolerance_um=0.1, limits_um=(20.0, 30.0))


def test_peak_from_samples_fits_the_edge_model_and_ignores_order() -> None:
    z0, w = 3.7, 3.4
    zs = np.r_[np.linspace(-60, 60, 7), z0 + np.array([-4.0, -2.0, 1.0, 3.0, 5.0])]
    samples = [FocusSample(float(z), 2.0 / math.sqrt(1 + ((z - z0) / w) ** 2) + 0.3) for z in zs]
    best, how = peak_from_samples(samples)
    assert how == "edge-model" and best == pytest.approx(z0, abs=1e-6)
    assert peak_from_samples(samples[::-1]) == pytest.approx((best, how))
    assert peak_from_samples(samples[:2]) == (samples[1].position_um, "best-sample")
    # a peak-shaped curve of another shape: the fit still lands between the best frame's neighbours
    gauss = [FocusSample(float(z), math.exp(-((z - 1.0) ** 2) / 50) + 0.1) for z in np.linspace(-20, 20, 9)]
    best_g, how_g = peak_from_samples(gauss)
    assert how_g in ("edge-model", "parabola") and abs(best_g - 1.0) < 5.0


# ---------------------------------------------------------------------------------- rendered frames


def test_search_on_rendered_frames_of_the_simulated_bench() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent / "sim"))
    from simhelpers import build_rig

    rig = build_rig({"seed": 1})
    focus0 = rig.truth()["cameras"]["L"]["focus_equator_um"]
    roi = (0, 0, 1280, 480)  # the top half: the sphere's silhouette

    def search(measure: FocusMeasure):
        calls: list[float] = []

        def at(z: float) -> float:
            calls.append(z)
            return focus_measure(rig.grab_at("L", z), measure, roi=roi)

        return search_focus(at, focus0 + 80.0, 120.0, tolerance_um=0.35), len(calls)

    report = {}
    for measure in ("tenengrad", "normalized_variance", "laplacian_variance"):
        result, frames = search(measure)
        error = result.best_um - focus0
        report[measure] = (error, frames, result)
        print(
            f"{measure}: error {error:+.3f} um in {frames} frames, {result.peak_fit}, converged {result.converged} {result.message}"
        )
        # never a confident wrong answer
        assert not result.converged or abs(error) <= 0.35
        assert frames <= 12
    error, frames, result = report["tenengrad"]
    assert result.converged and abs(error) <= 0.35 and frames <= 12
    # the Laplacian goes flat on the noisy silhouette, Tenengrad does not
    sweep = [focus0 + dz for dz in (-60.0, -20.0, 0.0, 20.0, 60.0)]
    contrast = {
        m: max(v) / min(v)
        for m in MEASURES
        for v in [[focus_measure(rig.grab_at("L", z), m, roi=roi) for z in sweep]]
    }
    print("peak/min contrast over +-60 um:", {m: round(c, 3) for m, c in contrast.items()})
    assert contrast["tenengrad"] > 4 and contrast["brenner"] > 2
    assert contrast["laplacian_variance"] < 1.1


@pytest.mark.parametrize("noise", [0.01, 0.03])
def test_the_stated_sigma_covers_the_error_as_a_1_sigma_should(noise: float) -> None:
    """Over 100 searches of 8 frames on a noisy curve, about 68 % end within their stated 1-sigma
    of the true peak (the Jacobian's own sigma, from 3-4 degrees of freedom, covered 53-61 %),
    and the median |error| / sigma is about the normal law's 0.674."""
    ratios = []
    for seed in range(100):
        rng = np.random.default_rng(seed)
        z0 = float(rng.uniform(-8, 8))

        def at(z: float, z0: float = z0, rng: np.random.Generator = rng) -> float:
            return (1.0 / math.sqrt(1.0 + ((z - z0) / 3.0) ** 2) + 0.2) * (1 + noise * float(rng.normal()))

        result = search_focus(at, 0.0, 30.0, tolerance_um=0.35, max_frames=8)
        assert result.peak_fit in MODELS and math.isfinite(result.sigma_um)
        ratios.append(abs(result.best_um - z0) / result.sigma_um)
    within, median = float(np.mean(np.array(ratios) < 1.0)), float(np.median(ratios))
    print(f"noise {noise:.0%}: {within:.2f} within 1 sigma, median |error| / sigma {median:.2f}")
    assert 0.6 <= within <= 0.8
    assert 0.5 <= median <= 0.8
