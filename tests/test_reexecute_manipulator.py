"""Re-executing a recipe that moves the manipulator reproduces its outputs exactly.

A manipulator rounds its targets to its step (the simulated bench's 0.04 um), so what it reads
back after a move is not what it was told. ``files.manipulator`` replays what the record says it
did: a target within ``snap_um`` of a position the frames were recorded at is held there.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from support import run_cli

# Moves by amounts off the 0.04 um grid, each followed by a look; the outputs read them back.
RECIPE = """
name: move_and_look
devices:
  bench: {use: sim.bench, with: {seed: 3}}
  cam_L: {use: sim.camera, with: {camera: L}}
  manipulator: {use: sim.manipulator}
steps:
  - {id: start, use: grab, with: {camera: cam_L}}
  - {id: up, use: move, with: {manipulator: manipulator, by: [10.013, -3.007, 25.0111]}}
  - {id: look, use: grab, with: {camera: cam_L}}
  - {id: aside, use: move, with: {manipulator: manipulator, along: [1, 2, -3], distance_um: 7.777}}
  - {id: look_again, use: grab, with: {camera: cam_L}}
outputs:
  up_um: ${up.position_um}
  aside_um: ${aside.position_um}
"""


@pytest.fixture(scope="module")
def moved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("moved")
    (folder / "move_and_look.yaml").write_text(RECIPE)
    out = run_cli("run", str(folder / "move_and_look.yaml"), "--dry-run", "--logs", str(folder), "--json")
    assert out.returncode == 0, out.stderr
    return Path(out.json()["run_dir"])


def reexecute(run_dir: Path, logs: Path, *sets: str) -> dict:
    args = [a for s in sets for a in ("--set", s)]
    out = run_cli("replay", str(run_dir), "--reexecute", *args, "--logs", str(logs), "--json")
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.splitlines()[-1])


def test_an_unchanged_recipe_that_moves_the_manipulator_reproduces_its_outputs(
    moved: Path, tmp_path: Path
) -> None:
    report = reexecute(moved, tmp_path)
    assert report["status"] == "succeeded"
    assert report["differences"] == [] and report["identical"] is True
    assert report["compared"] > 10
    assert report["max_distance"] == 0.0  # every frame served at its recorded state
    # and the recorded manipulator did round: it read back another position than it was told
    initial = json.loads((moved / "frames" / "devices.json").read_text())["devices"]["manipulator"]["initial"]
    told = [a + b for a, b in zip(initial, (10.013, -3.007, 25.0111), strict=True)]
    up = json.loads((moved / "summary.json").read_text())["outputs"]["up_um"]
    assert 0 < math.dist(up, told) <= 0.02 * math.sqrt(3) + 1e-9


def test_held_as_commanded_the_positions_differ_by_the_rounding(moved: Path, tmp_path: Path) -> None:
    """``snap_um: 0`` holds the targets as commanded: the read-backs differ from the recorded
    ones by no more than the simulated manipulator's rounding (half of 0.04 um on each axis)."""
    report = reexecute(moved, tmp_path, "devices.manipulator.with.snap_um=0")
    paths = {d["path"] for d in report["differences"]}
    assert {"outputs.up_um", "outputs.aside_um", "steps.up.position_um"} <= paths
    for d in report["differences"]:
        if d["path"].endswith("_um") and isinstance(d["old"], list):
            assert 0 < math.dist(d["old"], d["new"]) <= 0.02 * math.sqrt(3) + 1e-9, d
