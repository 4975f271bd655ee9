"""Bringing one's own frames: docs/framesets.md's "Your own frames" is true.

A focus stack per camera is rendered with the simulator and saved as TIFF files, as a user's
microscope would leave them; the docs' own Python snippets (executed as they are written) turn
them into a frame set; a shipped recipe then runs on it through the installed ``microalign``
command, with ``replay --reexecute --recipe`` and with ``run`` on the docs' ``files.*`` devices,
and must measure the hole as the bench has it. Around that: the largest distance served per
camera (``device_reports``) and its warning, ``max_distance_um`` and ``_deg``, the calibration's
precedence (``--set`` > the set's own > a shipped default), and the messages of what is missing.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from support import ROOT

from microalign.devices.files import FilesCamera, FilesPlatform, FrameSet, read_frame_set
from microalign.devices.sim.plugins import SimBench, SimCamera, SimFocusStage
from microalign.engine._core.clock import FakeClock
from microalign.engine._core.context import DeviceContext
from microalign.engine._core.errors import DeviceFault

DOCS = ROOT / "docs" / "framesets.md"
PAPER = ROOT / "recipes" / "calibration" / "paper.yaml"
MICROALIGN = Path(sys.executable).parent / "microalign"
"""The installed command of the environment the tests run in (.venv/bin/microalign)."""
USER_ENV = {"MICROALIGN_PLUGINS": "", "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD": "1"}
"""The built-in plugins only, as on a fresh install."""

pytestmark = pytest.mark.slow  # the module's two focus stacks take about 20 s to render and write
HOLE = [-0.0599, 0.1073, 0.9924]
"""measure_hole's ``vars.hole_direction`` (the paper's hole)."""


@dataclass(frozen=True)
class Out:
    returncode: int
    stdout: str
    stderr: str

    def json(self) -> Any:
        return json.loads(self.stdout.splitlines()[-1])


def microalign(*args: str, cwd: Path, timeout: float = 300) -> Out:
    proc = subprocess.run(
        [str(MICROALIGN), *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=timeout,
        env=os.environ | USER_ENV,
    )
    return Out(proc.returncode, proc.stdout, proc.stderr)


def own_section() -> str:
    text = DOCS.read_text(encoding="utf-8")
    start = text.index("## Your own frames")
    return text[start : text.index("\n## ", start + 1)]


def documented(start: str) -> list[str]:
    """The lines of docs/framesets.md that start (once indented) with ``start``: its messages."""
    lines = (line.strip() for line in DOCS.read_text(encoding="utf-8").splitlines())
    return [line for line in lines if line.startswith(start)]


def fenced(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```$", text, flags=re.S | re.M)


def degrees_between(a: list[float], b: list[float]) -> float:
    u, v = np.asarray(a, float), np.asarray(b, float)
    cos = float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))
    return math.degrees(math.acos(min(1.0, cos)))


def render_stacks(folder: Path) -> dict[str, Any]:
    """A focus stack per camera, one frame a um from -30 to 200 um, as TIFF files in
    ``stack_cam_L/``, ``stack_cam_R/`` (what the docs' snippet reads); the bench's truth."""
    devices: dict[str, object] = {}
    clock = FakeClock()

    def make(cls: Any, name: str, **params: Any) -> Any:
        dev = cls(cls.device_type.params(**params), DeviceContext(name, devices, clock, folder))
        dev.open()
        devices[name] = dev
        return dev

    bench = make(SimBench, "bench", seed=1, hole={"vector": HOLE})
    for c in ("L", "R"):
        camera, stage = make(SimCamera, f"cam_{c}", camera=c), make(SimFocusStage, f"focus_{c}", camera=c)
        stack = folder / f"stack_cam_{c}"
        stack.mkdir()
        for i, z in enumerate(range(-30, 201)):
            stage.move_to(float(z))
            image = camera.grab().image
            assert cv2.imwrite(str(stack / f"{i:03d}.tif"), image, [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    return bench.truth()


@pytest.fixture(scope="module")
def own(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """A folder holding ``my_set``, written from the rendered stacks by the docs' snippets,
    with the cameras' own calibration beside its ``frames/``; and the bench's truth."""
    folder = tmp_path_factory.mktemp("own")
    truth = render_stacks(folder)
    snippets = fenced(own_section(), "python")
    assert len(snippets) == 2, "the section has the writer and its use"
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(folder)
        namespace: dict[str, Any] = {}
        for snippet in snippets:
            exec(compile(snippet, str(DOCS), "exec"), namespace)  # noqa: S102 - the docs' own code
    shutil.copyfile(PAPER, folder / "my_set" / "calibration.yaml")  # the sim's cameras are the paper's
    return folder, truth


@pytest.fixture(scope="module")
def replayed(own: tuple[Path, dict[str, Any]], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    folder, _ = own
    logs = tmp_path_factory.mktemp("logs")
    out = microalign(
        "replay",
        "my_set",
        "--reexecute",
        "--recipe",
        "measure_hole",
        "--logs",
        str(logs),
        "--json",
        cwd=folder,
    )
    assert out.returncode == 0, out.stderr
    return out.json()


@pytest.mark.slow
def test_the_documented_snippet_writes_the_documented_format(own: tuple[Path, dict[str, Any]]) -> None:
    folder, _ = own
    frames = folder / "my_set" / "frames"
    entries, devices = read_frame_set(frames)
    assert len(entries) == 2 * 231
    documented = json.loads(fenced(own_section(), "json")[0])
    first = json.loads((frames / "frames.jsonl").read_text().splitlines()[0])
    assert first == documented  # the docs' line is the first the snippet writes
    assert devices == {"focus_L": {"initial": 0.0}, "focus_R": {"initial": 0.0}}
    tiff = cv2.imread(str(folder / "stack_cam_L" / "000.tif"), cv2.IMREAD_UNCHANGED)
    png = cv2.imread(str(frames / "000000-cam_L.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(tiff, png)  # the images as they were, losslessly


def test_a_shipped_recipe_measures_the_hole_on_ones_own_frames(
    own: tuple[Path, dict[str, Any]], replayed: dict[str, Any]
) -> None:
    folder, truth = own
    report = replayed
    assert report["status"] == "succeeded" and report["error"] is None
    assert report["identical"] is None and report["compared"] == 0  # no old run to compare with
    assert report["calibration"] == str((folder / "my_set" / "calibration.yaml").resolve())
    assert report["calibration_source"] == "the frame set's own; the recipe's `paper` is a shipped default"
    assert set(report["cameras"]) == {"cam_L", "cam_R"}
    for camera, stage in (("cam_L", "focus_L"), ("cam_R", "focus_R")):
        largest = report["cameras"][camera]["largest_distance"][stage]
        assert largest["unit"] == "um"
        assert 0 < largest["distance"] <= 0.5  # a stack every um: at most half a um away
        assert largest["distance"] == pytest.approx(abs(largest["asked"] - largest["recorded"]))
    assert report["warnings"] == []  # within a quarter of the depth of field
    summary = json.loads((Path(report["run_dir"]) / "summary.json").read_text())
    assert summary["device_reports"]["replay_frames"]["cameras"] == report["cameras"]
    hole = summary["outputs"]["hole_vector"]
    assert degrees_between(hole, truth["hole_vector_final"]) < 0.05
    kept = Path(report["run_dir"]) / "frames" / "calibration.yaml"
    assert kept.read_bytes() == PAPER.read_bytes()  # the calibration the new run used


@pytest.mark.slow
def test_the_documented_recipe_runs_with_microalign_run(
    own: tuple[Path, dict[str, Any]], replayed: dict[str, Any], tmp_path: Path
) -> None:
    folder, _ = own
    work = tmp_path / "work"
    work.mkdir()
    (work / "my_set").symlink_to(folder / "my_set")
    out = microalign("recipes", "copy", "measure_hole", ".", cwd=work)
    assert out.returncode == 0, out.stderr
    recipe = work / "measure_hole.yaml"
    (block,) = (b for b in fenced(own_section(), "yaml") if b.startswith("devices:"))
    text, n = re.subn(r"^devices:\n(?:  .*\n)+", block, recipe.read_text(), count=1, flags=re.M)
    text, m = re.subn(r"^calibration: paper.*$", "calibration: ./my_set/calibration.yaml", text, flags=re.M)
    assert (n, m) == (1, 1)
    recipe.write_text(text)
    out = microalign("run", "measure_hole.yaml", "--logs", str(tmp_path / "logs"), "--json", cwd=work)
    assert out.returncode == 0, out.stderr
    result = out.json()
    assert (
        result["outputs"] == json.loads((Path(replayed["run_dir"]) / "summary.json").read_text())["outputs"]
    )
    summary = json.loads((Path(result["run_dir"]) / "summary.json").read_text())
    assert summary["device_reports"]["replay_frames"]["cameras"] == replayed["cameras"]


def test_a_stack_every_two_um_is_too_coarse_for_the_focus_search(
    own: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    """The docs' note on spacing: every other frame of the same stack."""
    folder, _ = own
    frames = tmp_path / "coarse" / "frames"
    frames.mkdir(parents=True)
    lines = (folder / "my_set" / "frames" / "frames.jsonl").read_text().splitlines()
    kept = [line for line in lines if int(next(iter(json.loads(line)["state"].values()))) % 2 == 0]
    for line in kept:
        name = json.loads(line)["file"]
        (frames / name).symlink_to(folder / "my_set" / "frames" / name)
    (frames / "frames.jsonl").write_text("\n".join(kept) + "\n")
    shutil.copyfile(folder / "my_set" / "frames" / "devices.json", frames / "devices.json")
    out = microalign(
        "replay", "coarse", "--reexecute", "--recipe", "measure_hole", "--logs", str(tmp_path), cwd=tmp_path
    )
    assert out.returncode == 1
    assert (
        "error: step 'equator_L' (focus): focus on 'cam_L' over -30.0..30.0 um did not converge: "
        "the peak is uncertain to 0.44 um (1 sigma), more than the tolerance 0.35 um"
    ) in out.stdout
    # the frames were up to 1 um from where asked: more than a quarter of the depth of field
    warned = re.search(
        r"warning: device 'replay_frames': camera 'cam_L' was served a frame ([\d.]+) um from where focus_L was "
        r"held: \d{6}-cam_L\.png \(frames\.jsonl line \d+\), recorded at -?\d+ um for -?[\d.]+ um, more than a "
        r"quarter of the depth of field \(3\.5 um\)",
        out.stderr,
    )
    assert warned and 0.875 < float(warned[1]) <= 1.0, out.stderr


# ---------------------------------------------------------------------- too far from the frames


@pytest.mark.slow
def test_a_search_beyond_the_frames_is_warned_of_and_refused_when_bounded(
    own: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    folder, _ = own
    args = ("replay", "my_set", "--reexecute", "--recipe", "measure_hole", "--logs", str(tmp_path))
    beyond = ("--set", "steps.equator_L.with.center_um=-60")  # searches -90..-30: recorded from -30 on
    out = microalign(*args, *beyond, cwd=folder)
    (warning,) = documented("warning: device 'replay_frames': camera 'cam_L' was served a frame 60 um")
    assert warning in out.stderr.splitlines(), out.stderr
    assert warning.endswith(
        "from where focus_L was held: 000000-cam_L.png (frames.jsonl line 1), recorded at -30 um for -90 um, "
        "more than a quarter of the depth of field (3.5 um); results from such frames are no finer than that "
        "(record the set more densely there, or refuse such frames with max_distance_um)"
    )
    run_dir = Path(re.findall(r"new record: (\S+)", out.stdout)[0])
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    warned = [e for e in events if e["event"] == "warning" and e.get("device") == "replay_frames"]
    assert [w["message"] for w in warned] == [warning.removeprefix("warning: ")]
    shown = microalign("show", str(run_dir), cwd=folder)
    assert warning.removeprefix("warning: ") in shown.stdout  # `show` lists it
    # bounded, the first frame that far is refused instead, naming camera, frame and positions
    bounded = ("--set", "devices.replay_frames.with.max_distance_um=5")
    out = microalign(*args, *beyond, *bounded, "--json", cwd=folder)
    assert out.returncode == 1
    (refusal,) = documented("step 'equator_L' (focus): device 'replay_frames': frame of 'cam_L': no recorded")
    assert (
        out.json()["error"]
        == refusal
        == (
            "step 'equator_L' (focus): device 'replay_frames': frame of 'cam_L': no recorded frame near the "
            "positions held: the nearest (000000-cam_L.png, frames.jsonl line 1) has focus_L at -30.0, 54 away "
            "from -84 (max_distance_um 5); the set was not recorded where this recipe looks"
        )
    )


def one_camera_set(folder: Path, positions: list[Any], key: str = "stage") -> Path:
    folder.mkdir(parents=True)
    lines = []
    for i, position in enumerate(positions):
        cv2.imwrite(str(folder / f"f{i}.png"), np.full((24, 32), 10 * i, np.uint8))
        lines.append(json.dumps({"camera": "cam", "file": f"f{i}.png", "state": {key: position}}))
    (folder / "frames.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def devices_on(folder: Path, **params: Any) -> dict[str, Any]:
    devices: dict[str, Any] = {}
    clock = FakeClock()
    for cls, name, p in (
        (FrameSet, "replay_frames", {"path": str(folder), **params}),
        (FilesPlatform, "plat", {}),
        (FilesCamera, "cam", {}),
    ):
        devices[name] = cls(cls.device_type.params(**p), DeviceContext(name, devices, clock, folder))
    return devices


def test_a_platform_is_bounded_in_degrees_and_not_warned_of_against_the_depth_of_field(
    tmp_path: Path,
) -> None:
    folder = one_camera_set(tmp_path / "set", [[0.0, 0.0], [2.0, 0.0]], key="plat")
    devices = devices_on(folder, max_distance_um=0.1)  # um bounds no platform
    devices["plat"].rotate_to((0.9, 0.0))
    assert devices["cam"].grab().meta["frame_file"] == "f0.png"
    report = devices["replay_frames"].report()
    assert report["cameras"]["cam"]["largest_distance"]["plat"] == {
        "distance": pytest.approx(0.9),
        "unit": "deg",
        "asked": [0.9, 0.0],
        "recorded": [0.0, 0.0],
        "file": "f0.png",
        "line": 1,
    }
    assert report["warnings"] == []  # 0.9 deg is not a depth
    devices = devices_on(folder, max_distance_deg=0.5)
    devices["plat"].rotate_to((0.9, 0.0))
    with pytest.raises(DeviceFault) as caught:
        devices["cam"].grab()
    assert str(caught.value) == (
        "device 'replay_frames': frame of 'cam': no recorded frame near the positions held: the nearest "
        "(f0.png, frames.jsonl line 1) has plat at [0.0, 0.0], 0.9 away from [0.9, 0] (max_distance_deg 0.5); "
        "the set was not recorded where this recipe looks"
    )


def test_the_older_max_distance_and_the_new_names_are_not_given_together(tmp_path: Path) -> None:
    one_camera_set(tmp_path / "captured", [0.0, 1.0])
    (tmp_path / "r.yaml").write_text(
        "name: r\n"
        "devices:\n"
        "  replay_frames: {use: files.frames, with: {path: captured, max_distance: 5, max_distance_um: 5}}\n"
        "  cam: {use: files.camera}\n"
        "  stage: {use: files.focus_stage}\n"
        "steps:\n"
        "  - {id: shot, use: grab, with: {camera: cam}}\n"
    )
    out = microalign("validate", "r.yaml", cwd=tmp_path)
    assert out.returncode == 2
    assert "give max_distance_um (and max_distance_deg), or the older max_distance, not both" in out.stderr


# ---------------------------------------------------------------------- what is missing is said


def test_what_a_folder_lacks_is_said(own: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    folder, _ = own
    out = microalign("replay", "my_set", "--reexecute", cwd=folder)
    (no_recipe,) = documented("error: my_set: a frame set made elsewhere")
    assert (out.returncode, out.stderr) == (1, no_recipe + "\n")
    assert no_recipe == (
        "error: my_set: a frame set made elsewhere has no recipe of its own (no recipe.resolved.yaml, "
        "it is not a run record): give the recipe to run on it with --recipe FILE"
    )
    (tmp_path / "photos").mkdir()
    out = microalign("replay", "photos", "--reexecute", "--recipe", "measure_hole", cwd=tmp_path)
    (not_a_set,) = documented("error: photos:")
    assert (out.returncode, out.stderr) == (1, not_a_set + "\n")
    assert not_a_set == (
        "error: photos: neither a run record (no summary.json or events.jsonl) nor a frame set "
        "(no frames/frames.jsonl, nor frames.jsonl)"
    )
    # a set of cam_L's frames for a recipe of two cameras
    frames = tmp_path / "my_set" / "frames"
    frames.mkdir(parents=True)
    lines = (folder / "my_set" / "frames" / "frames.jsonl").read_text().splitlines()
    mine = [line for line in lines if '"cam_L"' in line][:3]
    for line in mine:
        name = json.loads(line)["file"]
        shutil.copyfile(folder / "my_set" / "frames" / name, frames / name)
    (frames / "frames.jsonl").write_text("\n".join(mine) + "\n")
    out = microalign("replay", "my_set", "--reexecute", "--recipe", "measure_hole", cwd=tmp_path)
    assert out.returncode == 2
    (note,) = documented("/data/my_set/frames/frames.jsonl:1:1: the recipe's devices are replaced")
    assert note.replace("/data/my_set/frames", str(frames.resolve())) + "\n" in out.stderr
    assert note.endswith(
        "the cameras cam_L (its frames' `camera`) and focus_L (the devices in its frames' `state`); "
        "a device a step names must be one of them"
    )
    (named,) = documented(".../recipes/measure_hole.yaml:76:20:")
    assert named.removeprefix("...") in out.stderr
    assert named.endswith("step 'equator_R': no device named 'cam_R' (did you mean 'cam_L'?)")


# ---------------------------------------------------------------------- the calibration used

ONE_SHOT = """\
name: one_shot
calibration: {calibration}
devices:
  bench: {{use: sim.bench}}
  cam_L: {{use: sim.camera, with: {{camera: L}}}}
steps:
  - {{id: shot, use: grab, with: {{camera: cam_L}}}}
"""


@pytest.fixture
def small(own: tuple[Path, dict[str, Any]], tmp_path: Path) -> Path:
    """A folder with a set of two frames of cam_L in ``frames/``, the cameras' own calibration
    (the paper's with another k_x) beside it, and a recipe folder with its own bench.yaml."""
    folder, _ = own
    frames = tmp_path / "set" / "frames"
    frames.mkdir(parents=True)
    lines = (folder / "my_set" / "frames" / "frames.jsonl").read_text().splitlines()[:2]
    for line in lines:
        name = json.loads(line)["file"]
        shutil.copyfile(folder / "my_set" / "frames" / name, frames / name)
    (frames / "frames.jsonl").write_text("\n".join(lines) + "\n")
    paper = PAPER.read_text()
    (tmp_path / "set" / "calibration.yaml").write_text(paper.replace("[0.310, 0.313]", "[0.320, 0.313]"))
    (tmp_path / "bench.yaml").write_text(paper.replace("[0.310, 0.313]", "[0.330, 0.313]"))
    return tmp_path


def calibration_line(out: Out) -> str:
    return next(line for line in out.stdout.splitlines() if line.startswith("  calibration: "))


@pytest.mark.parametrize(
    ("calibration", "sets", "used", "why"),
    [
        (
            "paper",
            (),
            "set/calibration.yaml",
            "the frame set's own; the recipe's `paper` is a shipped default",
        ),
        ("paper", ("--set", "calibration=paper"), "paper", "--set calibration=paper"),
        ("null", (), "set/calibration.yaml", "the frame set's own; the recipe names none"),
        (
            "./bench.yaml",
            (),
            "bench.yaml",
            "the recipe's `./bench.yaml`; the frame set's own calibration.yaml is not used: the recipe names its file",
        ),
    ],
)
def test_the_calibration_is_the_explicit_one_else_the_sets_own_else_the_default(
    small: Path, calibration: str, sets: tuple[str, ...], used: str, why: str
) -> None:
    (small / "one_shot.yaml").write_text(ONE_SHOT.format(calibration=calibration))
    out = microalign(
        "replay",
        "set",
        "--reexecute",
        "--recipe",
        "one_shot.yaml",
        *sets,
        "--logs",
        str(small / "logs"),
        cwd=small,
    )
    assert out.returncode == 0, out.stderr
    path = (PAPER if used == "paper" else small / used).resolve()
    assert calibration_line(out) == f"  calibration: {path} ({why})"
    run_dir = Path(re.findall(r"new record: (\S+)", out.stdout)[0])
    record = json.loads((run_dir / "reexecution.json").read_text())
    assert (record["calibration"], record["calibration_source"]) == (str(path), why)
    assert (run_dir / "frames" / "calibration.yaml").read_bytes() == path.read_bytes()


def test_a_set_without_its_own_calibration_keeps_the_recipes(small: Path) -> None:
    (small / "set" / "calibration.yaml").unlink()
    (small / "one_shot.yaml").write_text(ONE_SHOT.format(calibration="paper"))
    out = microalign(
        "replay", "set", "--reexecute", "--recipe", "one_shot.yaml", "--logs", str(small), cwd=small
    )
    assert out.returncode == 0, out.stderr
    assert calibration_line(out) == (
        f"  calibration: {PAPER.resolve()} (the recipe's `paper`; the frame set has none of its own)"
    )


def test_a_run_records_own_copy_is_its_calibration(small: Path) -> None:
    (small / "one_shot.yaml").write_text(ONE_SHOT.format(calibration="./bench.yaml"))
    out = microalign(
        "run", "one_shot.yaml", "--dry-run", "--no-rrd", "--logs", str(small / "a"), "--json", cwd=small
    )
    assert out.returncode == 0, out.stderr
    run_dir = Path(out.json()["run_dir"]).resolve()
    out = microalign("replay", str(run_dir), "--reexecute", "--logs", str(small / "b"), cwd=small)
    assert out.returncode == 0, out.stderr
    assert (
        calibration_line(out)
        == f"  calibration: {run_dir / 'frames' / 'calibration.yaml'} (the run's own copy)"
    )
    assert "outputs identical" in out.stdout


def test_two_different_calibrations_in_a_set_and_a_broken_one_are_refused(small: Path) -> None:
    (small / "one_shot.yaml").write_text(ONE_SHOT.format(calibration="paper"))
    args = ("replay", "set", "--reexecute", "--recipe", "one_shot.yaml", "--logs", str(small))
    frames = (small / "set" / "frames").resolve()
    shutil.copyfile(PAPER, frames / "calibration.yaml")
    out = microalign(*args, cwd=small)
    assert (out.returncode, out.stderr) == (
        1,
        f"error: {frames}: the frame set has two calibration files that differ, {frames / 'calibration.yaml'} "
        f"and {frames.parent / 'calibration.yaml'}: keep the one the frames were taken with\n",
    )
    (frames / "calibration.yaml").unlink()
    own = small / "set" / "calibration.yaml"
    own.write_text(own.read_text().replace("[0.320, 0.313]", "[-0.320, 0.313]"))
    out = microalign(*args, cwd=small)
    assert out.returncode == 2
    assert re.fullmatch(
        rf"{re.escape(str(own.resolve()))}:\d+:\d+: camera 'L': scale_um_per_px\[0\] \(k_x, along u\) must be "
        r"> 0 um/px, got -0\.32\n",
        out.stderr,
    ), out.stderr
