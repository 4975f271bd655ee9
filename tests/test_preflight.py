"""Pre-flight and plans: a real run is first dry-run on the simulated bench with every commanded
move checked against the real devices' limits, data-dependent moves included; a violation
refuses the run before any device opens. ``--plan`` prints the moves a dry run commanded."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from support import ROOT, run_cli

HARDWARE = ROOT / "recipes" / "align_tube_to_hole.hardware.yaml"
ALIGN = ROOT / "recipes" / "align_tube_to_hole.yaml"


@pytest.mark.parametrize(
    ("override", "message"),
    [
        # the platform turn comes from the measured poses: known only once the hole is measured
        (
            "devices.platform.with.limits_deg=[[-2, 2], [-2, 2]]",
            r"step 'turn' \(rotate\): device 'platform': rotate_to\(\[5\.\d+, 5\.\d+\]\): theta_x = 5\.\d+ deg "
            r"is outside the limits \[-2, 2\] deg of the real device; nothing moved",
        ),
        (
            "devices.focus_L.with.limits_um=[-5000, 100]",
            # the equator's focus (about 0) plus the recipe's 140 um
            r"step 'hole_seen_L' \(select\): device 'focus_L': move_to\((1(?:39|40)\.\d+)\): \1 um is outside the limits "
            r"\[-5000, 100\] um of the real device; nothing moved",
        ),
    ],
)
@pytest.mark.slow
def test_a_move_outside_the_real_limits_refuses_the_run_before_any_device_opens(
    tmp_path: Path, override: str, message: str
) -> None:
    out = run_cli("run", str(HARDWARE), "--set", override, "--logs", str(tmp_path), timeout=300)
    assert out.returncode == 1
    assert re.fullmatch(
        r"error: pre-flight on the simulated bench: " + message + r"\. No device was opened "
        r"\(--no-preflight skips this check\)\n",
        out.stderr,
    ), out.stderr
    assert not list(tmp_path.iterdir())  # no run was started: no port was opened


@pytest.mark.slow
def test_a_run_within_the_limits_goes_on_to_the_real_devices(tmp_path: Path) -> None:
    plan = run_cli(
        "run", str(HARDWARE), "--plan", "--no-rrd", "--logs", str(tmp_path / "plan"), "--json", timeout=300
    )
    assert plan.returncode == 0, plan.stderr
    moves = plan.json()["plan"]
    out = run_cli("run", str(HARDWARE), "--logs", str(tmp_path / "real"), "--json", timeout=300)
    assert out.returncode == 1
    assert (
        f"pre-flight: {len(moves)} moves on the simulated bench within the real devices' limits\n"
        in out.stderr
    )
    # then the real run starts, and the first real device has no port here
    assert out.json()["error"]["message"] == "device 'manipulator': open /dev/ttyUSB0: no such serial port"
    skipped = run_cli("run", str(HARDWARE), "--no-preflight", "--logs", str(tmp_path / "skip"), timeout=300)
    assert "pre-flight" not in skipped.stderr


@pytest.mark.slow
def test_plan_lists_every_commanded_move(tmp_path: Path) -> None:
    out = run_cli("run", str(ALIGN), "--plan", "--logs", str(tmp_path), "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    result = out.json()
    plan = result["plan"]
    events = [json.loads(x) for x in (Path(result["run_dir"]) / "events.jsonl").read_text().splitlines()]
    recorded = [
        {k: e[k] for k in ("step", "seq", "device", "command", "target")}
        for e in events
        if e["event"] == "move"
    ]
    assert plan == recorded and len(plan) > 20
    turns = [m for m in plan if m["step"] == "turn"]
    assert turns == [
        {
            "step": "turn",
            "seq": turns[0]["seq"],
            "device": "platform",
            "command": "rotate_to",
            "target": result["steps"]["turn"]["angles_deg"],
        }
    ]
    focus = [m["target"] for m in plan if m["step"] == "equator_L"]
    assert focus[-1] == pytest.approx(result["steps"]["equator_L"]["best_um"])  # left at the best focus
    text = run_cli("run", str(ALIGN), "--plan", "--no-rrd", "--logs", str(tmp_path), timeout=300)
    assert text.stdout.startswith(f"plan: {len(plan)} moves\n  step ")
    assert "  turn " in text.stdout and " rotate_to " in text.stdout


@pytest.mark.slow
def test_validate_deep_checks_the_moves(tmp_path: Path) -> None:
    ok = run_cli("validate", "--deep", str(HARDWARE), timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "pre-flight: " in ok.stdout and " moves within limits)" in ok.stdout
    bad = run_cli(
        "validate",
        "--deep",
        str(HARDWARE),
        "--set",
        "devices.platform.with.limits_deg=[[-2, 2], [-2, 2]]",
        timeout=300,
    )
    assert bad.returncode == 2
    assert "pre-flight: a move breaks a limit: step 'turn' (rotate): device 'platform'" in bad.stderr
