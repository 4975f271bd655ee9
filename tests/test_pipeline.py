"""The shipped measurement recipes on the simulated bench, judged against its ground truth.

The bench's truth reaches the run record (``summary["truth"]``) but never a step, so these
tests compare what the pipeline measured with what the bench knows. The full distribution over
20 scenes is in ``make bench``; here a few seeded scenes check the same properties.
"""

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

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_pipeline import Scene, scenes

RECIPES = ROOT / "recipes"


def angle(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def run(plugins, recipe: str, tmp_path: Path, *sets: str):
    compiled = load_recipe(RECIPES / recipe, plugins.registry, sets)
    result = Runner(
        compiled,
        Observers(plugins.pm),
        dry_run=True,
        logs_dir=tmp_path,
        options=NO_RECORDING,
    ).run()
    assert result.status == "succeeded", result.summary["error"]
    return result.summary


PAPER = Scene(1, (-0.0599, 0.1073, 0.9924), (0.0303, 0.0115, 0.9995))
SCENES = [PAPER, scenes(20)[1], scenes(20)[12]]  # the paper's; one with the tube's tip hidden; a hard sweep


@pytest.mark.parametrize("scene", SCENES, ids=lambda s: f"seed{s.seed}")
def test_the_closed_loop_aligns_the_hole_with_the_tube(plugins, tmp_path, scene) -> None:
    summary = run(plugins, "align_tube_to_hole.yaml", tmp_path, *scene.sets())
    out, truth = summary["outputs"], summary["truth"]
    assert angle(out["hole_vector"], truth["hole_vector_initial"]) <= 0.05
    assert angle(out["tube_vector"], truth["tube_vector"]) <= 0.05
    # the true angle left between hole and tube, after at most three corrections
    assert truth["hole_tube_angle_deg"] <= 0.05
    assert 1 <= out["iterations"] <= 3
    # what the recipe reports agrees with the truth it never saw
    assert out["initial_angle_deg"] == pytest.approx(angle(scene.hole, scene.tube), abs=0.05)
    assert out["final_angle_deg"] <= 0.05
    # the platform is where the last rotate step read it back
    rotated = [
        e
        for e in _events(summary)
        if e.get("event") == "step_finished" and e["step"] in ("turn", "returns") and e["status"] == "ok"
    ]
    assert truth["platform_angles_deg"] == pytest.approx(rotated[-1]["outputs"]["angles_deg"], abs=1e-9)
    # the view each rim was checked against is the true one: the hole's tilt from each line of sight
    for name in ("L", "R"):
        a = np.asarray(truth["cameras"][name]["rotation"], float)[:, 2]
        tilt = math.degrees(math.acos(abs(float(a @ np.asarray(truth["hole_vector_initial"])))))
        assert summary["steps"][f"hole_focus_{name}"]["tilt_deg"] == pytest.approx(tilt, abs=2.0)
        half_axes = summary["steps"][f"rim_{name}"]["half_axes_um"]
        assert half_axes[1] / half_axes[0] == pytest.approx(math.cos(math.radians(tilt)), abs=0.01)


def test_measure_hole_on_an_oblique_hole(plugins, tmp_path) -> None:
    summary = run(plugins, "measure_hole.yaml", tmp_path, "vars.seed=5", "vars.hole_direction=[0.2,-0.1,1]")
    out, truth = summary["outputs"], summary["truth"]
    assert angle(out["hole_vector"], truth["hole_vector_initial"]) <= 0.05
    # the propagated uncertainty is of the order of the error actually made
    assert 0.001 < out["uncertainty_deg"] < 0.1
    assert out["plane_angle_deg"] > 30


def test_measure_tube(plugins, tmp_path) -> None:
    summary = run(plugins, "measure_tube.yaml", tmp_path, "vars.seed=3", "vars.tube_direction=[-0.1,0.15,1]")
    out, truth = summary["outputs"], summary["truth"]
    assert angle(out["tube_vector"], truth["tube_vector"]) <= 0.05
    # the tube vector points from the tip to the body: up, like the truth
    assert out["tube_vector"][2] > 0.9


def test_the_recipe_reports_the_papers_rule_beside_the_exact_solution(plugins, tmp_path) -> None:
    summary = run(plugins, "align_tube_to_hole.yaml", tmp_path, *PAPER.sets())
    plan = summary["steps"]["plan"]
    # the paper's example: 7.55 deg, theta_x 5.50, theta_y 5.16 by the small-angle rule
    assert plan["angle_deg"] == pytest.approx(7.555, abs=0.05)
    assert plan["small_angle_deg"] == pytest.approx([5.507, 5.168], abs=0.05)
    assert plan["stacking"] == "Rx.Ry"
    assert plan["residual_small_deg"] == pytest.approx(0.032, abs=0.005)
    assert plan["residual_exact_deg"] < 1e-6


def test_the_loop_keeps_correcting_while_outside_the_tolerance(plugins, tmp_path) -> None:
    """With a tolerance below what can be measured the loop runs to its limit: every extra
    correction must keep the hole on the tube, not wander off."""
    summary = run(plugins, "align_tube_to_hole.yaml", tmp_path, *PAPER.sets(), "vars.tolerance_deg=0.0001")
    out, truth = summary["outputs"], summary["truth"]
    assert out["iterations"] == 3
    assert summary["outputs"]["final_angle_deg"] > 0.0001
    assert truth["hole_tube_angle_deg"] <= 0.05
    loop = [e for e in _events(summary) if e.get("event") == "repeat_finished"]
    assert loop and loop[-1]["converged"] is False


def _events(summary) -> list[dict]:
    import json

    path = Path(summary["run_dir"]) / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_a_small_sensor_whose_sweep_straddles_the_sharp_stretch(plugins, tmp_path) -> None:
    """640 x 480 px at 0.31 um/px: a 198 x 150 um field, the tube brought 40 um from the hole so
    that some 60 um of it are in view. The sharp stretch is then in view over a few um of focus,
    which the sweep's 25 um steps straddle (one frame has it at the tip, the next past the frame's
    edge); the sweep looks between them, and the tube is measured as well as on a large sensor."""
    small = "devices.bench.with.cameras={L: {image_size_px: [640, 480]}, R: {image_size_px: [640, 480]}}"
    summary = run(
        plugins,
        "align_tube_to_hole.yaml",
        tmp_path,
        *PAPER.sets(),
        small,
        "devices.bench.with.tube.standoff_um=40",
    )
    out, truth = summary["outputs"], summary["truth"]
    assert angle(out["tube_vector"], truth["tube_vector"]) <= 0.05
    assert angle(out["hole_vector"], truth["hole_vector_initial"]) <= 0.05
    assert truth["hole_tube_angle_deg"] <= 0.05
    tube_frames = summary["steps"]["tube_L"]["frames"] + summary["steps"]["tube_R"]["frames"]
    assert tube_frames <= 2 * (5 + 4 + 3)  # the sweep, its extensions, and the looks between
