"""The Rerun recorder, driven through its hooks with a fake run and checked with Rerun's own
tools: ``rerun rrd verify`` and ``rerun.chunk.RrdReader``.

Every ``rerun`` CLI call runs under a temporary HOME where ``rerun analytics disable`` was run
once, so the first-run analytics notice never prints and the user's config is untouched.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
from support import assert_verifies, eventually, rrd_cli

from microalign.engine import values as v
from microalign.engine._core.events import RunInfo, StepInfo, StepResult
from microalign.plugins.recorder import observer as recorder
from microalign.plugins.recorder.viewer import rerun_executable

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

ROT_L = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))  # [n o a]: looks along +y


def frame(dtype: type = np.uint8, seed: int = 0, shape: tuple[int, int] = (96, 128)) -> Any:
    """A microscope-like frame: a smooth dark disc on a bright background, a little noise."""
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w]
    disc = np.hypot(uu - w * 0.55, vv - h * 0.45) < h * 0.3
    noise = np.random.default_rng(seed).normal(0.0, 3.0, shape)
    top = 200.0 if dtype == np.uint8 else 3500.0
    return np.clip(np.where(disc, top * 0.2, top) + noise, 0, None).astype(dtype)


def fake_run(tmp_path: Path, run_id: str = "run-1", **options: Any) -> RunInfo:
    """A run as the recorder sees it, ``options`` its own (``run``'s: rrd, viewer, connect,
    image_codec)."""
    return RunInfo(
        run_id,
        "test-recipe",
        tmp_path / run_id,
        False,
        time.time(),
        options={"recorder": options},
        cameras=("L", "R"),
    )


def drive(run: RunInfo, frames: dict[str, Any] | None = None, status: str = "succeeded") -> Path:
    """Two steps that log one value of every kind, then the end of the run."""
    frames = frames or {"L": frame(np.uint8), "R": frame(np.uint16, seed=1)}
    recorder.microalign_run_started(run)
    grab = StepInfo("grab", "camera.grab", 0)
    recorder.microalign_step_started(run, grab)
    for cam, img in frames.items():
        recorder.microalign_value_logged(run, grab, v.Image(cam, img, {"exposure_ms": 5.0}))
    recorder.microalign_value_logged(
        run, grab, v.Points2D("L", "edge", np.array([[10.5, 20.0], [30.0, 40.25]]))
    )
    recorder.microalign_value_logged(run, grab, v.Circle2D("L", "silhouette", (64.0, 40.0), 20.0))
    recorder.microalign_step_finished(run, grab, StepResult("ok", 0.012, {"n": 2}))
    fit = StepInfo("fit", "fit.ellipse", 1, (1,))
    recorder.microalign_step_started(run, fit)
    for value in (
        v.Ellipse2D("R", "hole rim", (60.0, 50.0), (30.0, 12.0), 25.0),
        v.Line2D("R", "axis", np.array([[0.0, 0.0], [50.0, 80.0], [90.0, 85.0]])),
        v.Vector3D("hole_vector", (0.0, 0.6, 0.8)),
        v.CameraFrame("L", ROT_L, (1.2, 1.25), (128, 96)),
        v.Scalar("theta_x", 4.5, "deg"),
        v.Scalar("sharpness", 0.75),
        v.Text("fit converged", "warning"),
    ):
        recorder.microalign_value_logged(run, fit, value)
    recorder.microalign_step_finished(run, fit, StepResult("ok", 0.003, {"angle_deg": 4.5}))
    recorder.microalign_run_finished(run, {"status": status})
    return run.run_dir / "run.rrd"


def cells(rrd: Path, entity: str, column: str) -> list[tuple[int | None, Any]]:
    """``(step, cell)`` of every row of ``entity`` that has ``column``, in step order."""
    out: list[tuple[int | None, Any]] = []
    for chunk in RrdReader(rrd).stream().filter(content=entity):
        batch = chunk.to_record_batch()
        if chunk.entity_path != entity or column not in batch.schema.names:
            continue
        steps = batch.column("step").to_pylist() if "step" in batch.schema.names else None
        for i, cell in enumerate(batch.column(column)):
            if cell.is_valid:
                out.append((None if steps is None else steps[i], cell))
    return sorted(out, key=lambda sc: -1 if sc[0] is None else sc[0])


def log_lines(rrd: Path) -> list[tuple[str, str]]:
    texts = [c.as_py()[0] for _, c in cells(rrd, "/log", "TextLog:text")]
    levels = [c.as_py()[0] for _, c in cells(rrd, "/log", "TextLog:level")]
    return list(zip(levels, texts, strict=True))


def entities(rrd: Path) -> set[str]:
    return {chunk.entity_path for chunk in RrdReader(rrd).stream()}


def test_a_run_verifies_with_every_entity_timeline_and_blueprint(
    tmp_path: Path, rerun_env: dict[str, str]
) -> None:
    rrd = drive(fake_run(tmp_path))
    assert_verifies(rerun_env, rrd)
    assert {
        "/cams/L/image",
        "/cams/R/image",
        "/cams/L/image/edge",
        "/cams/L/image/silhouette",
        r"/cams/R/image/hole\ rim",
        "/cams/R/image/axis",
        "/world",
        "/world/hole_vector",
        "/world/cams/L",
        "/angles/theta_x",
        "/scalars/sharpness",
        "/log",
    } <= entities(rrd)
    reader = RrdReader(rrd)
    assert [s.recording_id for s in reader.recordings()] == ["run-1"]
    for chunk in reader.stream().filter(content="/cams/**"):
        assert {"step", "wall_time"} <= set(chunk.timeline_names)
        assert "log_time" not in chunk.timeline_names
    [(_, vec)] = cells(rrd, "/world/hole_vector", "Arrows3D:vectors")
    assert vec.as_py() == [pytest.approx([0.0, 0.6, 0.8])]
    [(_, mat)] = cells(rrd, "/world/cams/L", "Transform3D:mat3x3")
    assert np.allclose(np.reshape(mat.as_py(), (3, 3), order="F"), ROT_L)  # column-major
    [(_, half)] = cells(rrd, "/cams/L/image/silhouette", "Ellipses2D:half_sizes")
    assert half.as_py() == [[20.0, 20.0]]
    [(step, strip)] = cells(rrd, r"/cams/R/image/hole\ rim", "LineStrips2D:strips")
    ring = np.array(strip.as_py()[0])
    assert step == 1
    assert np.allclose(ring[0], ring[-1])
    radii = np.hypot(*(ring - (60.0, 50.0)).T)
    assert radii.min() == pytest.approx(12.0, abs=0.1)
    assert radii.max() == pytest.approx(30.0)
    assert [c.as_py() for _, c in cells(rrd, "/angles/theta_x", "Scalars:scalars")] == [[4.5]]
    lines = log_lines(rrd)
    assert lines[0][1].startswith("run run-1 of recipe 'test-recipe' started")
    assert ("WARN", "[fit] fit converged") in lines
    assert any(t.startswith('step fit: ok in 0.003 s\noutputs: {"angle_deg"') for _, t in lines)
    assert lines[-1] == ("INFO", "run run-1 succeeded")
    [blueprint] = reader.blueprints()
    origins = set()
    for chunk in reader.stream(store=blueprint):
        batch = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in batch.schema.names:
            origins.update(c.as_py()[0] for c in batch.column("ViewBlueprint:space_origin"))
    assert origins == {"/cams/L", "/cams/R", "/world", "/angles", "/scalars", "/log"}


def test_lossless_images_round_trip_exactly(tmp_path: Path) -> None:
    frames = {"L": frame(np.uint8), "R": frame(np.uint16, seed=1)}
    rrd = drive(fake_run(tmp_path), frames)
    for cam, original in frames.items():
        [(step, buf)] = cells(rrd, f"/cams/{cam}/image", "Image:buffer")
        [(_, fmt)] = cells(rrd, f"/cams/{cam}/image", "Image:format")
        width, height = fmt.as_py()[0]["width"], fmt.as_py()[0]["height"]
        data = buf.values[0].values.to_numpy(zero_copy_only=False).tobytes()
        back = np.frombuffer(data, dtype=original.dtype).reshape(height, width)
        assert step == 0
        assert np.array_equal(back, original)
        [(_, meta)] = cells(rrd, f"/cams/{cam}/image", "meta")
        assert meta.as_py() == ['{"exposure_ms": 5.0}']


def test_jpeg_mode_is_smaller_and_encodes_uint16_too(tmp_path: Path) -> None:
    frames = {"L": frame(np.uint8, shape=(768, 1024)), "R": frame(np.uint16, shape=(768, 1024))}
    lossless = drive(fake_run(tmp_path, "lossless"), frames)
    jpeg = drive(fake_run(tmp_path, "jpeg", image_codec="jpeg"), frames)
    assert jpeg.stat().st_size * 4 < lossless.stat().st_size
    for cam in frames:
        [(_, blob)] = cells(jpeg, f"/cams/{cam}/image", "EncodedImage:blob")
        assert bytes(blob.values[0].values.to_numpy(zero_copy_only=False)[:2]) == b"\xff\xd8"
        assert not cells(jpeg, f"/cams/{cam}/image", "Image:buffer")


def test_bad_values_become_warnings_and_the_run_goes_on(tmp_path: Path, rerun_env: dict[str, str]) -> None:
    run = fake_run(tmp_path)
    recorder.microalign_run_started(run)
    step = StepInfo("measure", "measure", 0)
    for bad in (
        v.Points2D("L", "edge", np.zeros((5, 3))),
        v.Circle2D("L", "c", (float("nan"), 1.0), 3.0),
        v.Ellipse2D("L", "e", (1.0, 1.0), (0.0, 2.0)),
        v.Line2D("L", "l", np.zeros((1, 2))),
        v.CameraFrame("L", ((1.0, 0.0), (0.0, 1.0)), (1.0, 1.0), (10, 10)),
        v.Image("L", np.zeros(7, np.uint8)),
        v.Image("L", np.array([["a"]])),
        v.Vector3D("w", (1.0, float("inf"), 0.0)),
        "not a value",  # type: ignore[arg-type]
    ):
        recorder.microalign_value_logged(run, step, bad)  # type: ignore[arg-type]
    recorder.microalign_value_logged(
        run, step, v.Points2D("L", "edge", np.array([[1.0, 2.0], [np.nan, 3.0]]))
    )
    recorder.microalign_step_finished(run, step, StepResult("ok", 0.1))
    recorder.microalign_run_finished(run, {"status": "succeeded"})
    rrd = run.run_dir / "run.rrd"
    assert_verifies(rerun_env, rrd)
    warnings = [t for level, t in log_lines(rrd) if level == "WARN"]
    assert len(warnings) == 9, warnings
    assert "could not record Points2D from step measure: points of shape (5, 3)" in warnings[0]
    [(_, pos)] = cells(rrd, "/cams/L/image/edge", "Points2D:positions")
    assert pos.as_py() == [[1.0, 2.0]]  # the NaN row dropped, the good one kept


def test_failed_and_aborted_runs_verify_and_say_so(tmp_path: Path, rerun_env: dict[str, str]) -> None:
    run = fake_run(tmp_path)
    recorder.microalign_run_started(run)
    step = StepInfo("focus", "focus", 0)
    recorder.microalign_step_started(run, step)
    recorder.microalign_value_logged(run, step, v.Image("L", frame()))
    recorder.microalign_step_finished(run, step, StepResult("failed", 0.5, error="ValueError: x"))
    recorder.microalign_run_finished(run, {"status": "failed", "error": "step focus failed"})
    rrd = run.run_dir / "run.rrd"
    assert_verifies(rerun_env, rrd)
    lines = log_lines(rrd)
    assert ("ERROR", "step focus: failed in 0.500 s: ValueError: x") in lines
    assert lines[-1] == ("ERROR", "run run-1 failed: step focus failed")
    assert drive(fake_run(tmp_path, "run-2"), status="aborted").is_file()
    assert log_lines(tmp_path / "run-2" / "run.rrd")[-1] == ("WARN", "run run-2 aborted")


CRASH = """
import os, signal, sys, time
from pathlib import Path
import numpy as np
from microalign.engine import values as v
from microalign.engine._core.events import RunInfo, StepInfo, StepResult
from microalign.plugins.recorder import observer as recorder
run = RunInfo("crash", "t", Path(sys.argv[1]), False, time.time(), cameras=("L",))
recorder.microalign_run_started(run)
step = StepInfo("grab", "grab", 0)
recorder.microalign_step_started(run, step)
recorder.microalign_value_logged(run, step, v.Image("L", np.full((48, 64), 7, np.uint8)))
recorder.microalign_step_finished(run, step, StepResult("ok", 0.01))
recorder.microalign_step_started(run, StepInfo("next", "grab", 1))
if sys.argv[2] == "kill":
    os.kill(os.getpid(), signal.SIGKILL)
raise RuntimeError("boom")
"""


@pytest.mark.parametrize("how", ["raise", "kill"])
def test_a_crashed_process_keeps_every_finished_step(
    tmp_path: Path, rerun_env: dict[str, str], how: str
) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", CRASH, str(tmp_path), how], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode != 0
    rrd = tmp_path / "run.rrd"
    if how == "raise":  # an uncaught exception still leaves a complete file
        assert "RuntimeError: boom" in proc.stderr
        assert_verifies(rerun_env, rrd)
    else:  # SIGKILL: no footer, but the flush at step end kept the step's data
        assert proc.returncode == -9
        out = rrd_cli(rerun_env, "verify", "--check-footers", "false", str(rrd))
        assert out.returncode == 0, out.stderr
    with pytest.warns() if how == "kill" else contextlib.nullcontext() as warned:
        [(step, buf)] = cells(rrd, "/cams/L/image", "Image:buffer")
    assert step == 0
    assert set(buf.values[0].values.to_pylist()) == {7}
    assert warned is None or "no footer" in str(warned[0].message)


STUCK = """
import os, sys, threading, time
from pathlib import Path
import numpy as np
from microalign.engine import values as v
from microalign.engine._core.events import RunInfo, StepInfo, StepResult
from microalign.plugins.recorder import observer as recorder
recorder.FLUSH_TIMEOUT_S = recorder.CLOSE_TIMEOUT_S = 1.0
run_dir, where = Path(sys.argv[1]), sys.argv[2]
run_dir.mkdir()
os.mkfifo(run_dir / "run.rrd")  # opened, never read: once its pipe (64 KiB) is full, writes wait
threading.Thread(target=os.open, args=(run_dir / "run.rrd", os.O_RDONLY), daemon=True).start()
run = RunInfo("stuck", "t", run_dir, False, time.time(), cameras=("L",))
recorder.microalign_run_started(run)
step = StepInfo("grab", "grab", 0)
recorder.microalign_step_started(run, step)
if where == "step":  # 256 KiB of noise
    noise = np.random.default_rng(0).integers(0, 255, (512, 512), dtype=np.uint8)
    recorder.microalign_value_logged(run, step, v.Image("L", noise))
try:
    recorder.microalign_step_finished(run, step, StepResult("ok", 0.01))
    recorder.microalign_run_finished(run, {"status": "failed", "error": "x" * 300_000})
except OSError as exc:
    print(f"{type(exc).__name__}: {exc}")
"""


@pytest.mark.parametrize(
    ("where", "why"),
    [
        ("step", "Rerun's file writer failed: Flush timed out"),
        ("end", "Rerun's file writer did not finish within 1 s"),
    ],
)
def test_a_file_writer_that_never_returns_cannot_hang_the_process(
    tmp_path: Path, where: str, why: str
) -> None:
    """A write that never returns (to a FIFO nobody reads: how a full disk once hung a run, made
    certain): Rerun's flush at a step times out, or at the end its close, which joins the writer,
    would wait for ever. Either way the recording stops there, named as unfinished, and the
    process ends (Rerun's own exit handler, which would wait too, is not left to run)."""
    start = time.monotonic()
    try:
        proc = subprocess.run(
            [sys.executable, "-c", STUCK, str(tmp_path / "run"), where],
            capture_output=True,
            text=True,
            timeout=60,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"the process hung: the recording's writer stuck at the {where}")
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    assert time.monotonic() - start < 30
    rrd = tmp_path / "run" / "run.rrd"
    assert proc.stdout.startswith(f"RecordingUnfinished: the recording {rrd} could not be finished ({why}")
    assert proc.stdout.endswith("; the rest of the record does not depend on it\n")


def test_a_recording_that_cannot_start_is_a_warning_and_the_run_goes_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """``/dev/full`` refuses Rerun's first write: one warning naming the file, no traceback."""
    run = fake_run(tmp_path)
    run.run_dir.mkdir()
    (run.run_dir / "run.rrd").symlink_to("/dev/full")
    with caplog.at_level(logging.WARNING):
        recorder.microalign_run_started(run)
    [said] = caplog.records
    assert said.getMessage().startswith(
        f"Rerun recorder: the recording {run.run_dir / 'run.rrd'} could not be started ("
    )
    assert "No space left on device" in said.getMessage() and said.exc_info is None
    assert run.run_id not in recorder._RUNS
    recorder.microalign_run_finished(run, {"status": "succeeded"})  # nothing left to close


def test_runs_leave_no_threads_behind(tmp_path: Path) -> None:
    drive(fake_run(tmp_path, "warm-up"))  # rerun's process-wide threads start once
    process = psutil.Process()
    before = (set(threading.enumerate()), process.num_threads())
    for run_id in ("run-a", "run-b"):
        drive(fake_run(tmp_path, run_id))
    # a recording's native sink thread ends a moment after its file is closed (seen: up to ~0.5 s
    # on a loaded machine), as does the thread that closed it once joined (the warm-up's may still
    # be counted in `before`): a thread that goes is not a leak, one still there after 10 s is
    eventually(
        lambda: process.num_threads() <= before[1],
        timeout_s=10,
        what=lambda: (
            f"the process's threads to fall back to {before[1]} (still {process.num_threads()}; "
            f"Python threads started since: {set(threading.enumerate()) - before[0]})"
        ),
    )
    assert set(threading.enumerate()) == before[0]
    assert not recorder._RUNS


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_live_viewers_out_of_reach_are_skipped_quickly(
    tmp_path: Path, rerun_env: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    start = time.monotonic()
    rrd = drive(fake_run(tmp_path, viewer=True, connect=url))
    assert time.monotonic() - start < 3.0  # an unreachable sink alone would cost 5 s and more
    assert_verifies(rerun_env, rrd)
    warnings = [t for level, t in log_lines(rrd) if level == "WARN"]
    assert any("no display for a live viewer" in t for t in warnings)
    assert any(f"not streaming to {url}" in t for t in warnings)


@pytest.fixture
def grpc_server(rerun_env: dict[str, str]) -> Iterator[tuple[subprocess.Popen[bytes], int]]:
    port = free_port()
    cmd = [str(rerun_executable()), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)]
    server = subprocess.Popen(
        cmd, env=rerun_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )

    def listening() -> bool:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
        except OSError:
            return False
        return True

    try:
        eventually(
            listening, timeout_s=20, what=f"the Rerun gRPC server to listen on port {port}", alive=server
        )
        yield server, port
    finally:
        with contextlib.suppress(ProcessLookupError):  # the test may have killed it already
            os.killpg(server.pid, 9)
        server.wait()


def test_streams_to_a_viewer_and_survives_it_going_away(
    tmp_path: Path, rerun_env: dict[str, str], grpc_server: tuple[subprocess.Popen[bytes], int]
) -> None:
    server, port = grpc_server
    run = fake_run(tmp_path, connect=f"rerun+http://127.0.0.1:{port}/proxy")
    recorder.microalign_run_started(run)
    steps = 0

    def one_step() -> None:
        nonlocal steps
        step = StepInfo(f"s{steps}", "grab", steps)
        recorder.microalign_step_started(run, step)
        recorder.microalign_value_logged(run, step, v.Image("L", frame(seed=steps)))
        recorder.microalign_step_finished(run, step, StepResult("ok", 0.01))  # flushes
        steps += 1

    one_step()
    one_step()
    os.killpg(server.pid, 9)
    server.wait()
    # Rerun's client sees the connection gone on its own thread, a moment later (a flush at once
    # may still succeed): the run goes on step by step until a flush has failed
    eventually(
        lambda: one_step() or recorder._RUNS[run.run_id].flush_failures,
        timeout_s=30,
        what="a flush to fail once the viewer is gone",
    )
    one_step()  # and one more after it
    recorder.microalign_run_finished(run, {"status": "succeeded"})
    rrd = run.run_dir / "run.rrd"
    assert_verifies(rerun_env, rrd)
    assert [s for s, _ in cells(rrd, "/cams/L/image", "Image:buffer")] == list(range(steps))
    warnings = [t for level, t in log_lines(rrd) if level == "WARN"]
    assert len(warnings) == 1
    assert "live stream failed, the file goes on" in warnings[0]


def test_disabled_recording_and_import_cost_nothing(tmp_path: Path) -> None:
    code = f"""
import sys, time
from pathlib import Path
from microalign.engine._core.events import RunInfo, StepInfo, StepResult
from microalign.plugins.recorder import observer as recorder
heavy = [m for m in ("rerun", "numpy") if m in sys.modules]
run = RunInfo("off", "t", Path({str(tmp_path)!r}), False, 0.0, options={{"recorder": {{"rrd": False}}}})
recorder.microalign_run_started(run)
recorder.microalign_step_finished(run, StepInfo("a", "b", 0), StepResult("ok", 0.0))
recorder.microalign_run_finished(run, {{"status": "succeeded"}})
print(heavy, "rerun" in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.split() == ["[]", "False"], out.stderr
    assert not any(tmp_path.iterdir())


def test_run_control_lines_reach_the_recording(tmp_path: Path, rerun_env: dict[str, str]) -> None:
    """A suspension, its clearing and a confirmation are lines of /log, at their step."""
    from support import ROOT, run_cli

    out = run_cli(
        "run",
        str(ROOT / "docs" / "examples" / "run_control.yaml"),
        "--dry-run",
        "--no-frames",
        "--json",
        "--logs",
        str(tmp_path),
        HOME=rerun_env["HOME"],
    )
    assert out.returncode == 0, out.stderr
    rrd = Path(out.json()["run_dir"]) / "run.rrd"
    assert_verifies(rerun_env, rrd)
    lines = log_lines(rrd)
    control = [
        (level, text)
        for level, text in lines
        if text.split(":")[0] in ("suspended", "suspension_cleared", "confirmed")
    ]
    assert [(level, text.split(":")[0]) for level, text in control] == [
        ("WARN", "suspended"),
        ("INFO", "suspension_cleared"),
        ("INFO", "confirmed"),
    ]
    assert control[0][1].startswith(
        "suspended: suspended in step 'equator': watch 'focus_L.flags': warning flag FS set; motion stopped"
    )
    assert control[2][1] == "confirmed: step 'ready': sphere clear of the tube? yes (dry run)"
    steps = {
        text.split(":")[0]: step
        for step, text in ((s, c.as_py()[0]) for s, c in cells(rrd, "/log", "TextLog:text"))
    }
    assert steps["suspended"] == 0 and steps["confirmed"] == 2  # logged at the step they belong to
