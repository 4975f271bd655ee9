"""Run control figures: what a safe point costs, a ``ctl`` round trip over the socket, how soon
a pause takes hold, and whether many pause/resume cycles change any output.

The pause latency (request to held) is bounded by the longest stretch between two safe points:
one camera frame (0.05 s here) plus the longest piece of pure vision code, the hole-rim fit over
a whole focus stack (about 0.2-0.3 s on a loaded 2-core machine). Its target, 500 ms, is what
an operator reaching for a pause should wait at most.

The cycles run the whole alignment as ``microalign run --dry-run`` in its own process, paused
through its control socket every ~0.3 s (wherever it is: between steps or inside one) and
resumed 0.1 s later; its outputs, every step's outputs and the bench's final state are compared
with the same run left alone.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
ALIGN = ROOT / "recipes" / "align_tube_to_hole.yaml"
SLOW = ["--set", "devices.cam_R.with.frame_time_s=0.05", "--set", "devices.cam_L.with.frame_time_s=0.05"]


def bench_checkpoint() -> dict[str, float]:
    """Nanoseconds per safe point of a running run (the cost every frame pays)."""
    from microalign.engine.testing import RunControl

    control = RunControl()
    n = 200_000
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            control.checkpoint("in step 'x'")
        best = min(best, (time.perf_counter() - t0) / n)
    return {"control_checkpoint_ns": round(best * 1e9, 1)}


def bench_roundtrip() -> dict[str, float]:
    """Milliseconds for ``status`` over the control socket (client connect to reply)."""
    from microalign.engine.testing import ControlServer, RunControl, answer, ctl

    with tempfile.TemporaryDirectory(prefix="microalign-bench-ctl-") as tmp:
        control = RunControl()
        server = ControlServer(Path(tmp), lambda request: answer(control, request))
        server.start()
        try:
            times = []
            for _ in range(200):
                t0 = time.perf_counter()
                ctl(Path(tmp), "status")
                times.append(time.perf_counter() - t0)
        finally:
            server.close()
    return {"ctl_roundtrip_ms": round(statistics.median(times) * 1e3, 3)}


def _start(logs: Path) -> subprocess.Popen[bytes]:
    args = [sys.executable, "-m", "microalign.engine", "run", str(ALIGN), "--dry-run", *SLOW]
    args += ["--no-rrd", "--no-frames", "--logs", str(logs)]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)


def _events(run_dir: Path) -> list[dict[str, Any]]:
    lines = (run_dir / "events.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line.endswith("}")]


def _run_dir(logs: Path) -> Path:
    while not list(logs.glob("*/control.sock")):
        time.sleep(0.005)
    return next(logs.glob("*/control.sock")).parent


def bench_cycles(cycles: int = 10) -> dict[str, float]:
    """Pause latency, and the outputs after ``cycles`` pause/resume cycles against a run left alone."""
    from microalign.engine.testing import ctl as request

    with tempfile.TemporaryDirectory(prefix="microalign-bench-cycles-") as tmp:
        ref_logs, logs = Path(tmp) / "ref", Path(tmp) / "cycled"
        ref = _start(ref_logs)
        if ref.wait(timeout=600) != 0:
            raise RuntimeError("the reference run failed")
        (ref_dir,) = ref_logs.iterdir()
        reference = json.loads((ref_dir / "summary.json").read_text())
        proc = _start(logs)
        run_dir = _run_dir(logs)
        latencies: list[float] = []
        done = 0
        while proc.poll() is None and done < cycles:
            time.sleep(0.3)
            t0 = time.perf_counter()
            try:
                reply = request(run_dir, "pause")
                while reply.get("state") == "pausing":
                    reply = request(run_dir, "status")
                if reply.get("state") != "paused":
                    break
                latencies.append(time.perf_counter() - t0)
                time.sleep(0.1)
                request(run_dir, "resume")
            except Exception:  # the run ended between two requests
                break
            done += 1
        if proc.wait(timeout=600) != 0:
            raise RuntimeError("the cycled run failed")
        got = json.loads((run_dir / "summary.json").read_text())
        at = [e["at"] for e in _events(run_dir) if e["event"] == "paused"]
    keys = ("outputs", "steps", "truth")
    changed = sum(got[k] != reference[k] for k in keys)
    return {
        "control_cycles": done,
        "control_cycles_inside_a_step": sum(a.startswith("in step") for a in at),
        "control_pause_latency_ms_max": round(max(latencies) * 1e3, 1) if latencies else -1.0,
        "control_pause_latency_ms_median": round(statistics.median(latencies) * 1e3, 1)
        if latencies
        else -1.0,
        "control_outputs_changed": changed,
    }
