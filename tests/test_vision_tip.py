"""The tip locator against the simulated bench's ground truth (``tube_tip_px``).

Calibration moves the tip through known displacements and needs its image position consistently:
what is asserted is the scatter over a grid of manipulator moves (a constant bias cancels in the
calibration), with each frame focused on the tip to within +-1.5 um, and how little the bias moves
with defocus. The error is split along / across the true axis's image. Figures print with ``-s``.

The grid is +-40 um in x and y but +20..+80 um in z: at z - 40 um the tip images over the sphere's
silhouette in L (inside the excluded circle), where no tip can be measured."""

from __future__ import annotations

import itertools
import math
import sys
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "sim"))

from simhelpers import QUIET, Rig, build_rig, project_truth

from microalign.engine._core.errors import MeasurementError
from microalign.plugins.vision.tip import TipObservation, locate_tip

GRID_UM = list(itertools.product((-40.0, 0.0, 40.0), (-40.0, 0.0, 40.0), (20.0, 50.0, 80.0)))
DEFOCUS_MOVES_UM = [(0.0, 0.0, 50.0), (-40.0, 40.0, 20.0), (40.0, -40.0, 80.0), (40.0, 40.0, 50.0)]


@cache
def _rig(seed: int, quiet: bool) -> tuple[Rig, np.ndarray]:
    bench: dict[str, Any] = {"seed": seed}
    if quiet:
        bench["sensor"] = QUIET["sensor"]
    rig = build_rig(bench)
    return rig, np.asarray(rig.truth()["manipulator_position_um"], dtype=float)


def rig_at(seed: int, delta_um: tuple[float, float, float], quiet: bool = False) -> Rig:
    """The bench of ``seed`` with the manipulator at its start position plus ``delta_um``."""
    rig, start = _rig(seed, quiet)
    rig.manipulator.move_to(tuple(float(v) for v in start + np.asarray(delta_um)))
    return rig


def observe(
    rig: Rig, camera: str, defocus_um: float, **kw: Any
) -> tuple[TipObservation, np.ndarray, np.ndarray]:
    """A frame focused ``defocus_um`` behind the tip, the tip found in it, and the error
    (along, across) px against the true tip, split along the true axis's image direction."""
    t = rig.truth()
    cam = t["cameras"][camera]
    img = rig.grab_at(camera, cam["focus_tube_tip_um"] + defocus_um)
    (cu, cv), r = cam["sphere_centre_px"], cam["sphere_radius_px"][0]
    w, h = cam["image_size_px"]
    args: dict[str, Any] = {
        "scale_um_per_px": tuple(cam["scale_um_per_px"]),
        "exclude_circle": ((cu, cv), r + 30),
        "direction_hint": ((w - 1) / 2 - cu, (h - 1) / 2 - cv),
    }
    args.update(kw)
    obs = locate_tip(img, **args)
    tip_um, tv = np.asarray(t["tube_tip_um"]), np.asarray(t["tube_vector"])
    u0, v0, _ = project_truth(cam, tip_um)
    u1, v1, _ = project_truth(cam, tip_um + tv)
    d = np.array([u1 - u0, v1 - v0]) / math.hypot(u1 - u0, v1 - v0)
    assert np.allclose(cam["tube_tip_px"], (u0, v0), atol=1e-6)
    e = np.asarray(obs.tip_px) - np.array([u0, v0])
    return obs, np.array([e @ d, e[1] * d[0] - e[0] * d[1]]), d


@pytest.mark.parametrize("seed", [1, 2])
def test_tip_is_consistent_over_a_grid_of_moves(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    for camera in ("L", "R"):
        errs, sig = [], []
        for delta in GRID_UM:
            rig = rig_at(seed, delta)
            obs, err, d = observe(rig, camera, float(rng.uniform(-1.5, 1.5)))
            errs.append(err)
            sig.append((obs.along_sigma_px, obs.across_sigma_px))
            assert abs(obs.direction_px[0] * d[1] - obs.direction_px[1] * d[0]) < 1e-3  # same axis
            assert obs.direction_px[0] * d[0] + obs.direction_px[1] * d[1] > 0  # tip -> body
        e, s = np.array(errs), np.array(sig)
        std, mean, est = e.std(axis=0, ddof=1), e.mean(axis=0), s.mean(axis=0)
        print(
            f"\nseed {seed} {camera}: {len(e)} moves, focus +-1.5 um: error std along {std[0]:.4f} across "
            f"{std[1]:.4f} px, mean along {mean[0]:+.4f} across {mean[1]:+.4f} px, max |err| "
            f"{np.abs(e).max(axis=0).round(4)}; sigma estimates along {est[0]:.4f} across {est[1]:.4f} px"
        )
        assert std[0] < 0.04 and std[1] < 0.02
        assert abs(mean[0]) < 0.03 and abs(mean[1]) < 0.02
        assert np.abs(e).max() < 0.1
        # the reported sigmas follow the actual scatter (27 samples: +-14 % on a std)
        assert 0.6 < est[0] / std[0] < 1.7
        assert 0.4 < est[1] / std[1] < 2.5


@pytest.mark.parametrize("quiet", [True, False], ids=["noise-free", "noisy"])
def test_bias_moves_little_with_defocus(quiet: bool) -> None:
    """The mean error at focus -1.5, 0 and +1.5 um from the tip over a few moves: its slope per um of
    defocus. Noise-free (16 bit) to see the method's own bias; with noise as a figure (and loosely)."""
    rows: dict[str, list[np.ndarray]] = {}
    for camera, delta in itertools.product(("L", "R"), DEFOCUS_MOVES_UM):
        rig = rig_at(7, delta, quiet)
        for dz in (-1.5, 0.0, 1.5):
            rows.setdefault(f"{camera}{dz:+.1f}", []).append(observe(rig, camera, dz)[1])
    for camera in ("L", "R"):
        m = {dz: np.mean(rows[f"{camera}{dz:+.1f}"], axis=0) for dz in (-1.5, 0.0, 1.5)}
        slope = (m[1.5] - m[-1.5]) / 3.0
        print(
            f"\n{'noise-free' if quiet else 'noisy'} {camera}: mean error (along, across) px at focus -1.5 "
            f"{m[-1.5].round(4)}, 0 {m[0.0].round(4)}, +1.5 {m[1.5].round(4)} um; slope along "
            f"{slope[0]:+.4f} across {slope[1]:+.4f} px/um"
        )
        if quiet:
            assert np.abs(slope).max() < 0.003
            assert np.abs(np.array(list(m.values()))).max() < 0.01
            spread = np.std(rows[f"{camera}+0.0"], axis=0)
            assert spread.max() < 0.005  # no noise: the error hardly depends on where the tip images
        else:
            assert abs(slope[0]) < 0.02


def test_observation_fields() -> None:
    rig = rig_at(3, (0.0, 0.0, 50.0))
    obs, err, _ = observe(rig, "L", 0.0)
    assert np.abs(err).max() < 0.1
    assert math.isclose(math.hypot(*obs.direction_px), 1.0, rel_tol=1e-9)
    assert 0.0 < obs.along_sigma_px < 0.05 and 0.0 < obs.across_sigma_px < 0.03
    prof = obs.profile
    assert prof.ndim == 2 and prof.shape[1] == 2 and len(prof) > 100
    assert np.all(np.diff(prof[:, 0]) > 0)
    # the tube's contrast: dark walls (0.3 of the light over 1.2 um each) and lumen (0.92)
    expected = (2 * 1.2 * 0.7 + 2 * (8.5 - 1.2) * 0.08) / 17.0
    assert abs(obs.contrast - expected) < 0.01
    ahead, behind = prof[prof[:, 0] < -8, 1], prof[prof[:, 0] > 12, 1]
    assert abs(float(np.mean(ahead))) < 0.01
    assert abs(float(np.mean(behind)) - obs.contrast) < 0.02
    near = np.abs(prof[:, 0]) < 0.3
    assert abs(float(np.mean(prof[near, 1])) - 0.5 * obs.contrast) < 0.02


def test_roi_on_a_16_bit_frame() -> None:
    rig = rig_at(4, (0.0, 0.0, 50.0), quiet=True)
    cam = rig.truth()["cameras"]["R"]
    assert rig.cams["R"].grab().image.dtype == np.uint16
    u, v = cam["tube_tip_px"]
    _, err, _ = observe(rig, "R", 0.0, roi=(int(u) - 150, int(v) - 120, int(u) + 150, int(v) + 500))
    assert np.abs(err).max() < 0.01
    _, err_full, _ = observe(rig, "R", 0.0)
    assert np.abs(err - err_full).max() < 0.01


def test_errors() -> None:
    with pytest.raises(MeasurementError, match="2-D image"):
        locate_tip(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(MeasurementError, match="no tube"):
        locate_tip(np.full((480, 640), 200, np.uint8))
    rig = rig_at(5, (0.0, 0.0, 50.0))
    _, v = rig.truth()["cameras"]["L"]["tube_tip_px"]
    with pytest.raises(MeasurementError, match="no end of the tube visible"):  # the roi misses the tip
        observe(rig, "L", 0.0, roi=(0, int(v) + 60, 1280, 960))
    with pytest.raises(MeasurementError, match="direction_hint"):  # the hint says the tip is the body
        observe(rig, "L", 0.0, direction_hint=(0.0, -1.0))
    rig = rig_at(5, (0.0, 40.0, -40.0))  # the tip over the sphere's silhouette, inside the excluded circle
    with pytest.raises(MeasurementError, match="tip"):
        observe(rig, "L", 0.0)
