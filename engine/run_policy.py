"""The runner's failure policy and run control: a step's failure recorded, retried
(``retry:``) or skipped (``on_error: skip``); pauses at safe points; suspensions on a ``watch:``
condition (motion stopped, the condition waited out, the step run again); the operator's
answers; every one of them an event, a line for the observers and a tally in the summary.
Mixed into :class:`~microalign.engine.runner.Runner`.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Iterator
from typing import Any

from microalign.engine.compiled import Compiled, CompiledRepeat, CompiledStep
from microalign.engine.context import Answer
from microalign.engine.control import RunControl
from microalign.engine.diagnostics import RecipeError
from microalign.engine.errors import (
    NO_SPACE_ERRNOS,
    DeviceError,
    MeasurementError,
    MicroalignError,
    RecordUnwritable,
    RunAborted,
    StepTimeout,
    write_failure,
)
from microalign.engine.observe import Observers
from microalign.engine.protocols import FocusStage, GroundTruth, Manipulator, Platform
from microalign.engine.record import RunRecord, jsonable
from microalign.engine.run import ControlEvent, RunInfo, StepInfo, StepResult
from microalign.engine.watch import Suspend, Trip, Watcher
from microalign.engine.watch import describe as describe_watch

__all__ = ["RunPolicy", "StepFailed", "all_steps", "refuse_unanswerable"]


class StepFailed(Exception):
    """Internal: a step failed; the error is already recorded."""


class RunPolicy:
    """Failure policy and run control of a run (a mixin of the Runner, which sets these)."""

    c: Compiled
    obs: Observers
    record: RunRecord
    info: RunInfo
    control: RunControl
    watcher: Watcher | None
    current: StepInfo | None
    devices: dict[str, object]
    dry_run: bool
    error: dict[str, Any] | None
    step_status: dict[str, str]
    outputs: dict[str, dict[str, Any]]
    retried: dict[str, int]
    asked: list[int]
    plan_ahead: tuple[list[dict[str, Any]], list[int]] | None

    def step_failed(self, step: CompiledStep, info: StepInfo, exc: BaseException, duration: float) -> None:
        """Record a step's failure (the run's error is the step's)."""
        status = "failed"
        if isinstance(exc, (KeyboardInterrupt, RunAborted)):
            why = str(exc) if isinstance(exc, RunAborted) and str(exc) else self.control.abort_reason
            status, message = (
                "aborted",
                f"step {step.id!r} interrupted: {why.removeprefix(f'step {step.id!r}: ')}",
            )
        elif isinstance(exc, StepTimeout):
            status, message = "timeout", f"step {step.id!r} ran over its timeout_s={step.timeout_s}"
        elif isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS:
            message = f"step {step.id!r} ({step.kind.name}): {write_failure(exc)}"
        elif isinstance(exc, (DeviceError, MeasurementError, RecipeError, MicroalignError)):
            text = str(exc)
            own = f"step {step.id!r}: "  # the context's own errors name the step already
            message = f"step {step.id!r} ({step.kind.name}): {text.removeprefix(own)}"
        else:
            message = (
                f"step {step.id!r} ({step.kind.name}): internal error in plugin "
                f"{step.kind.plugin!r}: {type(exc).__name__}: {exc}"
            )
        tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        self.step_status[step.id] = status
        self.error = {"kind": type(exc).__name__, "message": message, "step": step.id}
        self.record.event(
            "step_finished",
            step=step.id,
            seq=info.seq,
            status=status,
            duration_s=round(duration, 6),
            error=message,
            traceback=tb,
        )
        self.obs.step_finished(self.info, info, StepResult(status, duration, {}, message))  # type: ignore[arg-type]

    # ------------------------------------------------------------------ failure policy
    def retry_allowed(self, step: CompiledStep, exc: BaseException, attempt: int) -> bool:
        retry = step.retry
        if retry is None or attempt > retry.max:
            return False
        kind = _error_kind(exc)
        return kind is not None and kind in retry.on

    def retry(self, step: CompiledStep, info: StepInfo, exc: BaseException, attempt: int) -> None:
        retry = step.retry
        if retry is None:
            return
        self.control.stats.retries += 1
        self.retried[step.id] = self.retried.get(step.id, 0) + 1
        self.control_event(
            "step_retry",
            "warning",
            f"step {step.id!r} failed ({_error_kind(exc)}: {exc}); retry {attempt} of {retry.max} "
            f"in {retry.delay_s:g} s",
            {
                "step": step.id,
                "seq": info.seq,
                "attempt": attempt + 1,
                "of": retry.max + 1,
                "kind": _error_kind(exc),
                "error": str(exc),
                "delay_s": retry.delay_s,
            },
        )
        self.control.wait(retry.delay_s, f"before retrying step {step.id!r}")

    def skip_failed(self, step: CompiledStep, info: StepInfo, exc: BaseException) -> bool:
        """``on_error: skip`` (for a failure or a timeout, never an abort): the failure stays
        recorded and the run goes on without the step's outputs. Whether it was skipped."""
        if step.on_error != "skip" or self.error is None or not _skippable(exc):
            return False
        error = self.error or {}
        self.error = None
        self.step_status[step.id] = "failed (on_error: skip)"
        self.outputs.pop(step.id, None)
        self.control.stats.skipped_on_error.append(
            {"step": step.id, "seq": info.seq, "error": error.get("message")}
        )
        self.control_event(
            "step_error_skipped",
            "warning",
            f"step {step.id!r} failed and is skipped (on_error: skip); the run goes on: {error.get('message')}",
            {"step": step.id, "seq": info.seq, "error": error.get("message")},
        )
        return True

    # ------------------------------------------------------------------ run control
    def safe_point(self, info: StepInfo) -> None:
        """Inside a step (``check_cancelled()``): hold while paused; suspend on a watch."""
        if not self.control.quiet:
            self.control.checkpoint(f"in step {info.id!r}", step=info.id, seq=info.seq)
        if self.watcher:
            trip = self.watcher.tripped()
            if trip is not None:
                raise Suspend(trip)

    def suspend(
        self,
        trip: Trip,
        step: CompiledStep,
        info: StepInfo,
        *,
        interrupted: bool,
        error: BaseException | None = None,
    ) -> None:
        """A watch tripped: stop motion, wait until it clears, then (re)run the step; fail the
        run if it does not clear within its timeout or trips too often."""
        w, watcher = trip.watch, self.watcher
        if watcher is None:
            return
        stats = self.control.stats
        stats.suspensions += 1
        count = watcher.trips[w.name] = watcher.trips.get(w.name, 0) + 1
        stopped = self.stop_motion()
        what = f"in step {step.id!r}" if interrupted else f"before step {step.id!r}"
        fields = {
            **describe_watch(w),
            "step": step.id,
            "seq": info.seq,
            "reason": trip.reason,
            "interrupted": interrupted,
            "trip": count,
            "stopped": stopped,
        }
        if error is not None:
            fields["error"] = str(error)
        self.control_event(
            "suspended",
            "warning",
            f"suspended {what}: watch {w.name!r}: {trip.reason}; motion stopped; waiting for it to "
            f"clear (timeout {w.spec.timeout_s:g} s)",
            fields,
        )
        t0 = time.monotonic()
        try:
            if count > w.spec.max_trips:
                raise MicroalignError(
                    f"watch {w.name!r} tripped {count} times, more than its max_trips={w.spec.max_trips}: {trip.reason}"
                )
            while not watcher.cleared(trip):
                if time.monotonic() - t0 > w.spec.timeout_s:
                    raise MicroalignError(
                        f"watch {w.name!r} still tripped after its timeout_s={w.spec.timeout_s:g}: "
                        f"{watcher.holds(w) or trip.reason}"
                    )
                self.control.wait(w.spec.poll_s, f"suspended {what}")
        except (MicroalignError, KeyboardInterrupt) as exc:
            stats.suspended_s += time.monotonic() - t0
            self.step_failed(step, info, exc, time.monotonic() - t0)
            if isinstance(exc, (KeyboardInterrupt, RunAborted)):
                raise
            raise StepFailed from exc
        held = time.monotonic() - t0
        stats.suspended_s += held
        again = "running it again" if interrupted else "starting it"
        self.control_event(
            "suspension_cleared",
            "info",
            f"watch {w.name!r} cleared after {held:.2f} s: {again} (step {step.id!r})",
            {"watch": w.name, "step": step.id, "seq": info.seq, "suspended_s": held},
        )

    def stop_motion(self) -> list[str]:
        """``stop()`` every moving device (a suspension); failures become warnings."""
        stopped: list[str] = []
        for name, dev in self.devices.items():
            if isinstance(dev, (Manipulator, Platform, FocusStage)) and not isinstance(dev, GroundTruth):
                try:
                    dev.stop()
                    stopped.append(name)
                except Exception as exc:  # a suspension must go on to wait, not fail on this
                    self.record.event("warning", message=f"{name}.stop(): {type(exc).__name__}: {exc}")
        return stopped

    def ask(self, info: StepInfo, question: str, details: list[str]) -> Answer:
        """A step asks the operator (``confirm``); the answer and who gave it are recorded."""
        self.asked.append(info.seq)
        yes, by = self.control.ask(question, details, dry_run=self.dry_run)
        self.control_event(
            "confirmed" if yes else "declined",
            "info" if yes else "warning",
            f"step {info.id!r}: {question} {'yes' if yes else 'no'} ({by})",
            {"step": info.id, "seq": info.seq, "question": question, "answer": yes, "by": by},
        )
        return Answer(yes, by)

    def upcoming(self, info: StepInfo) -> list[dict[str, Any]] | None:
        """The pre-flight's moves between this step and the next one that asks (None: no plan)."""
        if self.plan_ahead is None:
            return None
        plan, asked = self.plan_ahead
        here = next((s for s in asked if s >= info.seq), info.seq)
        end = next((s for s in asked if s > here), None)
        return [m for m in plan if m["seq"] > here and (end is None or m["seq"] < end)]

    def control_event(self, event: str, level: str, message: str, fields: dict[str, Any]) -> None:
        """A pause, retry, suspension or answer: in events.jsonl, then to the observers (the
        console's line, Rerun's /log)."""
        self.record.event(event, message=message, **fields)
        self.obs.control_event(self.info, ControlEvent(event, level, message, jsonable(fields), self.current))


def refuse_unanswerable(compiled: Compiled, dry_run: bool, control: RunControl) -> None:
    """A real run with a step that asks the operator needs a terminal or ``--yes``: refused
    before anything opens."""
    if dry_run or control.assume_yes or control.terminal is not None:
        return
    asking = next((s for s in all_steps(compiled.steps) if s.kind.asks_operator), None)
    if asking is not None:
        line = compiled.source.where(asking.path).line
        raise MicroalignError(
            f"{compiled.source.file}:{line}: step {asking.id!r} ({asking.kind.name}) asks the operator, and "
            "there is no terminal to answer: run it from a terminal, or give --yes to answer yes "
            "(no device was opened)"
        )


def all_steps(items: tuple[CompiledStep | CompiledRepeat, ...]) -> Iterator[CompiledStep]:
    """Every step of a step list, those inside ``repeat`` bodies too, in order."""
    for item in items:
        if isinstance(item, CompiledRepeat):
            yield from all_steps(item.body)
        else:
            yield item


def _error_kind(exc: BaseException) -> str | None:
    """How a retry names an error: device_error, measurement_error, or None (not retried)."""
    if isinstance(exc, DeviceError):
        return "device_error"
    if isinstance(exc, MeasurementError):
        return "measurement_error"
    return None


def _skippable(exc: BaseException) -> bool:
    """``on_error: skip`` covers failures and timeouts, never an abort nor a record that cannot be
    written (a run that goes on unrecorded is worse than one that stops)."""
    if isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS:
        return False
    return not isinstance(exc, (KeyboardInterrupt, RunAborted, RecordUnwritable))
