"""Pausing, resuming and aborting a run: real processes, real signals, the real socket, a real
terminal (a pseudo-terminal).

The alignment runs as ``microalign run --dry-run`` in its own process, with camera R slowed
to 0.1 s a frame so that a focus search lasts long enough to be caught in the middle. A run
paused and resumed (mid-focus, mid-loop, from ``ctl``, from Ctrl-C, from the terminal) must
give exactly the outputs of the same run left alone.
"""

from __future__ import annotations

import json
import os
import pty
import re
import select
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from support import ROOT, cli_env, eventually, run_cli

from microalign.engine._core.ctl import SOCKET_NAME, request

ALIGN = ROOT / "recipes" / "align_tube_to_hole.yaml"
SLOW = ("--set", "devices.cam_R.with.frame_time_s=0.1")
CYCLES: dict[str, int] = {}
"""Pause/resume/abort cycles exercised, by kind (printed at the end of the module)."""
HOLD_S = 0.3
"""How long (by the run's clock) a paused run is watched for anything recorded."""


def _count(kind: str) -> None:
    CYCLES[kind] = CYCLES.get(kind, 0) + 1


def start(logs: Path, **popen: Any) -> subprocess.Popen[bytes]:
    args = [sys.executable, "-m", "microalign.engine", "run", str(ALIGN), "--dry-run"]
    args += [*SLOW, "--no-rrd", "--no-frames", "--logs", str(logs)]
    popen.setdefault("stdin", subprocess.DEVNULL)
    popen.setdefault("stdout", subprocess.DEVNULL)
    popen.setdefault("stderr", subprocess.DEVNULL)
    return subprocess.Popen(args, env=cli_env(), cwd=ROOT, **popen)


def events(run_dir: Path) -> list[dict[str, Any]]:
    lines = (run_dir / "events.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line.endswith("}")]


def run_dir_of(logs: Path, proc: subprocess.Popen[bytes], timeout: float = 60) -> Path:
    def found() -> Path | None:
        return next((p.parent for p in logs.glob("*/events.jsonl")), None)

    return eventually(found, timeout_s=timeout, what=f"the run's record to appear under {logs}", alive=proc)


def wait_for(run_dir: Path, proc: subprocess.Popen[bytes], test: Any, timeout: float = 120) -> dict[str, Any]:
    """The first event for which ``test(event)`` holds (waiting for it)."""
    return eventually(
        lambda: next((e for e in events(run_dir) if test(e)), None),
        timeout_s=timeout,
        what=f"an awaited event in {run_dir / 'events.jsonl'}",
        alive=proc,
    )


def started(step: str) -> Any:
    return lambda e: e["event"] == "step_started" and e["step"] == step


def is_paused(e: dict[str, Any]) -> bool:
    return e["event"] == "paused"


def summary(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "summary.json").read_text())


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The same run, left alone."""
    logs = tmp_path_factory.mktemp("reference")
    proc = start(logs)
    assert proc.wait(timeout=300) == 0
    return summary(run_dir_of(logs, proc))


def assert_same_outputs(run: dict[str, Any], ref: dict[str, Any]) -> None:
    assert run["status"] == "succeeded", run["error"]
    assert run["outputs"] == ref["outputs"]
    assert run["steps"] == ref["steps"]  # every step's every output, exactly
    assert run["truth"] == ref["truth"]  # the bench ends in the same state


@pytest.mark.slow
def test_pause_mid_focus_holds_and_resumes_to_the_same_outputs(tmp_path, reference) -> None:
    proc = start(tmp_path)
    run_dir = run_dir_of(tmp_path, proc)
    wait_for(run_dir, proc, lambda e: e["event"] == "value" and e["step"] == "equator_R")
    reply = request(run_dir, "pause")
    assert reply["ok"] and reply["state"] in ("pausing", "paused")
    paused = wait_for(run_dir, proc, is_paused)
    assert paused["at"] == "in step 'equator_R'" and paused["by"] == "ctl"
    mode = stat.S_IMODE((run_dir / SOCKET_NAME).stat().st_mode)
    assert mode == 0o600
    # paused: nothing is commanded; the devices hold where the pause found them, however long
    # the pause lasts by the run's own clock (asked of the run, not waited out here)
    n = len(events(run_dir))
    held_from = request(run_dir, "status")["paused_for_s"]
    eventually(
        lambda: request(run_dir, "status")["paused_for_s"] >= held_from + HOLD_S,
        what=f"the pause to hold {HOLD_S} s more (ctl status's paused_for_s from {held_from})",
        alive=proc,
    )
    assert len(events(run_dir)) == n
    out = run_cli("ctl", str(run_dir), "status", "--json")
    status = json.loads(out.stdout)
    assert status["state"] == "paused" and status["paused_at"] == "in step 'equator_R'"
    assert status["step"] == "equator_R" and status["paused_for_s"] >= held_from + HOLD_S
    assert status["pid"] == proc.pid
    listed = run_cli("runs", "--logs", str(tmp_path), "--json")
    assert [r["status"] for r in json.loads(listed.stdout)] == ["paused"]
    out = run_cli("ctl", str(run_dir), "resume")
    assert out.returncode == 0, out.stderr
    assert "resumed" in out.stdout
    assert proc.wait(timeout=300) == 0
    _count("pause mid-focus (ctl) + resume (ctl)")
    got = summary(run_dir)
    assert_same_outputs(got, reference)
    # the pause recorded lasted at least as long as the run said it had while it held
    assert got["control"]["pauses"] == 1 and got["control"]["paused_s"] >= status["paused_for_s"]
    resumed = next(e for e in events(run_dir) if e["event"] == "resumed")
    assert resumed["by"] == "ctl" and resumed["paused_s"] >= status["paused_for_s"]
    assert not (run_dir / SOCKET_NAME).exists()  # the socket goes with the run
    after = run_cli("ctl", str(run_dir), "status")
    assert after.returncode == 1
    assert f"{run_dir}: the run has finished (status succeeded)" in after.stderr


@pytest.mark.slow
def test_ctrl_c_pauses_mid_loop_and_ctl_resumes_to_the_same_outputs(tmp_path, reference) -> None:
    proc = start(tmp_path)
    run_dir = run_dir_of(tmp_path, proc)
    wait_for(run_dir, proc, started("rerim_points_R"))  # inside closed_loop, iteration 1
    proc.send_signal(signal.SIGINT)
    paused = wait_for(run_dir, proc, is_paused)
    assert paused["by"] == "Ctrl-C"
    assert paused["at"] in ("in step 'rerim_points_R'", "before step 'rerim_R'")
    assert set(paused["state"]) == {"focus_L", "focus_R", "platform"}
    out = run_cli("ctl", str(run_dir), "resume")
    assert out.returncode == 0, out.stderr
    assert proc.wait(timeout=300) == 0
    _count("pause mid-loop (Ctrl-C) + resume (ctl)")
    assert_same_outputs(summary(run_dir), reference)


def test_pause_between_steps_then_second_ctrl_c_aborts_with_every_device_closed(tmp_path) -> None:
    proc = start(tmp_path)
    run_dir = run_dir_of(tmp_path, proc)
    wait_for(run_dir, proc, started("sphere_L"))
    out = run_cli("ctl", str(run_dir), "pause")
    assert out.returncode == 0, out.stderr
    # where it holds depends on how fast this machine starts the ctl process: any safe point will do
    assert re.fullmatch(r"\w+: paused (before|in) step '\w+(\[\d+\])?'", out.stdout.strip()), out.stdout
    proc.send_signal(signal.SIGINT)  # the second request to stop: abort
    assert proc.wait(timeout=60) == 130
    _count("pause (ctl) + abort (second Ctrl-C)")
    got = summary(run_dir)
    assert got["status"] == "aborted"
    assert "second Ctrl-C" in got["error"]["message"]
    evs = events(run_dir)
    opened = {e["device"] for e in evs if e["event"] == "device_opened"}
    closed = {e["device"] for e in evs if e["event"] == "device_closed"}
    assert opened == closed == {"bench", "cam_L", "cam_R", "focus_L", "focus_R", "platform"}
    assert evs[-1]["event"] == "run_finished" and evs[-1]["status"] == "aborted"


def test_ctl_abort_stops_a_running_step(tmp_path) -> None:
    proc = start(tmp_path)
    run_dir = run_dir_of(tmp_path, proc)
    wait_for(run_dir, proc, lambda e: e["event"] == "value" and e["step"] == "equator_R")
    out = run_cli("ctl", str(run_dir), "abort")
    assert out.returncode == 0, out.stderr
    assert proc.wait(timeout=60) == 130
    _count("abort (ctl) while running")
    got = summary(run_dir)
    assert got["status"] == "aborted" and "(ctl)" in got["error"]["message"]
    assert not (run_dir / SOCKET_NAME).exists()


class Terminal:
    """The run's stdin, stdout and stderr on a pseudo-terminal that the test types into."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        self.seen = ""

    def popen(self) -> dict[str, Any]:
        return {"stdin": self.slave, "stdout": self.slave, "stderr": self.slave}

    def expect(self, text: str, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while text not in self.seen:
            assert time.monotonic() < deadline, f"{text!r} never appeared in {self.seen[-2000:]!r}"
            ready, _, _ = select.select([self.master], [], [], 0.1)
            if ready:
                try:
                    self.seen += os.read(self.master, 65536).decode(errors="replace")
                except OSError:  # the run closed the terminal
                    break
        assert text in self.seen

    def type(self, text: str) -> None:
        os.write(self.master, text.encode())

    def drain(self, proc: subprocess.Popen[bytes], timeout: float = 300) -> int:
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            ready, _, _ = select.select([self.master], [], [], 0.1)
            if ready:
                try:
                    self.seen += os.read(self.master, 65536).decode(errors="replace")
                except OSError:
                    break
        return proc.wait(timeout=10)

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


@pytest.mark.parametrize("answer", ["r", "a"])
@pytest.mark.slow
def test_ctrl_c_at_a_terminal_asks_resume_or_abort(tmp_path, reference, answer) -> None:
    term = Terminal()
    try:
        proc = start(tmp_path, **term.popen())
        run_dir = run_dir_of(tmp_path, proc)
        wait_for(run_dir, proc, started("equator_R"))
        proc.send_signal(signal.SIGINT)
        term.expect("pausing at the next safe point (Ctrl-C again aborts)")
        term.expect("[r]esume or [a]bort? ")
        term.type("what\n")
        term.expect("type r (resume) or a (abort): ")
        term.type(answer + "\n")
        code = term.drain(proc)
    finally:
        term.close()
    assert "Traceback" not in term.seen
    got = summary(run_dir)
    if answer == "r":
        assert code == 0
        _count("pause (Ctrl-C) + resume (terminal)")
        assert_same_outputs(got, reference)
        assert next(e for e in events(run_dir) if e["event"] == "resumed")["by"] == "terminal"
    else:
        assert code == 130
        _count("pause (Ctrl-C) + abort (terminal)")
        assert got["status"] == "aborted" and "terminal" in got["error"]["message"]


def test_ctl_reports_runs_it_cannot_reach(tmp_path) -> None:
    missing = run_cli("ctl", str(tmp_path / "nowhere"), "status")
    assert missing.returncode == 1 and "Traceback" not in missing.stderr
    (tmp_path / "torn").mkdir()
    (tmp_path / "torn" / "events.jsonl").write_text("")
    out = run_cli("ctl", str(tmp_path / "torn"), "pause")
    assert out.returncode == 1
    assert "no control socket: the run is not running" in out.stderr


def teardown_module() -> None:
    print("\ncontrol cycles exercised:", json.dumps(CYCLES), file=sys.stderr)
