"""The parts a run is composed of, each on its own: the failure policy's decision table, the
device set's stopping and closing whatever fails, the run state's references."""

from __future__ import annotations

import errno
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from microalign.engine import FakeClock
from microalign.engine._core.errors import (
    DeviceError,
    FitError,
    MicroalignError,
    RecipeError,
    RecordUnwritable,
    RunAborted,
    StepTimeout,
)
from microalign.engine._core.events import RunInfo
from microalign.engine._core.observers import Observers
from microalign.engine._recipe import expr
from microalign.engine._recipe.compiled import Compiled, CompiledStep
from microalign.engine._recipe.load import load_recipe
from microalign.engine._recipe.model import Retry
from microalign.engine._record.writer import RunRecord
from microalign.engine._run.control import RunControl
from microalign.engine._run.devices import DeviceSet
from microalign.engine._run.policy import StepFailed, StepPolicy, all_steps
from microalign.engine._run.state import RunState
from microalign.engine._run.supervisor import Suspension
from microalign.engine._run.watch import Suspend, Trip, Watcher

RECIPE = """
name: parts
devices:
  bench: {use: sim.bench}
  cam_L: {use: sim.camera, with: {camera: L}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
watch:
  - {id: camera_L, device: cam_L, frames: true}
steps:
  - {id: plain, use: message, with: {text: plain}}
  - id: retried
    use: message
    with: {text: retried}
    retry: {max: 2, delay_s: 0, on: [device_error]}
  - id: skipped
    use: message
    with: {text: skipped}
    on_error: skip
  - id: both
    use: message
    with: {text: both}
    retry: {max: 1, delay_s: 0}
    on_error: skip
"""


@pytest.fixture
def compiled(tmp_path: Path, plugins: Any) -> Compiled:
    path = tmp_path / "parts.yaml"
    path.write_text(RECIPE)
    return load_recipe(path, plugins.registry, [])


@pytest.fixture
def record(tmp_path: Path) -> Iterator[RunRecord]:
    (tmp_path / "run").mkdir()
    record = RunRecord(tmp_path / "run")
    yield record
    record.close()


def events(record: RunRecord) -> list[dict[str, Any]]:
    record.close()
    return [json.loads(line) for line in (record.dir / "events.jsonl").read_text().splitlines()]


def step(compiled: Compiled, step_id: str) -> CompiledStep:
    return next(s for s in all_steps(compiled.steps) if s.id == step_id)


@pytest.fixture
def policy(compiled: Compiled, record: RunRecord, plugins: Any) -> StepPolicy:
    """The policy of a run whose camera cam_L is watched for frames (the camera is a stand-in:
    a frames watch looks only at the error a step raised)."""
    return StepPolicy(
        RunControl(clock=FakeClock()),
        Watcher(compiled.watch, {"cam_L": object()}),
        record,
        Observers(plugins.pm),
        RunInfo("r", "parts", record.dir, True, 0.0),
        RunState(compiled, None),
        lambda event, level, message, fields: None,
    )


def stalled(device: str = "focus_L") -> DeviceError:
    return DeviceError(device, "move_to(1.0)", None, "stalled")


# (step, exception, attempt, decision): "retry" stands for the step's own retry:
DECISIONS: list[tuple[str, BaseException, int, str]] = [
    ("plain", stalled(), 1, "fail"),
    ("plain", FitError("two points"), 1, "fail"),
    ("retried", stalled(), 1, "retry"),
    ("retried", stalled(), 2, "retry"),
    ("retried", stalled(), 3, "fail"),  # max: 2 retries, the third attempt was the last
    ("retried", FitError("two points"), 1, "fail"),  # on: [device_error] only
    ("retried", StepTimeout("over"), 1, "fail"),  # a timeout is no error kind a retry names
    ("retried", RunAborted("ctl"), 1, "fail"),
    ("skipped", stalled(), 1, "skip"),
    ("skipped", StepTimeout("over"), 1, "skip"),
    ("skipped", MicroalignError("bad"), 1, "skip"),
    ("skipped", ValueError("plugin bug"), 1, "skip"),
    ("skipped", RunAborted("ctl"), 1, "fail"),  # an abort is never skipped
    ("skipped", KeyboardInterrupt(), 1, "fail"),
    ("skipped", RecordUnwritable("full"), 1, "fail"),  # nor a run that would go on unrecorded
    ("skipped", OSError(errno.ENOSPC, "No space left on device"), 1, "fail"),
    ("both", FitError("two points"), 1, "retry"),  # retry comes before skip
    ("both", FitError("two points"), 2, "skip"),  # retries spent: skipped
    ("both", KeyboardInterrupt(), 1, "fail"),
]


@pytest.mark.parametrize(("step_id", "exc", "attempt", "expected"), DECISIONS)
def test_the_policy_decides_retry_skip_or_fail(
    compiled, policy, step_id: str, exc: BaseException, attempt: int, expected: str
) -> None:
    s = step(compiled, step_id)
    decision = policy.decide(s, exc, attempt)
    if expected == "retry":
        assert isinstance(decision, Retry) and decision is s.retry
    else:
        assert decision == expected


def test_a_watch_that_holds_suspends_before_any_retry_or_skip(compiled, policy) -> None:
    p = policy
    (watch,) = compiled.watch
    trip = Trip(watch, "the camera delivered no frame")
    for step_id in ("plain", "retried", "both"):
        # unwound at a safe point inside the step
        assert p.decide(step(compiled, step_id), Suspend(trip), 1) == Suspension(trip, interrupted=True)
        # the watched camera's own error shows the watch
        no_frame = DeviceError("cam_L", "grab", None, "no frame delivered")
        decision = p.decide(step(compiled, step_id), no_frame, 1)
        assert isinstance(decision, Suspension) and decision.interrupted and decision.error is no_frame
        assert decision.trip.watch is watch
        assert decision.trip.reason == "the camera delivered no frame (no frame delivered)"
    # another device's error is no watch's: the step's own policy holds
    assert isinstance(p.decide(step(compiled, "retried"), stalled(), 1), Retry)


def test_a_failure_is_recorded_and_a_skipped_one_is_no_longer_the_runs(compiled, policy) -> None:
    p = policy
    state, s = p.state, step(compiled, "skipped")
    info = state.execution(s, ())
    p.skip(s, info, stalled(), 0.5)
    assert state.error is None and state.status["skipped"] == "failed (on_error: skip)"
    assert p.control.stats.skipped_on_error == [
        {
            "step": "skipped",
            "seq": 0,
            "error": "step 'skipped' (message): device 'focus_L': move_to(1.0): stalled",
        }
    ]
    s = step(compiled, "plain")
    info = state.execution(s, ())
    with pytest.raises(StepFailed):
        p.fail(s, info, stalled(), 0.25)
    assert state.error == {
        "kind": "DeviceError",
        "message": "step 'plain' (message): device 'focus_L': move_to(1.0): stalled",
        "step": "plain",
    }
    with pytest.raises(KeyboardInterrupt):  # an abort goes on unwinding as it came
        p.fail(s, info, KeyboardInterrupt(), 0.0)
    assert state.status["plain"] == "aborted"
    assert [(e["step"], e["status"], e["duration_s"]) for e in events(p.record)] == [
        ("skipped", "failed", 0.5),
        ("plain", "failed", 0.25),
        ("plain", "aborted", 0.0),
    ]


# ---------------------------------------------------------------------- the device set
class Dev:
    """A device that says when it is stopped and closed, and may fail to."""

    def __init__(self, name: str, calls: list[str], fails: str = "") -> None:
        self.name, self.calls, self.fails = name, calls, fails

    def stop(self) -> None:
        self.calls.append(f"{self.name}.stop")
        if self.fails == "stop":
            raise RuntimeError("jammed")

    def close(self) -> None:
        self.calls.append(f"{self.name}.close")
        if self.fails == "close":
            raise OSError("port gone")


def device_set(compiled: Compiled, record: RunRecord) -> DeviceSet:
    return DeviceSet(
        compiled,
        record,
        FakeClock(),
        record.dir,
        dry_run=True,
        emulate=False,
        limits={},
        plan=[],
        frames_kept=0,
    )


def test_the_device_set_stops_and_closes_every_device_whatever_fails(compiled, record) -> None:
    devices, calls = device_set(compiled, record), []
    devices.by_name.update(
        a=Dev("a", calls), b=Dev("b", calls, fails="stop"), c=Dev("c", calls, fails="close")
    )
    devices.backing["b"] = Dev("b-fake", calls)

    def unclosable() -> None:
        calls.append("emulator 1")
        raise OSError("pty busy")

    devices.closers.extend([unclosable, lambda: calls.append("emulator 2")])
    problems = devices.close()
    # the last opened first, then the fakes behind emulated devices, then the emulators
    assert calls == [
        "c.stop", "c.close", "b.stop", "b.close", "a.stop", "a.close",
        "b-fake.stop", "b-fake.close", "emulator 2", "emulator 1",
    ]  # fmt: skip
    assert problems == [
        "c.close(): OSError: port gone",
        "b.stop(): RuntimeError: jammed",
        "closing an emulator: OSError: pty busy",
    ]
    assert [(e["device"], e.get("backing", False)) for e in events(record)] == [
        ("c", False), ("b", False), ("a", False), ("b", True),
    ]  # fmt: skip


def test_a_record_that_fails_does_not_keep_a_device_from_stopping(compiled, record, monkeypatch) -> None:
    devices, calls = device_set(compiled, record), []
    devices.by_name.update(a=Dev("a", calls), b=Dev("b", calls))

    def broken(event: str, **fields: Any) -> None:
        raise ValueError("cannot encode")

    monkeypatch.setattr(devices.record, "event", broken)
    assert devices.close() == [
        "recording that b closed: ValueError: cannot encode",
        "recording that a closed: ValueError: cannot encode",
    ]
    assert calls == ["b.stop", "b.close", "a.stop", "a.close"]


# ---------------------------------------------------------------------- the run state
def test_a_reference_to_a_step_without_outputs_says_why(compiled) -> None:
    state = RunState(compiled, None)
    ref = expr.parse_template("${plain.text}")
    assert ref is not None
    with pytest.raises(RecipeError, match=r"\$\{plain.text\} has no value: step 'plain' has not run"):
        state.evaluate(ref, ("outputs", "x"))
    state.skipped("plain")
    with pytest.raises(RecipeError, match=r"step 'plain' skipped"):
        state.evaluate(ref, ("outputs", "x"))
    state.finished("plain", {"text": "hello"})
    assert state.evaluate(ref, ("outputs", "x")) == "hello"
    state.failed("plain", "timeout", {"kind": "StepTimeout", "message": "over", "step": "plain"})
    assert state.failure_skipped("plain")["message"] == "over"
    with pytest.raises(RecipeError, match=r"step 'plain' failed \(on_error: skip\)"):
        state.evaluate(ref, ("outputs", "x"))
    state.run_ended("aborted", "run aborted (ctl)")
    state.run_ended("RecipeError", "later")  # the first reason stays the run's
    assert state.error == {"kind": "aborted", "message": "run aborted (ctl)"}
