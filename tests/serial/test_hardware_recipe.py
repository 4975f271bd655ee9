"""The shipped hardware recipe: the simulated recipe's steps on real drivers, run end to end
through the MP-285 and Zaber drivers against their emulators (``run --emulate``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml
from support import ROOT, run_cli

HARDWARE = ROOT / "recipes" / "align_tube_to_hole.hardware.yaml"
SIMULATED = ROOT / "recipes" / "align_tube_to_hole.yaml"


def angle(a: list[float], b: list[float]) -> float:
    dot = sum(x * y for x, y in zip(a, b, strict=True)) / math.hypot(*a) / math.hypot(*b)
    return math.degrees(math.acos(max(-1.0, min(1.0, dot))))


def test_the_hardware_recipe_runs_the_simulated_recipes_steps() -> None:
    hardware, simulated = (yaml.safe_load(p.read_text()) for p in (HARDWARE, SIMULATED))
    assert hardware["steps"] == simulated["steps"]
    assert hardware["outputs"] == simulated["outputs"]
    assert {k: v for k, v in hardware["vars"].items() if k in simulated["vars"]} == simulated["vars"]
    types = {name: d.get("use") for name, d in hardware["devices"].items()}
    assert types == {
        "bench": None,
        "manipulator": "sutter.mp285",
        "platform": "zaber.platform",
        "focus_L": "zaber.focus_stage",
        "focus_R": "zaber.focus_stage",
        "cam_L": "opencv.camera",
        "cam_R": "opencv.camera",
    }


@pytest.mark.slow
def test_the_hardware_recipe_aligns_through_the_real_drivers_on_emulators(tmp_path: Path) -> None:
    out = run_cli("run", str(HARDWARE), "--emulate", "--logs", str(tmp_path), "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    result = out.json()
    run_dir = Path(result["run_dir"])
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    opened = {e["device"]: e for e in events if e["event"] == "device_opened"}
    for name, kind in [
        ("manipulator", "sutter.mp285"),
        ("platform", "zaber.platform"),
        ("focus_L", "zaber.focus_stage"),
        ("focus_R", "zaber.focus_stage"),
    ]:
        assert opened[name]["type"] == kind
        assert opened[name]["port"].startswith("/dev/pts/")
    assert opened["platform"]["port"] == opened["focus_L"]["port"] == opened["focus_R"]["port"]  # one chain
    assert opened["cam_L"]["type"] == "sim.camera"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["emulated"] is True and summary["dry_run"] is True
    truth = summary["truth"]
    outputs = result["outputs"]
    assert truth["hole_tube_angle_deg"] <= 0.05  # the truth the drivers' moves produced
    assert angle(outputs["tube_vector"], truth["tube_vector"]) <= 0.05
    assert outputs["final_angle_deg"] <= 0.05
    # the platform the Zaber driver read back is where the bench is
    turns = [e for e in events if e["event"] == "step_finished" and e["step"] in ("turn", "returns")]
    assert truth["platform_angles_deg"] == pytest.approx(turns[-1]["outputs"]["angles_deg"], abs=1e-9)
