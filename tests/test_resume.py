"""``microalign run --resume RUN_DIR``: a run stopped part-way continues into the same record.

Real processes: the alignment is interrupted with a real SIGINT (or fails on a bad value, or is
killed with SIGKILL and repaired), then resumed; the steps that had finished are not run again,
their outputs are reused, the devices are put back where the record last saw them, and the
record stays one record (events, frames and recording appended).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from support import ROOT, assert_verifies, cli_env, ctrl_c_twice, eventually, run_cli

ALIGN = ROOT / "recipes" / "align_tube_to_hole.yaml"


def start(logs: Path, *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "microalign.engine",
            "run",
            str(ALIGN),
            "--dry-run",
            "--logs",
            str(logs),
            *args,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=cli_env(),
        cwd=ROOT,
    )


def stop_after(proc: subprocess.Popen[bytes], logs: Path, steps: int, sig: signal.Signals) -> Path:

    def far_enough() -> Path | None:
        found = list(logs.glob("*/events.jsonl"))
        if found and found[0].read_text().count('"event":"step_finished"') >= steps:
            return found[0].parent
        return None

    run_dir = eventually(far_enough, timeout_s=120, what=f"the run to finish {steps} steps", alive=proc)
    if sig == signal.SIGINT:
        ctrl_c_twice(proc, run_dir)
    else:
        proc.send_signal(sig)
    proc.wait(timeout=60)
    return run_dir


def events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, list[dict]]:
    logs = tmp_path_factory.mktemp("interrupted")
    run_dir = stop_after(start(logs), logs, 9, signal.SIGINT)
    return run_dir, summary(run_dir), events(run_dir)


@pytest.mark.slow
def test_an_interrupted_run_resumes_into_the_same_record(interrupted, rerun_env) -> None:
    run_dir, before, old_events = interrupted
    assert before["status"] == "aborted"
    # the step the interrupt caught, or (caught between steps) the first that had not run
    order = [s["id"] for s in yaml.safe_load(ALIGN.read_text())["steps"] if "id" in s]
    failing = before["error"].get("step") or next(s for s in order if s not in before["steps"])
    # named by a prefix of its run id, looked up under --logs as `show` does
    prefix = run_dir.name.rsplit("-", 1)[1][:4]
    out = run_cli("run", "--resume", prefix, "--logs", str(run_dir.parent), "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.json()["run_dir"] == str(run_dir)
    after = summary(run_dir)
    assert after["status"] == "succeeded" and after["run_id"] == before["run_id"]
    assert after["truth"]["hole_tube_angle_deg"] <= 0.05
    reused = {k: v for k, v in before["steps"].items()}
    assert len(reused) >= 9
    for step, outputs in reused.items():
        assert after["steps"][step] == outputs  # reused as recorded, not run again
    (resumed,) = after["resumed"]
    assert resumed == resumed | {
        "part": 1,
        "after": "aborted",
        "from_step": failing,
        "reused_steps": len(reused),
    }
    assert after["started_wall"] == before["started_wall"]
    # the run control's tallies cover both parts (the first part's pause, if it held, counts)
    assert after["control"]["pauses"] == before["control"]["pauses"]
    assert after["control"]["paused_s"] >= before["control"]["paused_s"]
    assert after["duration_s"] == pytest.approx(before["duration_s"] + resumed["duration_s"], abs=1e-5)
    new_events = events(run_dir)
    assert new_events[: len(old_events)] == old_events  # the record was appended to, not rewritten
    added = new_events[len(old_events) :]
    assert added[0]["event"] == "run_resumed" and added[0]["from_step"] == failing
    ran = [e["step"] for e in added if e["event"] == "step_started"]
    assert ran[0] == failing and not set(ran) & set(reused)
    restored = next(e for e in added if e["event"] == "devices_restored")
    last_reused = [e for e in old_events if e["event"] == "step_finished" and e["status"] == "ok"][-1]
    assert restored["state"] == last_reused["state"]
    frames = [json.loads(line) for line in (run_dir / "frames" / "frames.jsonl").read_text().splitlines()]
    assert [f["seq"] for f in frames] == list(range(len(frames)))
    assert all((run_dir / "frames" / f["file"]).is_file() for f in frames)
    assert_verifies(rerun_env, run_dir / "run.rrd")  # the resumed part merged into the recording
    assert not list(run_dir.glob("run.resume-*.rrd"))
    again = run_cli("run", "--resume", str(run_dir))
    assert again.returncode == 1
    assert (
        again.stderr
        == f"error: {run_dir}: the run succeeded: only a failed, aborted or killed run can be resumed\n"
    )


@pytest.mark.slow
def test_a_failed_run_resumes_with_a_corrected_value(tmp_path: Path) -> None:
    out = run_cli(
        "run",
        str(ALIGN),
        "--dry-run",
        "--set",  # the tube swept where it is not: a failure only the run finds (validate cannot)
        "vars.tube_sweep_um=[300, 310, 320, 330, 340]",
        "--logs",
        str(tmp_path),
        "--json",
        timeout=300,
    )
    assert out.returncode == 1, out.stderr
    run_dir = Path(out.json()["run_dir"])
    before = summary(run_dir)
    assert before["status"] == "failed" and before["error"]["step"] == "tube_L"
    fixed = run_cli(
        "run",
        "--resume",
        str(run_dir),
        "--set",
        "vars.tube_sweep_um=[30, 55, 80, 105, 130]",
        "--json",
        timeout=300,
    )
    assert fixed.returncode == 0, fixed.stderr
    after = summary(run_dir)
    assert after["status"] == "succeeded"
    assert after["resumed"][0]["from_step"] == "tube_L"
    assert after["steps"]["rim_L"] == before["steps"]["rim_L"]  # reused, not measured again
    assert after["truth"]["hole_tube_angle_deg"] <= 0.05


@pytest.mark.slow
def test_a_killed_run_resumes_after_repair(tmp_path: Path) -> None:
    run_dir = stop_after(start(tmp_path), tmp_path, 4, signal.SIGKILL)
    refused = run_cli("run", "--resume", str(run_dir))
    assert refused.returncode == 1
    assert refused.stderr == (
        f"error: {run_dir}: the run has no summary (killed?): run `microalign repair {run_dir}` first\n"
    )
    assert run_cli("repair", str(run_dir), timeout=300).returncode == 0
    out = run_cli("run", "--resume", str(run_dir), "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    after = summary(run_dir)
    assert after["status"] == "succeeded" and after["resumed"][0]["after"] == "killed"
    assert after["truth"]["hole_tube_angle_deg"] <= 0.05


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (
            ["recipes/bench_tour.yaml", "--resume", "X"],
            2,
            "error: run --resume: the run's own recipe and mode are used",
        ),
        (["--resume", "./nowhere"], 1, "error: nowhere: no such run folder"),
        (["--resume", "docs"], 1, "error: docs is not a run folder: it holds neither events.jsonl nor"),
        (["--resume", "nowhere", "--logs", "logs"], 1, "error: no run 'nowhere' under logs: not a path, nor"),
        ([], 2, "error: run: give a recipe file, or --resume RUN_DIR"),
    ],
)
def test_resume_refuses_what_it_cannot_resume(args: list[str], code: int, message: str) -> None:
    out = run_cli("run", *args)
    assert out.returncode == code
    assert out.stderr.startswith(message), out.stderr
