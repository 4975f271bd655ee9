"""Supervising a run between and inside its steps: the safe points (before every step, at every
``check_cancelled()`` inside one), where a pause holds and an abort is seen; ``watch:``
suspensions (motion stopped, the condition waited out on the run's clock); the operator's
answers (``confirm``) and the pre-flight's moves shown with them; and the control events that
say so, each one in ``events.jsonl`` and a line for the observers.

The state machine of pause, resume and abort is :class:`~microalign.engine._run.control.RunControl`;
the supervisor is what a run puts around it. What becomes of a step that fails is the failure
policy's (:mod:`microalign.engine._run.policy`): a suspension that cannot clear is handed back
to it as :class:`SuspensionFailed`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from microalign.engine._core.clock import Clock
from microalign.engine._core.context import Answer
from microalign.engine._core.errors import MicroalignError
from microalign.engine._core.events import ControlEvent, RunInfo, StepInfo
from microalign.engine._core.observers import Observers
from microalign.engine._record.writer import RunRecord, jsonable
from microalign.engine._run.control import RunControl
from microalign.engine._run.devices import DeviceSet
from microalign.engine._run.state import RunState
from microalign.engine._run.watch import Suspend, Trip, Watcher
from microalign.engine._run.watch import describe as describe_watch

__all__ = ["Supervisor", "Suspension", "SuspensionFailed"]


@dataclass(frozen=True)
class Suspension:
    """A watch condition that holds around a step: the run waits it out, then (re)runs the step."""

    trip: Trip
    interrupted: bool
    """Whether it stopped the step (which then runs again) rather than held it before it started."""
    error: BaseException | None = None
    """The step's device error that showed it (a camera that delivered no frame), if one did."""


class SuspensionFailed(Exception):
    """A suspension that ends its step: the watch did not clear within its ``timeout_s``, tripped
    more than its ``max_trips``, or the run was aborted meanwhile. ``error`` says which;
    ``held_s`` is how long it held, on the run's clock (the failed step's duration)."""

    def __init__(self, error: MicroalignError | KeyboardInterrupt, held_s: float) -> None:
        super().__init__(str(error))
        self.error = error
        self.held_s = held_s


class Supervisor:
    """One run's safe points, suspensions, questions to the operator and control events. Made
    once the devices are open: it stops their motion and records their state with a pause."""

    def __init__(
        self,
        control: RunControl,
        watcher: Watcher,
        devices: DeviceSet,
        record: RunRecord,
        obs: Observers,
        info: RunInfo,
        state: RunState,
        clock: Clock,
        *,
        dry_run: bool,
        plan_ahead: tuple[list[dict[str, Any]], list[int]] | None,
        asked: list[int],
    ) -> None:
        self.control = control
        self.watcher = watcher
        self.devices = devices
        self.record = record
        self.obs = obs
        self.info = info
        self.state = state
        """Where the step running now is read, for every control event."""
        self.clock = clock
        """The run's clock: a suspension's timeout and its duration are measured on it."""
        self.dry_run = dry_run
        """A dry run answers every question yes ("dry run")."""
        self.plan_ahead = plan_ahead
        """The pre-flight's moves and the seqs of its asking steps: what ``confirm`` shows."""
        self.asked = asked
        """Seqs of the step executions that asked the operator, appended as they ask (the
        caller's list: the pre-flight reads it once the run is over)."""
        # the control's pauses are this run's events, and a pause records where the devices hold
        control.notify = self.control_event
        control.hold_state = devices.state

    def cancelled(self) -> bool:
        """Whether the running step must stop (SIGTERM, ``ctl abort``, a second Ctrl-C)."""
        return self.control.aborting

    def before_step(self, info: StepInfo) -> Suspension | None:
        """The safe point before a step: hold while paused; the watch that holds now, if one does
        (the step waits for it to clear before it starts)."""
        if not self.control.quiet:
            self.control.checkpoint(f"before step {info.id!r}", step=info.id, seq=info.seq)
        trip = self.watcher.tripped() if self.watcher else None
        return None if trip is None else Suspension(trip, interrupted=False)

    def safe_point(self, info: StepInfo) -> None:
        """Inside a step (``check_cancelled()``): hold while paused; unwind the step (``Suspend``)
        if a watch holds."""
        if not self.control.quiet:
            self.control.checkpoint(f"in step {info.id!r}", step=info.id, seq=info.seq)
        if self.watcher:
            trip = self.watcher.tripped()
            if trip is not None:
                raise Suspend(trip)

    def suspend(self, info: StepInfo, suspension: Suspension) -> None:
        """Stop motion and wait, at safe points of the run's clock, until the watch clears;
        :class:`SuspensionFailed` if it does not within its timeout or has tripped too often."""
        trip, watcher = suspension.trip, self.watcher
        w = trip.watch
        stats = self.control.stats
        stats.suspensions += 1
        count = watcher.trips[w.name] = watcher.trips.get(w.name, 0) + 1
        stopped = self.devices.stop_motion()
        what = f"in step {info.id!r}" if suspension.interrupted else f"before step {info.id!r}"
        fields = {
            **describe_watch(w),
            "step": info.id,
            "seq": info.seq,
            "reason": trip.reason,
            "interrupted": suspension.interrupted,
            "trip": count,
            "stopped": stopped,
        }
        if suspension.error is not None:
            fields["error"] = str(suspension.error)
        self.control_event(
            "suspended",
            "warning",
            f"suspended {what}: watch {w.name!r}: {trip.reason}; motion stopped; waiting for it to "
            f"clear (timeout {w.spec.timeout_s:g} s)",
            fields,
        )
        t0 = self.clock.monotonic()
        try:
            if count > w.spec.max_trips:
                raise MicroalignError(
                    f"watch {w.name!r} tripped {count} times, more than its max_trips={w.spec.max_trips}: {trip.reason}"
                )
            while not watcher.cleared(trip):
                if self.clock.monotonic() - t0 > w.spec.timeout_s:
                    raise MicroalignError(
                        f"watch {w.name!r} still tripped after its timeout_s={w.spec.timeout_s:g}: "
                        f"{watcher.holds(w) or trip.reason}"
                    )
                self.control.wait(w.spec.poll_s, f"suspended {what}")
        except (MicroalignError, KeyboardInterrupt) as exc:
            held = self.clock.monotonic() - t0
            stats.suspended_s += held
            raise SuspensionFailed(exc, held) from exc
        held = self.clock.monotonic() - t0
        stats.suspended_s += held
        again = "running it again" if suspension.interrupted else "starting it"
        self.control_event(
            "suspension_cleared",
            "info",
            f"watch {w.name!r} cleared after {held:.2f} s: {again} (step {info.id!r})",
            {"watch": w.name, "step": info.id, "seq": info.seq, "suspended_s": held},
        )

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
        self.obs.control_event(
            self.info, ControlEvent(event, level, message, jsonable(fields), self.state.current)
        )
