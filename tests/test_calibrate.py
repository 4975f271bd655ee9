"""Self-calibration on the simulated bench: the cameras' true calibration (hidden from the
steps) is the paper's turned by up to 2 deg per axis and with scales up to 2 % off; the
calibrate step must recover it, and an alignment with the file it writes must be accurate."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from support import ROOT

from microalign.engine._core.observers import Observers
from microalign.engine._recipe.load import load_recipe
from microalign.engine._run.runner import Runner
from microalign.engine.testing import NO_RECORDING
from microalign.plugins.calibration import load_calibration

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_pipeline import cal_scenes

RECIPES = ROOT / "recipes"
SCENE = cal_scenes(20)[3]


def angle(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def run(plugins, recipe: str, tmp_path: Path, *sets: str):
    compiled = load_recipe(RECIPES / recipe, plugins.registry, sets)
    return Runner(
        compiled,
        Observers(plugins.pm),
        dry_run=True,
        logs_dir=tmp_path,
        options=NO_RECORDING,
    ).run()


@pytest.fixture(scope="module")
def calibrated(plugins, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cal")
    result = run(plugins, "calibrate.yaml", tmp, f"vars.seed={SCENE.scene.seed}", *SCENE.sets())
    assert result.status == "succeeded", result.summary["error"]
    return result.summary


def test_the_axes_and_scales_are_recovered(calibrated) -> None:
    truth = calibrated["truth"]["cameras"]
    for name, found in calibrated["steps"]["cal"]["cameras"].items():
        got, true = np.asarray(found["rotation"]), np.asarray(truth[name]["rotation"])
        # the scene really is off the paper's calibration the steps started from
        prior = load_calibration(RECIPES / "calibration" / "paper.yaml").cameras[name].rotation
        assert max(angle(prior[:, i], true[:, i]) for i in range(3)) > 0.5
        assert max(angle(got[:, i], true[:, i]) for i in range(3)) <= 0.02
        for k_got, k_true in zip(found["scale_um_per_px"], truth[name]["scale_um_per_px"], strict=True):
            assert abs(k_got / k_true - 1) <= 0.0005
        # sub-pixel tip locations, and uncertainties of the size of the errors
        assert found["rms_px"] < 0.1 and found["points"] == 9
        assert 0 < max(found["axis_sigma_deg"]) < 0.02


def test_the_file_written_loads_cleanly_with_its_uncertainty(calibrated) -> None:
    cal = load_calibration(calibrated["steps"]["cal"]["file"])
    assert cal.warnings == ()
    assert set(cal.cameras) == {"L", "R"} and cal.uncertainty is not None
    assert cal.uncertainty["L"].axis_sigma_deg == pytest.approx(
        calibrated["steps"]["cal"]["cameras"]["L"]["axis_sigma_deg"]
    )
    assert "microalign calibrate: 9 tube-tip positions x 2 passes" in cal.made.how


def test_the_manipulator_is_back_where_it_started(calibrated) -> None:
    truth = calibrated["truth"]
    # the bench's default: the tip 100 um from the hole centre along the tube
    expected = np.asarray(truth["hole_centre_um"]) + 100.0 * np.asarray(truth["tube_vector"])
    assert np.allclose(truth["manipulator_position_um"], expected, atol=0.03)


def test_aligning_with_the_self_calibration_is_accurate(plugins, calibrated, tmp_path) -> None:
    file = calibrated["steps"]["cal"]["file"]
    result = run(
        plugins,
        "align_tube_to_hole.yaml",
        tmp_path,
        *SCENE.scene.sets(),
        *SCENE.sets(),
        f"calibration={file}",
    )
    assert result.status == "succeeded", result.summary["error"]
    out, truth = result.summary["outputs"], result.summary["truth"]
    assert angle(out["hole_vector"], truth["hole_vector_initial"]) <= 0.05
    assert angle(out["tube_vector"], truth["tube_vector"]) <= 0.05
    assert truth["hole_tube_angle_deg"] <= 0.05


def test_with_the_papers_calibration_the_same_scene_is_measured_worse(plugins, tmp_path) -> None:
    """The point of calibrating: without it, the 2 deg camera errors show in the pose."""
    result = run(plugins, "measure_hole.yaml", tmp_path, f"vars.seed={SCENE.scene.seed}", *SCENE.sets())
    assert result.status == "succeeded", result.summary["error"]
    out, truth = result.summary["outputs"], result.summary["truth"]
    assert angle(out["hole_vector"], truth["hole_vector_initial"]) > 0.1


def test_coplanar_moves_are_refused(plugins, tmp_path) -> None:
    flat = "[[0,0,0],[20,0,0],[0,20,0],[20,20,0],[-20,0,0],[0,-20,0]]"
    result = run(plugins, "calibrate.yaml", tmp_path, f"steps.cal.with.moves_um={flat}")
    assert result.status == "failed"
    assert "the moves are coplanar" in result.summary["error"]["message"]


def test_a_sweep_that_misses_the_tube_says_so(plugins, tmp_path) -> None:
    result = run(plugins, "calibrate.yaml", tmp_path, "steps.cal.with.tip_search_um=[-40,-30,-20]")
    assert result.status == "failed"
    message = result.summary["error"]["message"]
    assert "camera 'L': the tip's focus was not found: the sweep" in message
    assert "saw the tube's sharp stretch and its tip in 0 of 3 frames" in message
