"""Whole runs through the real drivers against emulators in another process.

``microalign emulate`` serves the protocol on a pseudo-terminal in its own process;
``microalign run`` opens that port as it would open a controller's. Each injected fault must end
the run ``failed`` (an operator's Ctrl-C: ``aborted``) with the DeviceError naming the device,
the command and what came back, every device stopped and closed, and the record whole.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import ROOT, cli_env, ctrl_c_twice, eventually, run_cli

from microalign.devices.serial.mp285 import MP285, MP285Params
from microalign.engine._core.clock import RealClock
from microalign.engine._core.context import DeviceContext

MOVE = ROOT / "tests" / "fixtures" / "hardware" / "move.yaml"


class Emulator:
    """``microalign emulate NAMES...`` in a child process; ``ports`` from its JSON line."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "microalign.engine", "emulate", *args, "--json"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=cli_env(),
            cwd=ROOT,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise AssertionError(f"the emulator did not start: {self.proc.communicate()[1]}")
        self.ports: dict[str, str] = json.loads(line)

    def close(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=10)
        return err


@pytest.fixture
def emulate() -> Iterator[type[Emulator]]:
    started: list[Emulator] = []

    class Started(Emulator):
        def __init__(self, *args: str) -> None:
            super().__init__(*args)
            started.append(self)

    try:
        yield Started
    finally:
        for emu in started:
            emu.close()


def read_events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def assert_record_whole(run_dir: Path, status: str, devices: set[str]) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == status
    events = read_events(run_dir)
    assert events[0]["event"] == "run_created"
    assert events[-1]["event"] == "run_finished" and events[-1]["status"] == status
    closed = {e["device"] for e in events if e["event"] == "device_closed"}
    assert closed == devices
    assert (run_dir / "recipe.resolved.yaml").is_file()
    return summary


def position(port: str) -> tuple[float, float, float]:
    dev = MP285(MP285Params(port=port), DeviceContext("probe", {}, RealClock(), Path(".")))
    dev.open()
    try:
        return dev.position_um()
    finally:
        dev.close()


def test_a_move_through_the_real_driver_moves_the_emulated_bench(emulate, tmp_path: Path) -> None:
    emu = emulate("mp285", "--time-scale", "0")
    port = emu.ports["mp285"]
    x0, y0, z0 = position(port)
    out = run_cli(
        "run",
        str(MOVE),
        "--set",
        f"vars.port={port}",
        "--set",
        "vars.dx_um=-42.5",
        "--logs",
        str(tmp_path),
        "--json",
    )
    assert out.returncode == 0, out.stderr
    result = out.json()
    assert result["steps"]["there"]["moved_um"] == pytest.approx(42.5, abs=0.03)
    assert position(port) == pytest.approx((x0 - 42.5, y0, z0), abs=0.021)
    assert_record_whole(Path(result["run_dir"]), "succeeded", {"manipulator"})


RUN_FAULTS = [
    # (fault, the error's text after "device 'manipulator': ")
    ("silent@m", r"m \(move to .* um\): the move did not finish within 0.6 s"),
    ("stall@m", r"m \(move to .* um\): the move did not finish within 0.6 s"),
    ("error@m", r"m \(move to .* um\): the controller replied error '4' \(bad command\) \(got b'4\\r'\)"),
    ("interrupt@m", r"m \(move to .* um\): the controller replied error '=' \(move interrupted\)"),
    ("hangup@m", r"m \(move to .* um\): the port closed .*is the device still connected\?"),
    ("garbled@c*2", r"c \(get position\): garbled position reply: the reply does not end in CR"),
    (
        "short@c*2",
        r"c \(get position\): no complete reply within 0.5 s: got 6 of 13 bytes "
        r"\(controller slow or disconnected\?\) \(got b'",
    ),
    ("silent@a", r"a \(absolute mode\): no reply within 0.5 s"),
    ("late@s", r"s \(status\): garbled status block: the reply does not end in CR"),
]


@pytest.mark.parametrize(("fault", "message"), RUN_FAULTS, ids=[f[0] for f in RUN_FAULTS])
def test_a_fault_fails_the_run_with_devices_stopped_and_the_record_whole(
    emulate, tmp_path: Path, fault: str, message: str
) -> None:
    emu = emulate("mp285", "--time-scale", "1", "--fault", f"mp285:{fault}")
    out = run_cli(
        "run", str(MOVE), "--set", f"vars.port={emu.ports['mp285']}", "--logs", str(tmp_path), "--json"
    )
    assert out.returncode == 1, out.stderr
    result = out.json()
    assert result["status"] == "failed"
    assert re.search(r"device 'manipulator': " + message, result["error"]["message"]), result["error"]
    assert "Traceback" not in out.stderr
    assert_record_whole(Path(result["run_dir"]), "failed", {"manipulator"})


def test_a_port_in_use_fails_the_run_before_any_step(emulate, tmp_path: Path) -> None:
    emu = emulate("mp285")
    port = emu.ports["mp285"]
    holder = MP285(MP285Params(port=port), DeviceContext("holder", {}, RealClock(), Path(".")))
    holder.open()
    try:
        out = run_cli("run", str(MOVE), "--set", f"vars.port={port}", "--logs", str(tmp_path), "--json")
    finally:
        holder.close()
    assert out.returncode == 1
    result = out.json()
    assert result["error"]["message"] == (
        f"device 'manipulator': open {port}: the port is in use by another program (or another device of this run)"
    )
    assert_record_whole(Path(result["run_dir"]), "failed", {"manipulator"})


def test_ctrl_c_during_a_move_interrupts_the_controller(emulate, tmp_path: Path) -> None:
    emu = emulate("mp285", "--time-scale", "1")
    port = emu.ports["mp285"]
    x0 = position(port)[0]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "microalign.engine",
            "run",
            str(MOVE),
            "--set",
            f"vars.port={port}",
            "--set",
            "vars.dx_um=3000",
            "--logs",
            str(tmp_path),
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=cli_env(),
        cwd=ROOT,
    )

    def moving() -> Path | None:
        runs = list(tmp_path.glob("*/events.jsonl"))
        return runs[0].parent if runs and '"step_started"' in runs[0].read_text() else None

    run_dir = eventually(moving, timeout_s=30, what="the run to start its move", alive=proc)
    # No condition to wait for here: the assertion below needs the manipulator to have travelled
    # (at 1000 um/s, in real time), and its position cannot be asked while the run holds the port.
    time.sleep(0.8)
    ctrl_c_twice(proc, run_dir)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 130, stderr
    result = json.loads(stdout)
    assert result["status"] == "aborted"
    assert_record_whole(Path(result["run_dir"]), "aborted", {"manipulator"})
    x = position(port)[0]
    assert x0 + 300 < x < x0 + 2700  # stopped where the interrupt byte caught it: 3 s of travel asked


def test_emulate_prints_each_port_and_serves_until_terminated() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "microalign.engine", "emulate", "mp285"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=cli_env(),
        cwd=ROOT,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    name, _, port = line.strip().partition(": ")
    assert name == "mp285" and Path(port).exists()
    assert position(port)  # a driver opens it like a controller's port
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert "serving until Ctrl-C" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["nonesuch"], "error: no emulator 'nonesuch'; known: mp285, zaber"),
        (
            ["mp285", "--fault", "silent@m"],
            "error: --fault 'silent@m': write NAME:FAULT with NAME one of ['mp285']",
        ),
        (["mp285", "--fault", "mp285:wobble"], "error: mp285: unknown fault 'wobble'; known: silent, short,"),
        (
            ["mp285", "--fault", "mp285:silent@m*x"],
            "error: mp285: fault 'silent@m*x': the count after '*' must be",
        ),
    ],
)
def test_emulate_refuses_bad_arguments(args: list[str], message: str) -> None:
    out = run_cli("emulate", *args, timeout=30)
    assert out.returncode == 2
    assert out.stderr.startswith(message), out.stderr


TURN = ROOT / "tests" / "fixtures" / "hardware" / "turn.yaml"

ZABER_FAULTS = [
    # (emulate arguments, the error's text after "device 'platform': ")
    (
        ["--fault", "zaber:silent@move"],
        r"/1 1 move abs 10667: no reply within 0.5 s; is the device on, at 115200 baud",
    ),
    (
        ["--fault", "zaber:error@move"],
        r"/1 1 move abs 10667: rejected with BADDATA: .* \(got b'@01 1 \d+ RJ IDLE -- BADDATA\\r\\n'\)",
    ),
    (
        ["--fault", "zaber:stall@move"],
        r"/1 1 move abs 10667: fault flag FS \(stalled and stopped\) after the move \(got b'@01 1 \d+ OK IDLE FS 0",
    ),
    (["--fault", "zaber:interrupt@move"], r"/1 1 move abs 10667: movement interrupted \(flag NI\)"),
    (
        ["--fault", "zaber:hangup@move"],
        r"/1 1 move abs 10667: the port closed \(.*\); is the device still connected\?",
    ),
    (
        ["--fault", "zaber:garbled@get"],
        r"/1 1 get limit.cycle.dist: garbled reply: not Zaber ASCII .* \(got b'\\xa5",
    ),
    (
        ["--fault", "zaber:short@get"],
        r"/1 1 get limit.cycle.dist: no complete reply within 0.5 s: got \d+ byte\(s\) of a line that did not end "
        r"\(controller slow or disconnected\?\) \(got b'@01 1 \d+ OK ID'\)",
    ),
    (["--fault", "zaber:late@poll"], r"/1 1: malformed reply: not ASCII .* \(got b'\\xff@01 1"),
    (
        ["--not-homed"],
        r"/1 1 warnings: flag WR: the axis has no reference position \(it is not homed\): home it, or set home: true",
    ),
]


@pytest.mark.parametrize(("args", "message"), ZABER_FAULTS, ids=[" ".join(a) for a, _ in ZABER_FAULTS])
def test_a_zaber_fault_fails_the_run_with_devices_stopped_and_the_record_whole(
    emulate, tmp_path: Path, args: list[str], message: str
) -> None:
    emu = emulate("zaber", *args)
    out = run_cli(
        "run", str(TURN), "--set", f"vars.port={emu.ports['zaber']}", "--logs", str(tmp_path), "--json"
    )
    assert out.returncode == 1, out.stderr
    result = out.json()
    assert re.search(
        r"^(step 'turn' \(rotate\): )?device 'platform': " + message, result["error"]["message"]
    ), result["error"]
    assert "Traceback" not in out.stderr
    assert_record_whole(Path(result["run_dir"]), "failed", {"platform"})


def test_one_emulate_command_serves_both_protocols_on_one_bench(emulate, tmp_path: Path) -> None:
    emu = emulate("mp285", "zaber", "--time-scale", "0")
    assert set(emu.ports) == {"mp285", "zaber"} and emu.ports["mp285"] != emu.ports["zaber"]
    out = run_cli(
        "run", str(TURN), "--set", f"vars.port={emu.ports['zaber']}", "--logs", str(tmp_path), "--json"
    )
    assert out.returncode == 0, out.stderr
    assert out.json()["steps"]["turn"]["angles_deg"] == pytest.approx([2.5, -1.5], abs=360 / 1536000)


@pytest.mark.parametrize("answer", ["y", "n"])
def test_confirm_shows_the_preflight_moves_and_waits_for_the_operator(
    emulate, tmp_path: Path, answer
) -> None:
    """A real run at a terminal (a pseudo-terminal): pre-flight, then the confirm step shows the
    move the pre-flight saw and waits; yes moves the controller, no aborts with nothing moved."""
    import os
    import pty
    import select

    emu = emulate("mp285", "--time-scale", "0")
    port = emu.ports["mp285"]
    x0, y0, z0 = position(port)
    recipe = ROOT / "tests" / "fixtures" / "hardware" / "confirm_move.yaml"
    master, slave = pty.openpty()
    seen = ""
    try:
        proc = subprocess.Popen(
            [
                *(sys.executable, "-m", "microalign.engine", "run", str(recipe), "--no-rrd"),
                *("--set", f"vars.port={port}", "--logs", str(tmp_path)),
            ],
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env=cli_env(),
            cwd=ROOT,
        )
        deadline = time.monotonic() + 120
        typed = False
        while proc.poll() is None and time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.1)
            if ready:
                seen += os.read(master, 65536).decode(errors="replace")
            if not typed and "[y/N] " in seen:
                os.write(master, f"{answer}\n".encode())
                typed = True
        code = proc.wait(timeout=10)
    finally:
        os.close(master)
        os.close(slave)
    assert "pre-flight: 1 moves on the simulated bench within the real devices' limits" in seen
    assert "confirm: tube clear of the sphere?" in seen
    assert "the next steps will make 1 move:" in seen
    assert re.search(r"there +manipulator +move_to +\[", seen), seen
    assert "Traceback" not in seen
    (run_dir,) = tmp_path.iterdir()
    if answer == "y":
        assert code == 0, seen
        summary = assert_record_whole(run_dir, "succeeded", {"manipulator"})
        assert summary["steps"]["ready"]["answered_by"] == "terminal"
        assert position(port) == pytest.approx((x0 + 100, y0, z0), abs=0.021)
    else:
        assert code == 130, seen
        summary = assert_record_whole(run_dir, "aborted", {"manipulator"})
        assert "the operator answered no (terminal)" in summary["error"]["message"]
        assert position(port) == pytest.approx((x0, y0, z0), abs=0.021)


def test_a_zaber_stall_under_emulation_suspends_the_run_and_the_turn_completes(tmp_path: Path) -> None:
    """The real Zaber driver, an emulator backed by a fake whose first move stalls: the driver
    sees FS on the wire, the watch reads it with `warnings`, the run waits it out and turns."""
    watched = ROOT / "tests" / "fixtures" / "hardware" / "watched_turn.yaml"
    out = run_cli("run", str(watched), "--emulate", "--no-rrd", "--logs", str(tmp_path), "--json")
    assert out.returncode == 0, out.stderr
    result = out.json()
    assert result["truth"]["platform_angles_deg"] == pytest.approx([2.5, -1.5], abs=1e-3)
    run_dir = Path(result["run_dir"])
    events = read_events(run_dir)
    (suspended,) = [e for e in events if e["event"] == "suspended"]
    assert suspended["reason"] == "warning flag FS set" and suspended["stopped"] == ["platform"]
    assert "fault flag FS" in suspended["error"]  # the driver's own error for an F* flag
    (cleared,) = [e for e in events if e["event"] == "suspension_cleared"]
    assert 0.45 <= cleared["suspended_s"] < 5
    assert [e.get("attempt", 1) for e in events if e["event"] == "step_started"] == [1, 1]
