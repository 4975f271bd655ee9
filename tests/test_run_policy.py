"""Retries, ``on_error: skip``, ``watch:`` suspensions and ``confirm``, on the simulated bench
with its fault knobs (a focus stage or platform that stalls, a camera that stops delivering, a
manipulator knocked out of its box)."""

from __future__ import annotations

import io
import json
import os
import pty
import textwrap
import threading
from pathlib import Path
from typing import Any

import pytest
from support import run_cli

from microalign.engine import FakeClock, hookimpl
from microalign.engine._core.errors import MicroalignError, RecipeError
from microalign.engine._core.events import RecordOptions
from microalign.engine._core.observers import Observers
from microalign.engine._recipe.load import load_recipe
from microalign.engine._run.control import RunControl, Terminal
from microalign.engine._run.preflight import preflight
from microalign.engine._run.runner import Runner
from microalign.engine.testing import NO_RECORDING

HEAD = """
name: policy
vars: {hole: [-0.0599, 0.1073, 0.9924], tube: [0.0303, 0.0115, 0.9995]}
devices:
  bench: {use: sim.bench, with: {seed: 2, hole: {vector: "${vars.hole}"}, tube: {vector: "${vars.tube}"}}}
  cam_L: {use: sim.camera, with: {camera: L, fault: CAM_FAULT}}
  focus_L: {use: sim.focus_stage, with: {camera: L, fault: STAGE_FAULT}}
  platform: {use: sim.platform, with: {fault: PLATFORM_FAULT}}
  manip: {use: sim.manipulator, with: {fault: MANIP_FAULT}}
"""
FOCUS = """
  - id: equator_L
    use: focus
    with: {camera: cam_L, stage: focus_L, range_um: 30, max_frames: 8}
"""
TURN = """
  - id: plan
    use: compute_alignment
    with: {hole: "${vars.hole}", tube: "${vars.tube}", platform: platform}
  - id: turn
    use: rotate
    with: {platform: platform, angles_deg: ["${plan.theta_x_deg}", "${plan.theta_y_deg}"]}
"""


def recipe(tmp_path: Path, steps: str, *, watch: str = "", **faults: str) -> Path:
    text = HEAD
    for knob in ("CAM_FAULT", "STAGE_FAULT", "PLATFORM_FAULT", "MANIP_FAULT"):
        text = text.replace(knob, faults.get(knob.lower(), "null"))
    text += (f"watch:\n{textwrap.dedent(watch)}" if watch else "") + "steps:\n" + steps
    path = tmp_path / "policy.yaml"
    path.write_text(text)
    return path


def run(
    path: Path,
    plugins: Any,
    *,
    dry_run: bool = True,
    control: RunControl | None = None,
    clock: FakeClock | None = None,
    **kw: Any,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Run the recipe at ``path`` in this process, on a fresh FakeClock unless ``clock`` is given
    (the devices' faults, retry delays and watch polling then cost no wall time); its summary
    and its events."""
    compiled = load_recipe(path, plugins.registry, [])
    result = Runner(
        compiled,
        Observers(plugins.pm),
        dry_run=dry_run,
        logs_dir=path.parent / "logs",
        record=RecordOptions(frames=False),
        options=NO_RECORDING,
        recipe_dir=path.parent,
        control=control,
        clock=clock if clock is not None else FakeClock(),
        **kw,
    ).run()
    lines = (result.run_dir / "events.jsonl").read_text().splitlines()
    return result.summary, [json.loads(line) for line in lines]


def of(events: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [e for e in events if e["event"] == kind]


# ---------------------------------------------------------------------- retries
def test_a_stalled_stage_is_retried_and_the_focus_found(tmp_path, plugins) -> None:
    clean, _ = run(recipe(tmp_path, FOCUS), plugins)
    path = recipe(
        tmp_path,
        FOCUS + "    retry: {max: 2, delay_s: 0.3}\n",
        stage_fault="{after: 3, lasts_s: 0.2}",
    )
    summary, events = run(path, plugins)
    assert summary["status"] == "succeeded", summary["error"]
    (retry,) = of(events, "step_retry")
    assert retry["step"] == "equator_L" and retry["attempt"] == 2 and retry["of"] == 3
    assert retry["kind"] == "device_error" and retry["delay_s"] == 0.3
    assert retry["error"] == "device 'focus_L': move_to(12.0): stalled: warning flag FS (simulated fault)"
    starts = [e for e in of(events, "step_started") if e["step"] == "equator_L"]
    assert [e.get("attempt", 1) for e in starts] == [1, 2]
    assert summary["control"]["retries"] == 1 and summary["control"]["retried_steps"] == {"equator_L": 1}
    # the retry grabbed frames of its own (other noise): the same focus within a tenth of a micrometre
    assert abs(summary["steps"]["equator_L"]["best_um"] - clean["steps"]["equator_L"]["best_um"]) < 0.1


def test_retries_run_out_and_the_run_fails_with_the_error(tmp_path, plugins) -> None:
    path = recipe(
        tmp_path, FOCUS + "    retry: {max: 2, delay_s: 0.05}\n", stage_fault="{after: 3, lasts_s: 30}"
    )
    summary, events = run(path, plugins)
    assert summary["status"] == "failed"
    assert summary["error"]["message"] == (
        "step 'equator_L' (focus): device 'focus_L': move_to(-24.0): stalled: warning flag FS (simulated fault)"
    )  # the first move of the last attempt
    assert [e["attempt"] for e in of(events, "step_retry")] == [2, 3]
    assert summary["control"]["retries"] == 2


def test_a_retry_on_measurement_errors_only_leaves_device_errors_alone(tmp_path, plugins) -> None:
    path = recipe(
        tmp_path,
        FOCUS + "    retry: {max: 3, delay_s: 0, on: [measurement_error]}\n",
        stage_fault="{after: 3, lasts_s: 0.1}",
    )
    summary, events = run(path, plugins)
    assert summary["status"] == "failed" and not of(events, "step_retry")


def test_measurement_errors_are_retried(tmp_path, plugins) -> None:
    steps = """
  - id: rim
    use: fit
    with: {points: [[0, 0], [1, 1]], model: circle}
    retry: {max: 2, delay_s: 0, on: [measurement_error]}
"""
    summary, events = run(recipe(tmp_path, steps), plugins)
    assert summary["status"] == "failed"
    assert [e["kind"] for e in of(events, "step_retry")] == ["measurement_error"] * 2
    assert summary["error"]["kind"] == "FitError"


# ---------------------------------------------------------------------- on_error: skip
def test_on_error_skip_goes_on_without_the_step(tmp_path, plugins) -> None:
    steps = (
        FOCUS
        + """
  - id: snapshot
    use: grab
    with: {camera: cam_L}
    on_error: skip
  - id: after
    use: message
    with: {text: "focus at ${equator_L.best_um}"}
"""
    )
    clean, _ = run(recipe(tmp_path, FOCUS), plugins)
    frames = clean["steps"]["equator_L"]["frames"]  # the camera fails from the next frame on
    summary, events = run(recipe(tmp_path, steps, cam_fault=f"{{after: {frames}, lasts_s: 60}}"), plugins)
    assert summary["status"] == "succeeded" and summary["error"] is None
    assert "snapshot" not in summary["steps"] and "after" in summary["steps"]
    (skipped,) = summary["control"]["skipped_on_error"]
    assert skipped["step"] == "snapshot"
    assert skipped["error"] == (
        "step 'snapshot' (grab): device 'cam_L': grab: no frame delivered (simulated fault)"
    )
    failed = [e for e in of(events, "step_finished") if e["step"] == "snapshot"]
    assert failed[0]["status"] == "failed"
    assert of(events, "step_error_skipped")[0]["step"] == "snapshot"


def test_validate_refuses_a_use_of_a_skippable_steps_outputs(tmp_path, plugins) -> None:
    steps = (
        FOCUS
        + "    on_error: skip\n"
        + """
  - id: after
    use: message
    with: {text: "focus at ${equator_L.best_um}"}
"""
    )
    path = recipe(tmp_path, steps)
    with pytest.raises(RecipeError) as info:
        load_recipe(path, plugins.registry, [])
    lines = path.read_text().splitlines()
    line = next(i for i, t in enumerate(lines, 1) if "focus at" in t)
    skip_line = next(i for i, t in enumerate(lines, 1) if "on_error" in t)
    assert str(info.value) == (
        f"{path}:{line}:{lines[line - 1].index('${') + 3}: step 'equator_L' has on_error: skip "
        f"(line {skip_line}): it may end without outputs, so nothing after it can use them"
    )


# ---------------------------------------------------------------------- watch
WATCH_PLATFORM = """
  - device: platform
    flags: [FS]
    poll_s: 0.05
    timeout_s: TIMEOUT
"""


def test_a_stalled_platform_suspends_the_run_and_the_turn_is_made_exactly(tmp_path, plugins) -> None:
    clean, _ = run(recipe(tmp_path, TURN), plugins)
    path = recipe(
        tmp_path,
        TURN,
        watch=WATCH_PLATFORM.replace("TIMEOUT", "10"),
        platform_fault="{after: 0, lasts_s: 0.3}",
    )
    clock = FakeClock()
    summary, events = run(path, plugins, clock=clock)
    assert summary["status"] == "succeeded", summary["error"]
    (suspended,) = of(events, "suspended")
    assert suspended["watch"] == "platform.flags" and suspended["step"] == "turn"
    assert suspended["reason"] == "warning flag FS set" and suspended["interrupted"] is True
    assert "stalled: warning flag FS" in suspended["error"]
    assert set(suspended["stopped"]) == {"focus_L", "platform", "manip"}
    (cleared,) = of(events, "suspension_cleared")
    # the stall lasts 0.3 s of the run's clock from the turn it refuses, and the suspension is
    # the only time that passes on it: measured there, exactly (6 polls of 0.05 s)
    assert cleared["suspended_s"] == clock.monotonic() == pytest.approx(0.3)
    assert summary["control"]["suspensions"] == 1 and summary["control"]["suspended_s"] == 0.3
    # a turn is exact: the suspended run ends where the undisturbed one does
    assert summary["outputs"] == clean["outputs"] and summary["steps"] == clean["steps"]
    assert summary["truth"]["hole_vector_final"] == clean["truth"]["hole_vector_final"]


def test_a_watch_that_does_not_clear_fails_the_run_after_its_timeout(tmp_path, plugins) -> None:
    path = recipe(
        tmp_path,
        TURN,
        watch=WATCH_PLATFORM.replace("TIMEOUT", "0.3"),
        platform_fault="{after: 0, lasts_s: 30}",
    )
    summary, _ = run(path, plugins)
    assert summary["status"] == "failed"
    assert summary["error"]["message"] == (
        "step 'turn' (rotate): watch 'platform.flags' still tripped after its timeout_s=0.3: warning flag FS set"
    )


def test_a_watch_that_trips_too_often_fails_the_run(tmp_path, plugins) -> None:
    watch = "  - {device: focus_L, flags: [], poll_s: 0.02, max_trips: 2}\n"
    path = recipe(tmp_path, FOCUS, watch=watch, stage_fault="{after: 1, lasts_s: 0.05, times: 5}")
    summary, events = run(path, plugins)
    assert summary["status"] == "failed"
    assert len(of(events, "suspended")) == 3
    assert "watch 'focus_L.flags' tripped 3 times, more than its max_trips=2" in summary["error"]["message"]


def test_a_camera_that_stops_delivering_suspends_the_run_until_frames_come(tmp_path, plugins) -> None:
    without, _ = run(recipe(tmp_path, FOCUS, cam_fault="{after: 4, lasts_s: 0.3}"), plugins)
    assert without["status"] == "failed"
    assert without["error"]["message"].endswith("device 'cam_L': grab: no frame delivered (simulated fault)")
    watch = "  - {id: camera_L, device: cam_L, frames: true, poll_s: 0.05}\n"
    summary, events = run(recipe(tmp_path, FOCUS, watch=watch, cam_fault="{after: 4, lasts_s: 0.3}"), plugins)
    assert summary["status"] == "succeeded", summary["error"]
    (suspended,) = of(events, "suspended")
    assert suspended["watch"] == "camera_L"
    assert suspended["reason"] == "the camera delivered no frame (no frame delivered (simulated fault))"
    assert summary["steps"]["equator_L"]["converged"]


def test_a_manipulator_out_of_its_box_holds_the_run_before_the_next_step(tmp_path, plugins) -> None:
    steps = """
  - id: nudge
    use: move
    with: {manipulator: manip, by: [1, 0, 0]}
  - id: note
    use: message
    with: {text: "tip at ${nudge.position_um}"}
"""
    clean, _ = run(recipe(tmp_path, steps), plugins)
    x, y, z = clean["steps"]["nudge"]["position_um"]
    box = f"[[{x - 5}, {x + 5}], [{y - 5}, {y + 5}], [{z - 5}, {z + 5}]]"
    watch = f"  - {{device: manip, inside: {box}, poll_s: 0.05}}\n"
    fault = "{after: 0, lasts_s: 0.3, offset_um: [40, 0, 0]}"
    summary, events = run(recipe(tmp_path, steps, watch=watch, manip_fault=fault), plugins)
    assert summary["status"] == "succeeded", summary["error"]
    (suspended,) = of(events, "suspended")
    assert suspended["step"] == "note" and suspended["interrupted"] is False
    assert suspended["reason"].startswith("x = ") and "is outside the box" in suspended["reason"]


def test_validate_locates_watch_problems(tmp_path, plugins) -> None:
    watch = """
  - {device: cam_L, flags: [FS]}
  - {device: manip, inside: [[0, 1], [0, 1]]}
  - {device: focus_L, frames: true}
  - {device: nowhere, flags: []}
"""
    path = recipe(tmp_path, FOCUS, watch=watch)
    with pytest.raises(RecipeError) as info:
        load_recipe(path, plugins.registry, [])
    lines = str(info.value).splitlines()
    assert [line.split(": ", 1)[1] for line in lines] == [
        "watch 'cam_L.flags': device 'cam_L' (sim.camera) reports no warning flags (it has no warning_flags())",
        "watch 'manip.inside': device 'manip' (sim.manipulator) has 3 axes: give 3 [low, high] ranges "
        "(x, y, z), not 2",
        "watch 'focus_L.frames': device 'focus_L' (sim.focus_stage) is not a camera",
        "watch 'nowhere.flags': no device named 'nowhere'",
    ]
    assert [int(line.split(":")[1]) for line in lines] == [
        n for n, t in enumerate(path.read_text().splitlines(), 1) if t.startswith("- {device")
    ]


# ---------------------------------------------------------------------- confirm
CONFIRM = """
  - id: ready
    use: confirm
    with: {message: "tube clear of the sphere?"}
  - id: nudge
    use: move
    with: {manipulator: manip, by: [1, 0, 0]}
  - id: again
    use: confirm
    with: {message: "go on?"}
  - id: back
    use: move
    with: {manipulator: manip, by: [-1, 0, 0]}
"""


def test_a_dry_run_answers_confirm_with_yes(tmp_path, plugins) -> None:
    summary, events = run(recipe(tmp_path, CONFIRM), plugins)
    assert summary["status"] == "succeeded"
    assert summary["steps"]["ready"]["answered_by"] == "dry run"
    assert [e["by"] for e in of(events, "confirmed")] == ["dry run", "dry run"]


def test_a_real_run_without_a_terminal_is_refused_before_anything_opens(tmp_path, plugins) -> None:
    path = recipe(tmp_path, CONFIRM)
    with pytest.raises(MicroalignError) as info:
        run(path, plugins, dry_run=False)
    line = next(n for n, t in enumerate(path.read_text().splitlines(), 1) if "id: ready" in t)
    assert str(info.value) == (
        f"{path}:{line}: step 'ready' (confirm) asks the operator, and there is no terminal to answer: "
        "run it from a terminal, or give --yes to answer yes (no device was opened)"
    )
    assert not (tmp_path / "logs").exists()
    out = run_cli("run", str(path), "--logs", str(tmp_path / "logs"))  # stdin is not a terminal
    assert out.returncode == 1 and out.stderr.strip() == f"error: {info.value}"
    assert not (tmp_path / "logs").exists()
    yes = run_cli("run", str(path), "--yes", "--json", "--logs", str(tmp_path / "logs"))
    assert yes.returncode == 0, yes.stderr
    assert yes.json()["steps"]["again"]["answered_by"] == "--yes"


@pytest.mark.parametrize("answer", ["y", "n"])
def test_confirm_at_a_terminal_shows_the_moves_to_come(tmp_path, plugins, answer) -> None:
    path = recipe(tmp_path, CONFIRM)
    compiled = load_recipe(path, plugins.registry, [])
    report = preflight(compiled, plugins, tmp_path)
    assert report.asked == [0, 2] and [m["step"] for m in report.plan] == ["nudge", "back"]
    master, slave = pty.openpty()
    out = io.StringIO()
    try:
        with os.fdopen(os.dup(slave), "r") as tty_in:
            os.write(master, f"maybe\n{answer}\ny\n".encode())
            control = RunControl(terminal=Terminal(tty_in, out))
            summary, events = run(
                path, plugins, dry_run=False, control=control, plan_ahead=(report.plan, report.asked)
            )
    finally:
        os.close(master)
        os.close(slave)
    shown = out.getvalue()
    x0 = report.plan[0]["target"][0] - 1
    assert "confirm: tube clear of the sphere?" in shown
    assert "the next steps will make 1 move:" in shown
    assert f"nudge                manip        move_to    [{x0 + 1:.4g}," in shown
    assert "tube clear of the sphere? [y/N] type y (yes) or n (no): " in shown
    if answer == "y":
        assert summary["status"] == "succeeded"
        assert [e["by"] for e in of(events, "confirmed")] == ["terminal", "terminal"]
        assert f"back                 manip        move_to    [{x0:.4g}," in shown
    else:
        assert summary["status"] == "aborted"
        assert summary["error"]["message"] == (
            "step 'ready' interrupted: the operator answered no (terminal) to 'tube clear of the sphere?'"
        )
        assert "nudge" not in summary["steps"]


# ---------------------------------------------------------------------- pause and timeout_s
class PauseAt:
    """An observer asking for a pause when step ``step`` logs its ``n``-th value: a pause at a
    known point of the run, on any machine, with no wall-clock timing."""

    def __init__(self, control: RunControl, step: str, n: int) -> None:
        self.control, self.step, self.n, self.seen = control, step, n, 0

    @hookimpl
    def microalign_value_logged(self, run: Any, step: Any, value: Any) -> None:
        if step.id == self.step:
            self.seen += 1
            if self.seen == self.n:
                self.control.request_pause("test")


def paused_for(clock: FakeClock, control: RunControl, seconds: float) -> threading.Thread:
    """An operator who, once the run holds, lets ``seconds`` pass on the run's clock and resumes."""

    def operator() -> None:
        assert control.wait_for("paused") == "paused"
        clock.advance(seconds)
        control.resume("test")

    thread = threading.Thread(target=operator, name="operator")
    thread.start()
    return thread


@pytest.mark.parametrize("pause_s", [0.0, 10.0])
def test_time_paused_inside_a_step_does_not_count_against_its_timeout(tmp_path, plugins, pause_s) -> None:
    steps = """
  - id: equator_L
    use: focus
    timeout_s: 1.5
    with: {camera: cam_L, stage: focus_L, range_um: 30, max_frames: 8}
"""
    path = recipe(tmp_path, steps)
    slow = "cam_L: {use: sim.camera, with: {camera: L, frame_time_s: 0.1}}"  # 8 frames: 0.8 s of 1.5
    path.write_text(
        path.read_text().replace("cam_L: {use: sim.camera, with: {camera: L, fault: null}}", slow)
    )
    clock, control = FakeClock(), RunControl(poll_s=0.02)
    pauser = PauseAt(control, "equator_L", 3)
    plugins.pm.register(pauser, name="pause-at")
    try:
        operator = paused_for(clock, control, pause_s)
        summary, events = run(path, plugins, control=control, clock=clock)
        operator.join()
    finally:
        plugins.pm.unregister(name="pause-at")
    assert summary["status"] == "succeeded", summary["error"]
    (paused,) = of(events, "paused")
    assert paused["at"] == "in step 'equator_L'"
    (resumed,) = of(events, "resumed")
    assert resumed["paused_s"] == pause_s  # measured on the run's clock, exactly
    assert summary["control"]["paused_s"] == pause_s


def test_a_step_past_its_timeout_on_the_runs_clock_times_out(tmp_path, plugins) -> None:
    """The same step with frames of 0.5 s (8 frames: 4 s) against its timeout_s of 1.5, on a
    FakeClock: the deadline is the run clock's (no signal timer runs on a fake clock), seen at
    the first frame past it, and the step says so."""
    steps = """
  - id: equator_L
    use: focus
    timeout_s: 1.5
    with: {camera: cam_L, stage: focus_L, range_um: 30, max_frames: 8}
"""
    path = recipe(tmp_path, steps)
    slow = "cam_L: {use: sim.camera, with: {camera: L, frame_time_s: 0.5}}"
    path.write_text(
        path.read_text().replace("cam_L: {use: sim.camera, with: {camera: L, fault: null}}", slow)
    )
    clock = FakeClock()
    summary, events = run(path, plugins, clock=clock)
    assert summary["status"] == "failed"
    (finished,) = of(events, "step_finished")
    assert finished["status"] == "timeout", finished
    assert "1.5" in finished["error"] and "equator_L" in finished["error"], finished["error"]
    assert 1.5 < clock.monotonic() < 4.0  # stopped past the deadline, long before the search's end


def test_the_preflights_record_stays_in_the_logs_folder_and_a_killed_ones_is_removed(
    tmp_path, plugins
) -> None:
    """A pre-flight killed with SIGKILL left its folder in the system's temporary folder; it now
    lives in the logs folder, and the next pre-flight removes one whose process is gone."""
    logs = tmp_path / "logs"
    orphan = logs / ".preflight-999999999-abcd"  # no such process
    (orphan / "run").mkdir(parents=True)
    live = logs / f".preflight-{os.getppid()}-efgh"  # a process that runs: left alone
    live.mkdir()
    compiled = load_recipe(recipe(tmp_path, CONFIRM), plugins.registry, [])
    report = preflight(compiled, plugins, tmp_path, logs)
    assert [m["step"] for m in report.plan] == ["nudge", "back"]
    assert sorted(p.name for p in logs.iterdir()) == [live.name]
