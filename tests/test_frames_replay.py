"""Recorded frames, frame sets and re-execution.

Every frame a step grabs is kept in ``RUN_DIR/frames/`` losslessly with the devices' state; the
folder is a frame set that the ``files.*`` devices serve; ``replay --reexecute`` runs a recipe on
it again and an unchanged recipe reproduces the old outputs exactly.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from support import ROOT, run_cli

from microalign.devices.files import FrameSetError, read_frame_set

ALIGN = ROOT / "recipes" / "align_tube_to_hole.yaml"


def frames_of(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "frames" / "frames.jsonl").read_text().splitlines()]


# ---------------------------------------------------------------------- the record keeps frames

SNAPSHOTS = """\
name: snapshots
vars: {bits: 8}
devices:
  bench: {use: sim.bench, with: {seed: 4, sensor: {bit_depth: "${vars.bits}"}}}
  cam_L: {use: sim.camera, with: {camera: L}}
  cam_R: {use: sim.camera, with: {camera: R}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
steps:
  - {id: a, use: grab, with: {camera: cam_L}}
  - {id: b, use: grab, with: {camera: cam_R}}
  - {id: c, use: focus, with: {camera: cam_L, stage: focus_L, range_um: 20, max_frames: 6}}
  - {id: d, use: grab, with: {camera: cam_L}}
"""


@pytest.mark.parametrize("bits", [8, 12])
def test_every_grabbed_frame_is_kept_losslessly_with_the_device_state(tmp_path: Path, bits: int) -> None:
    recipe = tmp_path / "snapshots.yaml"
    recipe.write_text(SNAPSHOTS)
    out = run_cli(
        "run", str(recipe), "--set", f"vars.bits={bits}", "--logs", str(tmp_path / "logs"), "--json"
    )
    assert out.returncode == 0, out.stderr
    result = out.json()
    run_dir = Path(result["run_dir"])
    frames = frames_of(run_dir)
    steps = result["steps"]
    focus_frames = [f for f in frames if f["step"] == "c"]
    assert [f["step"] for f in frames] == ["a", "b"] + ["c"] * len(focus_frames) + ["d"]
    assert len(focus_frames) == steps["c"]["frames"]
    assert [f["seq"] for f in frames] == list(range(len(frames)))
    for f, step in ((frames[0], "a"), (frames[1], "b"), (frames[-1], "d")):
        image = cv2.imread(str(run_dir / "frames" / f["file"]), cv2.IMREAD_UNCHANGED)
        assert image.dtype == (np.uint8 if bits == 8 else np.uint16)
        assert (image.shape[1], image.shape[0]) == (steps[step]["width_px"], steps[step]["height_px"])
        assert float(image.mean()) == steps[step]["mean"]  # the same pixels, to the last one
    # the focus stage's position when each frame was taken, as the step commanded it
    positions = [f["state"]["focus_L"] for f in focus_frames]
    assert len(set(positions)) == len(positions)
    assert min(positions) <= steps["c"]["best_um"] <= max(positions)
    assert frames[-1]["state"]["focus_L"] == pytest.approx(steps["c"]["best_um"])
    devices = json.loads((run_dir / "frames" / "devices.json").read_text())["devices"]
    assert (
        devices["focus_L"]["kind"] == "focus_stage"
        and devices["focus_L"]["initial"] == frames[0]["state"]["focus_L"]
    )
    assert devices["cam_L"] == {"kind": "camera", "type": "sim.camera", "size_px": [1280, 960]}
    assert "bench" not in devices  # the ground truth is not a device a step can use
    assert "bench" not in frames[0]["state"]


def test_no_frames_keeps_none(tmp_path: Path) -> None:
    recipe = tmp_path / "snapshots.yaml"
    recipe.write_text(SNAPSHOTS)
    out = run_cli("run", str(recipe), "--no-frames", "--logs", str(tmp_path), "--json")
    assert out.returncode == 0, out.stderr
    assert not (Path(out.json()["run_dir"]) / "frames").exists()


# ---------------------------------------------------------------------- re-execution


@pytest.fixture(scope="module")
def aligned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    logs = tmp_path_factory.mktemp("aligned")
    out = run_cli("run", str(ALIGN), "--dry-run", "--logs", str(logs), "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    return Path(out.json()["run_dir"])


@pytest.mark.slow
def test_reexecuting_an_unchanged_recipe_reproduces_its_outputs_exactly(
    aligned: Path, tmp_path: Path
) -> None:
    out = run_cli("replay", str(aligned), "--reexecute", "--logs", str(tmp_path), "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.splitlines()[-1])
    assert report["status"] == "succeeded"
    assert report["identical"] is True and report["differences"] == []
    assert report["compared"] > 150  # every output and every step's every output
    assert report["frames"] == len(frames_of(aligned))
    assert report["max_distance"] == 0.0  # every frame served at its recorded state
    old = json.loads((aligned / "summary.json").read_text())
    new = json.loads((Path(report["run_dir"]) / "summary.json").read_text())
    assert new["outputs"] == old["outputs"] and new["steps"] == old["steps"]
    assert "truth" not in new  # the replayed devices know no truth
    assert json.loads((Path(report["run_dir"]) / "reexecution.json").read_text())["replay_of"] == str(aligned)


@pytest.mark.slow
def test_a_calibrate_run_reexecutes_identically(tmp_path: Path) -> None:
    """The calibration.yaml a ``calibrate`` step writes beside frames/ is the run's result, not
    what the frames were taken with (that copy is in frames/): it neither clashes with the
    frames' own nor counts; the result's path, into each run's folder, compares relative to it."""
    made = run_cli(
        "run", "calibrate", "--dry-run", "--no-rrd", "--logs", str(tmp_path), "--json", timeout=300
    )
    assert made.returncode == 0, made.stderr
    run_dir = Path(made.json()["run_dir"])
    assert (run_dir / "calibration.yaml").read_bytes() != (
        run_dir / "frames" / "calibration.yaml"
    ).read_bytes()
    out = run_cli("replay", str(run_dir), "--reexecute", "--logs", str(tmp_path), "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.splitlines()[-1])
    assert (report["status"], report["identical"], report["differences"]) == ("succeeded", True, [])
    new = json.loads((Path(report["run_dir"]) / "summary.json").read_text())
    assert new["steps"]["cal"]["file"] == str(Path(report["run_dir"]) / "calibration.yaml")


@pytest.mark.slow
def test_a_changed_recipe_is_diffed_and_its_distance_reported(aligned: Path, tmp_path: Path) -> None:
    out = run_cli(
        "replay",
        str(aligned),
        "--reexecute",
        "--set",
        "steps.equator_L.with.max_frames=6",
        "--logs",
        str(tmp_path),
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "largest distance to a recorded state: " in out.stdout
    distance = float(out.stdout.split("largest distance to a recorded state: ")[1].split()[0])
    assert distance > 0.1  # fewer focus frames: the sphere's focus lands between recorded states
    assert "values differ:" in out.stdout and "outputs.final_angle_deg: " in out.stdout


@pytest.mark.slow
def test_a_watched_and_confirmed_run_reexecutes_identically(tmp_path: Path) -> None:
    """The run control does not get in a replay's way: the watch is left out (recorded frames
    do not fault), a confirm is answered yes (nothing moves) and its outputs are not compared."""
    example = ROOT / "docs" / "examples" / "run_control.yaml"
    first = run_cli(
        "run",
        str(example),
        "--dry-run",
        "--no-rrd",
        "--json",
        "--logs",
        str(tmp_path / "a"),
        "--set",
        "devices.focus_L.with.fault=null",
    )
    assert first.returncode == 0, first.stderr
    run_dir = Path(first.json()["run_dir"])
    out = run_cli("replay", str(run_dir), "--reexecute", "--logs", str(tmp_path / "b"), "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.splitlines()[-1])
    assert report["identical"] is True and report["differences"] == []
    new = json.loads((Path(report["run_dir"]) / "summary.json").read_text())
    assert new["steps"]["ready"]["answered_by"] == "replay"
    assert new["outputs"] == first.json()["outputs"]


def test_reexecution_refuses_a_run_without_frames(tmp_path: Path) -> None:
    recipe = tmp_path / "snapshots.yaml"
    recipe.write_text(SNAPSHOTS)
    run_dir = Path(
        run_cli("run", str(recipe), "--no-frames", "--logs", str(tmp_path), "--json").json()["run_dir"]
    )
    out = run_cli("replay", str(run_dir), "--reexecute")
    assert out.returncode == 1
    assert out.stderr == (
        f"error: {run_dir}: the run kept no frames (frames/frames.jsonl is missing: it ran with --no-frames, "
        "or before frames were kept)\n"
    )


# ---------------------------------------------------------------------- frame sets made elsewhere


def disc(z_um: float, focus_um: float, size: tuple[int, int] = (320, 240)) -> np.ndarray:
    """A dark disc on a bright ground, blurred by the distance from focus."""
    w, h = size
    image = np.full((h, w), 200, np.uint8)
    cv2.circle(image, (w // 2, h // 2), 60, 40, -1)
    sigma = 0.2 + abs(z_um - focus_um) * 0.4
    return cv2.GaussianBlur(image, (0, 0), sigma)


def make_set(folder: Path, positions: list[float], focus_um: float) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    lines = []
    for i, z in enumerate(positions):
        name = f"f{i:03d}.png"
        cv2.imwrite(str(folder / name), disc(z, focus_um))
        lines.append(json.dumps({"camera": "microscope", "file": name, "state": {"stage": z}}))
    (folder / "frames.jsonl").write_text("\n".join(lines) + "\n")


FOCUS_ON_SET = """\
name: focus_on_a_set
devices:
  replay_frames: {use: files.frames, with: {path: captured}}
  microscope: {use: files.camera}
  stage: {use: files.focus_stage}
steps:
  - id: sharp
    use: focus
    with: {camera: microscope, stage: stage, center_um: 0, range_um: 40, max_frames: 12}
  - id: shot
    use: grab
    with: {camera: microscope}
outputs:
  best_um: ${sharp.best_um}
"""


def test_a_recipe_runs_on_frames_captured_elsewhere(tmp_path: Path) -> None:
    make_set(tmp_path / "captured", [float(z) for z in range(-40, 41, 2)], focus_um=6.0)
    (tmp_path / "focus.yaml").write_text(FOCUS_ON_SET)
    out = run_cli("run", str(tmp_path / "focus.yaml"), "--logs", str(tmp_path / "logs"), "--json")
    assert out.returncode == 0, out.stderr
    result = out.json()
    assert result["outputs"]["best_um"] == pytest.approx(6.0, abs=1.0)
    kept = frames_of(Path(result["run_dir"]))
    last = kept[-1]
    assert last["meta"]["frame_file"] == "f023.png"  # the recorded frame at 6 um, the stage's position
    assert last["meta"]["replay_distance"] == {
        "stage": pytest.approx(abs(result["steps"]["sharp"]["best_um"] - 6.0))
    }


BAD_SETS = [
    # (frames.jsonl text, the error after "FILE:LINE: ")
    (
        '{"camera": "m", "file": "a.png"}\nnot json\n{"camera": "m", "file": "a.png"}\n',
        r":2: not JSON \(Expecting value at column 1\)",
    ),
    ('["m", "a.png"]\n', r":1: a line is a JSON object, not list"),
    ('{"file": "a.png"}\n', r":1: 'camera' must be a camera's name, not None"),
    (
        '{"camera": "m", "file": "/etc/passwd"}\n',
        r":1: 'file' must be a file name inside the set, not '/etc/passwd'",
    ),
    (
        '{"camera": "m", "file": "../a.png"}\n',
        r":1: 'file' must be a file name inside the set, not '../a.png'",
    ),
    (
        '{"camera": "m", "file": "a.png", "state": {"stage": "high"}}\n',
        r":1: 'state' maps device names to a number or a list of numbers",
    ),
    ('{"camera": "m", "file": "a.png", "state": {"stage": true}}\n', r":1: 'state' maps device names"),
    ('{"camera": "m", "file": "a.png", "state": {"stage": NaN}}\n', r":1: 'state' maps device names"),
    ('{"camera": "m", "file": "a.png", "seq": 1.5}\n', r":1: 'seq' must be a whole number, not 1.5"),
    ('{"camera": "m", "file": "a.png", "meta": []}\n', r":1: 'meta' must be an object, not \[\]"),
    ("\n\n", r"frames.jsonl: no frames"),
]


@pytest.mark.parametrize(("text", "message"), BAD_SETS)
def test_a_bad_frame_set_is_refused_with_its_file_and_line(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "frames.jsonl").write_text(text)
    with pytest.raises(FrameSetError, match=message):
        read_frame_set(tmp_path)


def test_a_torn_last_line_ends_the_set_before_it(tmp_path: Path) -> None:
    (tmp_path / "frames.jsonl").write_text('{"camera": "m", "file": "a.png"}\n{"camera": "m", "fi')
    entries, _ = read_frame_set(tmp_path)
    assert len(entries) == 1


def test_a_missing_image_and_a_missing_set_are_named(tmp_path: Path) -> None:
    make_set(tmp_path / "captured", [0.0, 1.0], focus_um=0.0)
    (tmp_path / "captured" / "f001.png").unlink()
    (tmp_path / "focus.yaml").write_text(FOCUS_ON_SET)
    out = run_cli("run", str(tmp_path / "focus.yaml"), "--logs", str(tmp_path / "logs"), "--json")
    assert out.returncode == 1
    message = out.json()["error"]["message"]
    assert "f001.png (frames.jsonl line 2) is missing" in message
    shutil.rmtree(tmp_path / "captured")
    out = run_cli("run", str(tmp_path / "focus.yaml"), "--logs", str(tmp_path / "logs"), "--json")
    assert out.returncode == 1
    assert out.json()["error"]["message"] == (
        f"device 'replay_frames': open: {tmp_path / 'captured'}: not a frame set (no frames.jsonl)"
    )


@pytest.mark.slow
def test_frames_recorded_under_another_stage_name_are_refused_not_served_in_file_order(
    tmp_path: Path,
) -> None:
    make_set(tmp_path / "captured", [float(z) for z in range(-40, 41, 2)], focus_um=6.0)
    index = tmp_path / "captured" / "frames.jsonl"
    index.write_text(index.read_text().replace('"stage"', '"focus_z"'))
    (tmp_path / "focus.yaml").write_text(FOCUS_ON_SET)
    out = run_cli("run", str(tmp_path / "focus.yaml"), "--logs", str(tmp_path / "logs"), "--json")
    assert out.returncode == 1
    assert out.json()["error"]["message"] == (
        "step 'sharp' (focus): device 'replay_frames': frames of 'microscope': the frames of 'microscope' were recorded at varying "
        "positions of focus_z, which no files.* device of the recipe holds (they hold: stage); name the device "
        "that plays it, e.g. `{use: files.focus_stage, with: {name: focus_z}}`, so the frames are picked by position"
    )
    # named as the message says, the same set is served by position
    (tmp_path / "named.yaml").write_text(
        FOCUS_ON_SET.replace(
            "stage: {use: files.focus_stage}", "stage: {use: files.focus_stage, with: {name: focus_z}}"
        )
    )
    out = run_cli("run", str(tmp_path / "named.yaml"), "--logs", str(tmp_path / "logs"), "--json")
    assert out.returncode == 0, out.stderr
    assert out.json()["outputs"]["best_um"] == pytest.approx(6.0, abs=1.0)


def test_max_distance_refuses_a_frame_recorded_far_from_where_the_recipe_looks(tmp_path: Path) -> None:
    # recorded only from -100 to -60 um: the recipe's search around 0 is 40-100 um from any frame
    make_set(tmp_path / "captured", [float(z) for z in range(-100, -59, 2)], focus_um=-80.0)
    recipe = FOCUS_ON_SET.replace("with: {path: captured}", "with: {path: captured, max_distance: 5}")
    (tmp_path / "focus.yaml").write_text(recipe)
    out = run_cli("run", str(tmp_path / "focus.yaml"), "--logs", str(tmp_path / "logs"), "--json")
    assert out.returncode == 1
    message = out.json()["error"]["message"]
    assert re.fullmatch(
        r"step 'sharp' \(focus\): device 'replay_frames': frame of 'microscope': no recorded frame near the "
        r"positions held: the nearest \(f020\.png, frames\.jsonl line 21\) has stage at -60\.0, ([\d.]+) away "
        r"from (-?[\d.]+) \(max_distance 5\); the set was not recorded where this recipe looks",
        message,
    ), message
    # without the bound the frames are served, each with its distance in its meta
    (tmp_path / "open.yaml").write_text(FOCUS_ON_SET)
    out = run_cli("run", str(tmp_path / "open.yaml"), "--logs", str(tmp_path / "logs"), "--json")
    kept = frames_of(Path(out.json()["run_dir"]))
    assert max(f["meta"]["replay_max_distance"] for f in kept) >= 40
