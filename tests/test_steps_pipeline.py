"""The measurement steps in small recipes on the simulated bench: what they compute, and the
error each bad input gets (message, and the run ending failed with the devices stopped)."""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest
from support import ROOT

from microalign.engine._core.observers import Observers
from microalign.engine._recipe.load import load_recipe
from microalign.engine._run.runner import Runner
from microalign.engine.testing import NO_RECORDING

PAPER = ROOT / "recipes" / "calibration" / "paper.yaml"
HOLE = (-0.0599, 0.1073, 0.9924)
TUBE = (0.0303, 0.0115, 0.9995)


def run(tmp_path: Path, plugins, body: str, *sets: str):
    path = tmp_path / "r.yaml"
    path.write_text(f"name: t\ncalibration: {PAPER}\n" + textwrap.dedent(body))
    compiled = load_recipe(path, plugins.registry, sets)
    return Runner(
        compiled,
        Observers(plugins.pm),
        dry_run=True,
        logs_dir=tmp_path / "logs",
        options=NO_RECORDING,
        recipe_dir=tmp_path,
    ).run()


def error(result) -> str:
    return result.summary["error"]["message"]


def events(result) -> list[dict]:
    return [json.loads(line) for line in (result.run_dir / "events.jsonl").read_text().splitlines()]


def angle(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


BENCH = """
devices:
  bench: {use: sim.bench}
  platform: {use: sim.platform}
"""


@pytest.mark.parametrize("stacking", ["Rx.Ry", "Ry.Rx"])
def test_compute_alignment_reproduces_the_papers_example(tmp_path, plugins, stacking) -> None:
    body = f"""
    devices:
      bench: {{use: sim.bench, with: {{platform: {{stacking: "{stacking}"}}}}}}
      platform: {{use: sim.platform}}
    steps:
      - id: plan
        use: compute_alignment
        with: {{hole: {list(HOLE)}, tube: {list(TUBE)}, platform: platform}}
      - id: turn
        use: rotate
        with: {{platform: platform, angles_deg: ["${{plan.theta_x_deg}}", "${{plan.theta_y_deg}}"]}}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "succeeded", result.summary["error"]
    plan = result.summary["steps"]["plan"]
    assert round(plan["angle_deg"], 2) == 7.56 and plan["angle_deg"] == pytest.approx(7.555, abs=0.001)
    assert np.allclose(plan["axis"], [0.7288, 0.6840, -0.0300], atol=5e-5)
    assert plan["small_angle_deg"] == pytest.approx([5.507, 5.168], abs=0.01)
    expected_residual = {"Rx.Ry": 0.032, "Ry.Rx": 0.005}[stacking]
    assert plan["residual_small_deg"] == pytest.approx(expected_residual, abs=0.001)
    assert plan["residual_exact_deg"] < 1e-9 and plan["reachable"]
    # the bench, turned by the exact angles, has its hole on the tube
    assert result.summary["truth"]["hole_tube_angle_deg"] < 1e-6


def test_rotate_refuses_a_move_beyond_the_limits_before_moving(tmp_path, plugins) -> None:
    result = run(
        tmp_path,
        plugins,
        BENCH + "steps:\n  - {id: turn, use: rotate, with: {platform: platform, angles_deg: [12.5, 31.0]}}\n",
    )
    assert result.status == "failed"
    assert "theta_y = 31.0000 deg is outside the limits [-30, 30] deg; nothing was moved" in error(result)
    assert result.summary["truth"]["platform_angles_deg"] == [0.0, 0.0]


def test_compute_alignment_refuses_a_turn_larger_than_its_bound(tmp_path, plugins) -> None:
    result = run(
        tmp_path,
        plugins,
        BENCH
        + "steps:\n  - {id: plan, use: compute_alignment, with: {hole: [0, 0, 1], tube: [0, 0.5, 1], platform: platform}}\n",
    )
    assert result.status == "failed"
    assert "hole and tube are 26.57 deg apart, more than max_angle_deg 20" in error(result)


def test_verify_compares_with_the_tolerance(tmp_path, plugins) -> None:
    body = """
    steps:
      - {id: near, use: verify, with: {hole: [0, 0, 1], tube: [0.0005, 0, 1], tolerance_deg: 0.05}}
      - {id: far, use: verify, with: {hole: [0, 0, 1], tube: [0.01, 0, 1], tolerance_deg: 0.05}}
    """
    result = run(tmp_path, plugins, body)
    steps = result.summary["steps"]
    near, far = steps["near"], steps["far"]
    assert near["within"] and near["angle_deg"] == pytest.approx(math.degrees(math.atan(0.0005)), rel=1e-9)
    assert not far["within"] and far["angle_deg"] == pytest.approx(math.degrees(math.atan(0.01)), rel=1e-9)


def _projection(camera: dict, vector) -> tuple[float, float]:
    r = np.asarray(camera["rotation"])
    kx, ky = camera["scale_um_per_px"]
    v = 300.0 * np.asarray(vector) / np.linalg.norm(vector)
    return float(r[:, 0] @ v / kx), float(r[:, 1] @ v / ky)


def test_measure_recovers_a_direction_from_its_exact_projections(tmp_path, plugins) -> None:
    """Manual points that are the exact images of a direction give it back (Eqs. 1-3)."""
    from microalign.devices.sim.params import PAPER_ROTATIONS, PAPER_SCALES, nearest_rotation

    cams = {
        c: {"rotation": nearest_rotation(PAPER_ROTATIONS[c], c).tolist(), "scale_um_per_px": PAPER_SCALES[c]}
        for c in "LR"
    }
    true = np.array([0.12, -0.2, 0.97])
    dl, dr = (_projection(cams[c], true) for c in "LR")
    body = f"""
    steps:
      - id: m
        use: measure
        with:
          cameras:
            L: {{from_px: [100, 200], to_px: [{100 + dl[0]}, {200 + dl[1]}]}}
            R: {{from_px: [0, 0], to_px: [{dr[0]}, {dr[1]}]}}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "succeeded", result.summary["error"]
    m = result.summary["steps"]["m"]
    assert angle(m["vector"], true) < 1e-6
    # reversed image vectors give the reversed direction (the sign comes from the images)
    body_rev = body.replace(
        f"from_px: [0, 0], to_px: [{dr[0]}, {dr[1]}]", f"from_px: [{dr[0]}, {dr[1]}], to_px: [0, 0]"
    )
    body_rev = body_rev.replace(
        f"from_px: [100, 200], to_px: [{100 + dl[0]}, {200 + dl[1]}]",
        f"from_px: [{100 + dl[0]}, {200 + dl[1]}], to_px: [100, 200]",
    )
    rev = run(tmp_path, plugins, body_rev)
    mr = rev.summary["steps"]["m"]
    assert angle(mr["vector"], -true) < 1e-6


@pytest.mark.parametrize(
    ("second", "message"),
    [
        ("R: {from_px: [0, 0], to_px: [12, 660]}", "the two cameras disagree on the orientation"),
        ("R: {from_px: [3, 4], to_px: [3, 4]}", "camera 'R': the image vector (0, 0) px is 0 px long"),
        (
            "top: {from_px: [0, 0], to_px: [12, 660]}",
            f"the calibration file {PAPER} has no camera 'top' (it has: L, R)",
        ),
    ],
    ids=["cameras-disagree", "zero-image-vector", "unknown-camera"],
)
def test_measure_refuses_bad_image_vectors(tmp_path, plugins, second, message) -> None:
    body = f"""
    steps:
      - id: m
        use: measure
        with:
          cameras:
            L: {{from_px: [0, 0], to_px: [16, -623]}}
            {second}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "failed"
    assert message in error(result)


def test_fit_with_too_few_or_degenerate_points_is_a_clear_error(tmp_path, plugins) -> None:
    body = """
    steps:
      - {id: few, use: fit, with: {points: [[0, 0], [1, 1]], model: circle}}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "failed"
    assert "circle fit: 2 points given, at least 3 needed" in error(result)
    line = run(
        tmp_path,
        plugins,
        "steps:\n  - {id: flat, use: fit, with: {points: [[0, 0], [1, 1], [2, 2], [3, 3]], model: circle}}\n",
    )
    assert line.status == "failed"
    assert "collinear" in error(line)


def test_manual_points_from_the_recipe_and_from_a_file(tmp_path, plugins) -> None:
    (tmp_path / "rim.txt").write_text("# u v\n10 0\n0 10\n-10 0\n0 -10  # last\n")
    body = """
    devices:
      bench: {use: sim.bench}
      cam: {use: sim.camera, with: {camera: L}}
    steps:
      - {id: given, use: select, with: {camera: cam, detector: manual, points: [[10, 0], [0, 10], [-10, 0]]}}
      - {id: filed, use: select, with: {camera: cam, detector: manual, points_file: rim.txt}}
      - {id: circle, use: fit, with: {points: "${filed.points_px}", model: circle}}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "succeeded", result.summary["error"]
    steps = result.summary["steps"]
    assert steps["given"]["count"] == 3 and steps["filed"]["count"] == 4
    assert steps["circle"]["center_px"] == pytest.approx([0, 0], abs=1e-9)
    assert steps["circle"]["radius_um"] == pytest.approx(10.0)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("10 0\n0 ten\n", "rim.txt:2: expected a point as two numbers u v, got ['0', 'ten']"),
        ("10 0 3\n", "rim.txt:1: expected a point as two numbers u v, got ['10', '0', '3']"),
        ("[[1, 2], [3]]", "rim.txt:2: expected a point as two numbers u v, got [3]"),
        ("[[1, 2,]", "rim.txt:1:8: not valid JSON"),
        ("# nothing\n", "holds no points"),
        ("nan 1\n", "rim.txt:1: point (nan, 1.0) is not finite"),
    ],
)
def test_a_bad_points_file_is_named_with_its_line(tmp_path, plugins, content, message) -> None:
    (tmp_path / "rim.txt").write_text(content)
    body = """
    devices:
      bench: {use: sim.bench}
      cam: {use: sim.camera, with: {camera: L}}
    steps:
      - {id: filed, use: select, with: {camera: cam, detector: manual, points_file: rim.txt}}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "failed"
    assert message in error(result)
    assert "Traceback" not in error(result)


def test_predict_focus_from_a_direction_and_from_an_image_position(tmp_path, plugins) -> None:
    from microalign.devices.sim.params import PAPER_ROTATIONS, nearest_rotation

    a = nearest_rotation(PAPER_ROTATIONS["L"], "L")[:, 2]
    body = """
    steps:
      - {id: along, use: predict_focus, with: {calibration: L, reference_um: 10, vector: [0, 0, 2], distance_um: 100}}
      - {id: seen, use: predict_focus, with: {calibration: L, reference_um: 10, point_px: [300, 400], reference_px: [0, 0], distance_um: 250}}
      - {id: near, use: predict_focus, with: {calibration: L, reference_um: 10, point_px: [300, 400], reference_px: [0, 0], distance_um: 250, side: near}}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "succeeded", error(result)
    steps = result.summary["steps"]
    assert steps["along"]["focus_um"] == pytest.approx(10 + 100 * a[2], abs=1e-9)
    rho = math.hypot(300 * 0.310, 400 * 0.313)
    assert steps["seen"]["depth_um"] == pytest.approx(math.sqrt(250**2 - rho**2), abs=1e-9)
    assert steps["near"]["depth_um"] == pytest.approx(-steps["seen"]["depth_um"])
    # how obliquely a rim there is seen: |cos tilt| = depth / distance; its normal's image direction
    assert math.cos(math.radians(steps["along"]["tilt_deg"])) == pytest.approx(abs(a[2]), abs=1e-12)
    assert steps["seen"]["tilt_deg"] == pytest.approx(math.degrees(math.asin(rho / 250)), abs=1e-9)
    assert steps["near"]["tilt_deg"] == pytest.approx(steps["seen"]["tilt_deg"], abs=1e-12)
    assert steps["seen"]["azimuth_deg"] == pytest.approx(math.degrees(math.atan2(400 * 0.313, 300 * 0.310)))


def test_predict_focus_refuses_a_point_off_the_sphere(tmp_path, plugins) -> None:
    body = """
    steps:
      - {id: seen, use: predict_focus, with: {calibration: L, reference_um: 0, point_px: [900, 0], reference_px: [0, 0], distance_um: 250}}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "failed"
    assert "the point's image lies 279.0 um from the reference's, farther than distance_um 250" in error(
        result
    )


def test_a_region_that_selects_nothing_is_refused(tmp_path, plugins) -> None:
    body = """
    devices:
      bench: {use: sim.bench}
      cam: {use: sim.camera, with: {camera: L}}
      stage: {use: sim.focus_stage, with: {camera: L}}
    steps:
      - id: sharp
        use: focus
        with: {camera: cam, stage: stage, region: {inside: {center_px: [-500, -500], radius_px: 10}}}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "failed"
    assert (
        "the region {'inside': {'center_px': (-500.0, -500.0), 'radius_px': 10.0}} selects no pixel"
        in error(result)
    )
    assert result.summary["truth"]["cameras"]["L"]["frames"] == 0


def test_focus_lands_on_the_equator(tmp_path, plugins) -> None:
    body = """
    devices:
      bench: {use: sim.bench, with: {cameras: {L: {focus_initial_um: 60}}}}
      cam: {use: sim.camera, with: {camera: L}}
      stage: {use: sim.focus_stage, with: {camera: L}}
    steps:
      - {id: sharp, use: focus, with: {camera: cam, stage: stage, range_um: 100}}
    """
    result = run(tmp_path, plugins, body)
    assert result.status == "succeeded", error(result)
    out = result.summary["steps"]["sharp"]
    truth = result.summary["truth"]
    assert out["frames"] <= 12 and len(out["curve_um"]) == out["frames"]
    # within a tenth of the depth of field of the truth, and the stage left there
    assert abs(out["best_um"] - truth["cameras"]["L"]["focus_equator_um"]) <= 0.1 * truth["depth_of_field_um"]
    assert truth["cameras"]["L"]["focus_um"] == pytest.approx(out["best_um"])


def test_a_step_error_names_the_step_once(tmp_path, plugins) -> None:
    body = """
    steps:
      - {id: m, use: measure, with: {cameras: {L: {from_px: [0, 0], to_px: [16, -623]}, top: {from_px: [0, 0], to_px: [1, 2]}}}}
    """
    message = error(run(tmp_path, plugins, body))
    assert message.startswith("step 'm' (measure): the calibration file ")
    assert message.count("step 'm'") == 1


@pytest.mark.parametrize(
    ("raised", "moved_back"),
    [(None, True), ("MeasurementError", True), ("RunAborted", False), ("StepTimeout", False)],
)
def test_a_stage_is_put_back_unless_the_run_is_stopping(raised, moved_back) -> None:
    """A focus stack returns its stage to where it was, even when the detector fails; when the
    run is aborted or timed out, nothing moves any more (the engine stops every device)."""
    from microalign.engine._core import errors
    from microalign.plugins.steps.common import put_back

    moves: list[str] = []
    try:
        with put_back(lambda: moves.append("back")):
            if raised:
                raise getattr(errors, raised)("stop")
    except errors.MicroalignError:
        pass
    assert (moves == ["back"]) is moved_back
