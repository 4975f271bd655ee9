"""Crash salvage: a real run process killed with SIGKILL, then ``microalign repair``.

What the killed run wrote (every event, the recording up to the last flushed step, every frame
whose line was written) must come back whole: the summary rebuilt from the events, the
recording verified by Rerun's own tool, the run marked ``killed``, nothing deleted.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from support import ROOT, assert_verifies, cli_env, eventually, run_cli

ALIGN = ROOT / "recipes" / "align_tube_to_hole.yaml"


def kill_mid_run(logs: Path, after_steps: int) -> Path:
    """Start a dry run of the alignment, SIGKILL it once ``after_steps`` steps have finished."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "microalign.engine",
            "run",
            str(ALIGN),
            "--dry-run",
            "--logs",
            str(logs),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=cli_env(),
        cwd=ROOT,
    )

    def far_enough() -> Path | None:
        runs = list(logs.glob("*/events.jsonl"))
        if runs and runs[0].read_text().count('"event":"step_finished"') >= after_steps:
            return runs[0].parent
        return None

    try:
        run_dir = eventually(
            far_enough,
            timeout_s=120,
            what=f"the run to finish {after_steps} steps (to be killed then)",
            alive=proc,
        )
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    return run_dir


def events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def killed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return kill_mid_run(tmp_path_factory.mktemp("killed"), after_steps=9)


def test_a_killed_run_leaves_an_incomplete_record(killed: Path, rerun_env) -> None:
    assert not (killed / "summary.json").exists()
    assert events(killed)[-1]["event"] != "run_finished"
    rerun = subprocess.run(
        [str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(killed / "run.rrd")],
        capture_output=True,
        text=True,
        env=rerun_env,
        timeout=120,
    )
    assert rerun.returncode != 0  # no footer: Rerun's own check refuses it


@pytest.fixture(scope="module")
def repaired(killed: Path) -> tuple[Path, dict, list[dict]]:
    before = events(killed)
    # named by a prefix of its run id, looked up under --logs as `show` does
    prefix = killed.name.rsplit("-", 1)[1][:4]
    out = run_cli("repair", prefix, "--logs", str(killed.parent), "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    return killed, out.json(), before


def test_repair_rebuilds_the_summary_from_the_events(repaired) -> None:
    run_dir, report, before = repaired
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "killed"
    finished = {
        e["step"]: e["outputs"] for e in before if e["event"] == "step_finished" and e["status"] == "ok"
    }
    assert summary["steps"] == finished and len(finished) >= 9
    started = [e["step"] for e in before if e["event"] == "step_started"]
    running = [s for s in started if s not in finished]
    assert report["running"] == (running[0] if running else None)
    assert summary["error"]["message"].startswith("the run's process ended without finishing (killed?)")
    assert summary["recipe"] == "align_tube_to_hole" and summary["dry_run"] is True
    assert report["steps_finished"] == len(finished) and report["events"] == len(before)
    assert events(run_dir)[:-1] == before  # every event kept as it was
    assert events(run_dir)[-1] | {"t_s": 0} == {
        "t_s": 0,
        "event": "run_finished",
        "status": "killed",
        "error": summary["error"],
        "repaired": True,
    }


def test_repair_makes_the_recording_verify_and_keeps_the_original(repaired, rerun_env) -> None:
    run_dir, report, _ = repaired
    assert report["recording"] == "repaired"
    assert_verifies(rerun_env, run_dir / "run.rrd")
    assert (run_dir / "run.rrd.killed").stat().st_size > 0


def test_repair_keeps_every_written_frame(repaired) -> None:
    run_dir, report, _ = repaired
    lines = (run_dir / "frames" / "frames.jsonl").read_text().splitlines()
    assert len(lines) == report["frames"] > 0
    for line in lines:
        assert (run_dir / "frames" / json.loads(line)["file"]).is_file()


def test_a_repaired_run_is_listed_killed_and_not_repaired_twice(repaired) -> None:
    run_dir, _, _ = repaired
    listed = run_cli("runs", "--logs", str(run_dir.parent), "--json")
    assert [r["status"] for r in json.loads(listed.stdout)] == ["killed"]
    again = run_cli("repair", str(run_dir))
    assert again.returncode == 1
    assert again.stderr == f"error: {run_dir}: the run ended (killed): nothing to repair\n"


def test_force_on_an_ended_run_repairs_its_files_and_keeps_its_record(repaired, tmp_path, rerun_env) -> None:
    """``repair --force`` on a run that ended (here the repaired one, its recording cut short
    again): the recording made whole, the events and summary left as they were."""
    run_dir = tmp_path / repaired[0].name
    shutil.copytree(repaired[0], run_dir)
    whole = (run_dir / "run.rrd").read_bytes()
    (run_dir / "run.rrd").write_bytes(whole[: len(whole) - 100])  # no footer, a torn last message
    kept = {name: (run_dir / name).read_bytes() for name in ("events.jsonl", "summary.json")}
    out = run_cli("repair", str(run_dir), "--force", timeout=300)
    assert out.returncode == 0, out.stderr
    assert (
        out.stdout.splitlines()[0]
        == f"{run_dir}: the run had ended (killed); its files repaired where they needed it"
    )
    assert {name: (run_dir / name).read_bytes() for name in kept} == kept
    assert_verifies(rerun_env, run_dir / "run.rrd")
    assert json.loads((run_dir / "repair.json").read_text())["summary_kept"] is True


def test_a_torn_last_event_is_set_aside(tmp_path: Path) -> None:
    run_dir = tmp_path / "20261213-120000-toy-abc123"
    run_dir.mkdir()
    whole = [
        {"t_s": 0.0, "event": "run_created", "run_id": "abc123", "recipe": "toy", "dry_run": True},
        {"t_s": 0.1, "event": "step_started", "step": "a", "seq": 0},
        {"t_s": 0.2, "event": "step_finished", "step": "a", "seq": 0, "status": "ok", "outputs": {"x": 1}},
        {"t_s": 0.3, "event": "step_started", "step": "b", "seq": 1},
    ]
    torn = b'{"t_s":0.4,"event":"val'
    (run_dir / "events.jsonl").write_bytes(b"".join(json.dumps(e).encode() + b"\n" for e in whole) + torn)
    (run_dir / "recipe.resolved.yaml").write_text("name: toy\noutputs:\n  x: ${a.x}\n  y: ${b.y}\n  z: 3\n")
    out = run_cli("repair", str(run_dir), "--json")
    assert out.returncode == 0, out.stderr
    assert (run_dir / "events.torn").read_bytes() == torn
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["outputs"] == {"x": 1, "y": None, "z": 3}
    assert summary["error"]["step"] == "b"
    assert out.json()["recording"] == "absent"


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ("none", " is not a run folder: it holds neither events.jsonl nor summary.json"),
        ("summary only", ": not a run folder (no events.jsonl)"),
        ("finished", ": the run ended (succeeded): nothing to repair"),
    ],
)
def test_repair_refuses_what_is_not_a_killed_run(tmp_path: Path, setup: str, message: str) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    if setup == "finished":
        (run_dir / "events.jsonl").write_text('{"t_s": 0, "event": "run_created"}\n')
    if setup != "none":
        (run_dir / "summary.json").write_text('{"status": "succeeded"}\n')
    out = run_cli("repair", str(run_dir))
    assert out.returncode == 1
    assert out.stderr == f"error: {run_dir}{message}\n"
