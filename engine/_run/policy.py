"""What becomes of a step that raised: the failure policy, one decision in one place.

A step attempt that raises is suspended (a ``watch:`` condition holds, or showed itself in the
device error), retried (``retry:``, for the error kinds it names, up to ``max`` times), skipped
(``on_error: skip``: the failure stays recorded and the run goes on without the step's outputs)
or fails the run, in that order of precedence (:meth:`StepPolicy.decide`). A suspension that
cannot clear fails its step whatever the step's ``retry:`` or ``on_error:`` say, as does an
abort. Each failure is recorded, each retry and skip is a control event and a tally in the
summary.
"""

from __future__ import annotations

import traceback
from collections.abc import Iterator
from typing import Literal, NoReturn, TypeAlias

from microalign.engine._core.errors import (
    NO_SPACE_ERRNOS,
    DeviceError,
    MeasurementError,
    MicroalignError,
    RecordUnwritable,
    RunAborted,
    StepTimeout,
    write_failure,
)
from microalign.engine._core.events import RunInfo, StepInfo, StepResult, StepStatus
from microalign.engine._core.observers import Observers
from microalign.engine._recipe.compiled import Compiled, CompiledRepeat, CompiledStep
from microalign.engine._recipe.model import Retry
from microalign.engine._record.writer import RunRecord
from microalign.engine._run.control import Notify, RunControl
from microalign.engine._run.state import RunState
from microalign.engine._run.supervisor import Suspension
from microalign.engine._run.watch import Suspend, Watcher

__all__ = ["Decision", "StepFailed", "StepPolicy", "all_steps", "refuse_unanswerable"]

Decision: TypeAlias = Suspension | Retry | Literal["skip", "fail"]
"""What becomes of a step attempt that raised (:meth:`StepPolicy.decide`): a suspension to wait
out, the step's ``retry:`` to run it again by, a skip, or the run's failure."""


class StepFailed(Exception):
    """Internal: a step failed; the error is already recorded."""


class StepPolicy:
    """One run's failure policy: decides what becomes of a step that raised, and records it."""

    def __init__(
        self,
        control: RunControl,
        watcher: Watcher,
        record: RunRecord,
        obs: Observers,
        info: RunInfo,
        state: RunState,
        notify: Notify,
    ) -> None:
        self.control = control
        """Why the run aborts, the retries' and skips' tallies, and the wait before a retry."""
        self.watcher = watcher
        self.record = record
        self.obs = obs
        self.info = info
        self.state = state
        """Where a failure becomes the run's error (and a skipped one stops being it)."""
        self.notify = notify
        """How a retry or a skip becomes a control event."""

    def decide(self, step: CompiledStep, exc: BaseException, attempt: int) -> Decision:
        """What becomes of ``step``'s attempt number ``attempt``, which raised ``exc``: a
        suspension when a watch holds (the step unwound at a safe point, or its device error is
        a watched camera's), a retry when ``retry:`` covers the error and allows another
        attempt, a skip under ``on_error: skip`` (never of an abort, nor of a record that
        cannot be written), else the run fails. A device that fails to answer the watch
        raises its error from here."""
        if isinstance(exc, Suspend):
            return Suspension(exc.trip, interrupted=True)
        trip = self.watcher.tripped(exc) if self.watcher and isinstance(exc, DeviceError) else None
        if trip is not None:
            return Suspension(trip, interrupted=True, error=exc)
        retry, kind = step.retry, _error_kind(exc)
        if retry is not None and attempt <= retry.max and kind is not None and kind in retry.on:
            return retry
        if step.on_error == "skip" and _skippable(exc):
            return "skip"
        return "fail"

    def retry(self, info: StepInfo, exc: BaseException, attempt: int, retry: Retry) -> None:
        """Tell of the step's retry after attempt number ``attempt``, then wait its ``delay_s`` on
        the run's clock, at safe points (a pause holds the wait, an abort ends it)."""
        self.control.stats.retries += 1
        self.state.retrying(info.id)
        self.notify(
            "step_retry",
            "warning",
            f"step {info.id!r} failed ({_error_kind(exc)}: {exc}); retry {attempt} of {retry.max} "
            f"in {retry.delay_s:g} s",
            {
                "step": info.id,
                "seq": info.seq,
                "attempt": attempt + 1,
                "of": retry.max + 1,
                "kind": _error_kind(exc),
                "error": str(exc),
                "delay_s": retry.delay_s,
            },
        )
        self.control.wait(retry.delay_s, f"before retrying step {info.id!r}")

    def skip(self, step: CompiledStep, info: StepInfo, exc: BaseException, duration: float) -> None:
        """``on_error: skip``: the failure is recorded, then no longer the run's; the run goes on
        without the step's outputs."""
        self.failed(step, info, exc, duration)
        error = self.state.failure_skipped(step.id)
        self.control.stats.skipped_on_error.append(
            {"step": step.id, "seq": info.seq, "error": error.get("message")}
        )
        self.notify(
            "step_error_skipped",
            "warning",
            f"step {step.id!r} failed and is skipped (on_error: skip); the run goes on: {error.get('message')}",
            {"step": step.id, "seq": info.seq, "error": error.get("message")},
        )

    def fail(self, step: CompiledStep, info: StepInfo, exc: BaseException, duration: float) -> NoReturn:
        """The step's failure recorded as the run's; an abort goes on unwinding as it came (the
        run ends aborted), anything else as :class:`StepFailed` (the run ends failed)."""
        self.failed(step, info, exc, duration)
        if isinstance(exc, (KeyboardInterrupt, RunAborted)):
            raise exc
        raise StepFailed from exc

    def failed(self, step: CompiledStep, info: StepInfo, exc: BaseException, duration: float) -> None:
        """Record a step's failure (the run's error is the step's)."""
        status: StepStatus = "failed"
        if isinstance(exc, (KeyboardInterrupt, RunAborted)):
            why = str(exc) if isinstance(exc, RunAborted) and str(exc) else self.control.abort_reason
            status = "aborted"
            message = f"step {step.id!r} interrupted: {why.removeprefix(f'step {step.id!r}: ')}"
        elif isinstance(exc, StepTimeout):
            status = "timeout"
            message = f"step {step.id!r} ran over its timeout_s={step.timeout_s}"
        elif isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS:
            message = f"step {step.id!r} ({step.kind.name}): {write_failure(exc)}"
        elif isinstance(exc, MicroalignError):
            text = str(exc)
            own = f"step {step.id!r}: "  # the context's own errors name the step already
            message = f"step {step.id!r} ({step.kind.name}): {text.removeprefix(own)}"
        else:
            message = (
                f"step {step.id!r} ({step.kind.name}): internal error in plugin "
                f"{step.kind.plugin!r}: {type(exc).__name__}: {exc}"
            )
        tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        self.state.failed(step.id, status, {"kind": type(exc).__name__, "message": message, "step": step.id})
        self.record.event(
            "step_finished",
            step=step.id,
            seq=info.seq,
            status=status,
            duration_s=round(duration, 6),
            error=message,
            traceback=tb,
        )
        self.obs.step_finished(self.info, info, StepResult(status, duration, {}, message))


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
