"""Running a compiled recipe: devices, steps in order, ``when``, ``repeat``, timeouts, signals.

However a run ends (success, a failing step, an exception inside a step, SIGINT or SIGTERM),
every device gets ``stop()`` then ``close()``, ``summary.json`` is written, observers get
``run_finished`` and ``events.jsonl`` ends with the final status.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from microalign.engine import expr
from microalign.engine.clock import Clock, RealClock
from microalign.engine.compiled import Compiled, CompiledRepeat, CompiledStep
from microalign.engine.context import StepContext, StepLogger
from microalign.engine.control import RunControl
from microalign.engine.diagnostics import Diagnostics, RecipeError
from microalign.engine.errors import (
    DeviceError,
    MicroalignError,
    PluginError,
    RecordUnwritable,
    RunAborted,
    write_failure,
)
from microalign.engine.located_errors import report_validation, validate_strict
from microalign.engine.observe import Observers
from microalign.engine.protocols import Camera
from microalign.engine.record import RunRecord, jsonable_object, new_run_dir
from microalign.engine.resume import Resume
from microalign.engine.run import RecordingOptions, RunInfo, RunStatus, StepInfo, StepResult
from microalign.engine.run_devices import RunDevices
from microalign.engine.run_policy import RunPolicy, StepFailed, refuse_unanswerable
from microalign.engine.signals import abort_on_sigterm, no_interrupts, step_alarm
from microalign.engine.values import LoggedValue
from microalign.engine.watch import Suspend, Watcher

__all__ = ["RunResult", "Runner"]


@dataclass
class RunResult:
    """How a run ended; ``summary`` is what ``summary.json`` holds."""

    run_dir: Path
    status: RunStatus
    summary: dict[str, Any] = field(default_factory=dict)


class Runner(RunDevices, RunPolicy):
    """Runs one compiled recipe once."""

    def __init__(
        self,
        compiled: Compiled,
        observers: Observers,
        *,
        dry_run: bool,
        logs_dir: Path,
        clock: Clock | None = None,
        recording: RecordingOptions | None = None,
        recipe_dir: Path | None = None,
        emulate: bool = False,
        resume: Resume | None = None,
        limits: Mapping[str, Any] | None = None,
        control: RunControl | None = None,
        plan_ahead: tuple[list[dict[str, Any]], list[int]] | None = None,
    ) -> None:
        self.c = compiled
        self.control = control or RunControl()
        """Pause, resume, abort and the operator's answers (the CLI's: Ctrl-C pauses)."""
        self.plan_ahead = plan_ahead
        """The pre-flight's moves and the seqs of its asking steps: what ``confirm`` shows."""
        self.asked: list[int] = []
        """Seqs of the step executions that asked the operator."""
        self.retried: dict[str, int] = {}
        self.watcher: Watcher | None = None
        self.current: StepInfo | None = None
        self.emulate = emulate and dry_run
        """Under a dry run, serial devices use their real drivers on emulators (``--emulate``)."""
        self.resume = resume
        self.limits = dict(limits or {})
        """Limits to check every commanded move against before the device moves (the pre-flight
        of a real run checks the real devices' limits on the simulated bench)."""
        self.plan: list[dict[str, Any]] = []
        """Every move the steps commanded: step, device, command, absolute target."""
        self.backing: dict[str, object] = {}
        """The fakes that emulators move (``--emulate``), by device name."""
        self.closers: list[Callable[[], None]] = []
        self.obs = observers
        self.dry_run = dry_run
        self.clock = clock or RealClock()
        self.recipe_dir = recipe_dir or Path.cwd()
        self.logs_dir = logs_dir
        self.recording = recording or RecordingOptions()
        self.outputs: dict[str, dict[str, Any]] = {}
        self.step_status: dict[str, str] = {}
        self.devices: dict[str, object] = {}
        self.emulators: dict[str, Any] = {}
        self.keep_frames = False
        self.frames_seen = 0
        self.resumed_from: str | None = None
        self.seq = 0
        self.aborted = False
        self.error: dict[str, Any] | None = None

    # ------------------------------------------------------------------ entry point
    def run(self) -> RunResult:
        name = self.c.recipe.name
        resume = self.resume
        refuse_unanswerable(self.c, self.dry_run, self.control)
        if resume is not None:
            run_id, run_dir = resume.run_id, resume.run_dir
        else:
            try:
                run_id, run_dir = new_run_dir(self.logs_dir, name, self.clock.wall(), self.recording.shared)
            except OSError as exc:
                raise MicroalignError(
                    f"cannot create a run folder under {self.logs_dir}: {exc.strerror or exc}"
                ) from None
        self.record = RunRecord(run_dir)
        specs = self.c.devices["fake" if self.dry_run else "real"]
        cameras = tuple(n for n, d in specs.items() if d.kind.provides(Camera))
        self.info = RunInfo(
            run_id, name, run_dir, self.dry_run, self.clock.wall(), self.recording, cameras, self.emulate
        )
        items = self.c.steps
        if resume is not None:
            self.info = replace(self.info, part=resume.part)
            items = self.c.steps[resume.skip :]
            self.outputs.update(resume.outputs)
            self.step_status.update(dict.fromkeys(resume.outputs, "ok"))
            self.seq = int(resume.previous.get("steps_executed", 0))
            self.frames_seen = resume.frames
            first = items[0] if items else None
            self.resumed_from = getattr(first, "id", None) or (f"item {resume.skip + 1}" if first else None)
            self.record.event(
                "run_resumed", part=resume.part, from_step=self.resumed_from, reused=sorted(resume.outputs)
            )
        else:
            src = self.c.source
            self.record.write_recipe(src.data, None if src.overrides else _read_text(src.file))
            self.record.event(
                "run_created",
                run_id=run_id,
                recipe=name,
                dry_run=self.dry_run,
                emulated=self.emulate,
                file=self.c.source.file,
                recipe_dir=str(self.recipe_dir.resolve()),
                started_wall=self.info.started_wall,
            )
        t0 = time.perf_counter()
        status: RunStatus = "failed"
        truth_initial: dict[str, Any] = {}
        started = False
        self.wire_control()
        with abort_on_sigterm(self.abort), self.control.signals():
            try:
                self.open_devices(specs)
                truth_initial = self.truth()
                self.info = replace(
                    self.info, devices=self.describe_devices(), calibration=self.c.calibration
                )
                self.keep_frames = self.recording.frames and self.obs.wants_frames
                if self.resume is not None and self.resume.state:
                    self.restore(self.resume.state)
                if self.c.watch:
                    self.watcher = Watcher(self.c.watch, self.devices)
                self.obs.run_started(self.info)
                started = True
                self.record.event("run_started")
                self.run_items(items, ())
                status = "succeeded"
            except (KeyboardInterrupt, RunAborted) as exc:
                status = "aborted"
                why = str(exc) if isinstance(exc, RunAborted) else self.control.abort_reason
                self.error = self.error or {"kind": "aborted", "message": why}
            except StepFailed:
                status = "failed"
            except MicroalignError as exc:
                status = "failed"
                self.error = self.error or {"kind": type(exc).__name__, "message": str(exc)}
            finally:
                with no_interrupts():
                    summary = self.finish(status, truth_initial, time.perf_counter() - t0, started)
        return RunResult(run_dir, summary["status"], summary)

    def cancelled(self) -> bool:
        """Whether the running step must stop (SIGTERM, ``ctl abort``, a second Ctrl-C)."""
        return self.aborted or self.control.aborting

    def abort(self) -> None:
        """Ask the running step to stop at its next ``check_cancelled()``."""
        self.aborted = True
        self.control.abort("SIGTERM")

    def wire_control(self) -> None:
        """Let the run's control record its events, report the run, and serve ``ctl``."""
        self.control.notify = self.control_event
        self.control.hold_state = self.device_state
        self.control.describe = lambda: {
            "run_id": self.info.run_id,
            "recipe": self.c.recipe.name,
            "run_dir": str(self.info.run_dir),
            "dry_run": self.dry_run,
            "step": None if self.current is None else self.current.id,
            "seq": None if self.current is None else self.current.seq,
            "steps_executed": self.seq,
        }
        self.server = None
        if self.control.serve:
            from microalign.engine.ctl import ControlServer

            server = ControlServer(self.info.run_dir, self.control.handle)
            try:
                server.start()
            except MicroalignError as exc:  # the run goes on; only ctl is missing
                self.record.event("warning", message=f"no control socket: {exc}")
                print(f"warning: no control socket: {exc}", file=sys.stderr)
            else:
                self.server = server
                self.record.event("control_socket", path=str(server.path))

    # ------------------------------------------------------------------ steps
    def run_items(self, items: tuple[CompiledStep | CompiledRepeat, ...], iteration: tuple[int, ...]) -> None:
        for item in items:
            if isinstance(item, CompiledRepeat):
                self.run_repeat(item, iteration)
            else:
                self.run_step(item, iteration)

    def condition(self, cond: expr.Template | bool | None, path: tuple[Any, ...]) -> bool:
        if cond is None or isinstance(cond, bool):
            return cond is not False
        value = self.evaluate(cond, path)
        if not isinstance(value, bool):
            raise self.located(path, f"condition gave {value!r}, not true or false")
        return value

    def run_repeat(self, loop: CompiledRepeat, iteration: tuple[int, ...]) -> None:
        if not self.condition(loop.when, (*loop.path, "when")):
            self.record.event("repeat_skipped", id=loop.id)
            return
        converged = False
        k = 0
        for k in range(1, loop.max + 1):
            self.record.event("iteration_started", id=loop.id, iteration=k)
            self.run_items(loop.body, (*iteration, k))
            if self.condition(loop.until, (*loop.path, "repeat", "until")):
                converged = True
                break
        self.record.event("repeat_finished", id=loop.id, iterations=k, converged=converged)
        if loop.id is not None:
            self.outputs[loop.id] = {"iterations": k, "converged": converged}
        if not converged:
            msg = f"repeat {loop.id or ''} reached max={loop.max} without its 'until' holding"
            self.record.event("warning", message=msg)
            if loop.fail_if_not_converged:
                self.error = {"kind": "MeasurementError", "message": msg}
                raise StepFailed

    def run_step(self, step: CompiledStep, iteration: tuple[int, ...]) -> None:
        info = StepInfo(step.id, step.kind.name, self.seq, iteration)
        self.seq += 1
        if step.when is not None and not self.condition(step.when, (*step.path, "when")):
            self.outputs.pop(step.id, None)
            self.step_status[step.id] = "skipped"
            self.record.event("step_skipped", step=step.id, seq=info.seq)
            self.obs.step_finished(self.info, info, StepResult("skipped", 0.0))
            return
        params = step.static_params if step.static_params is not None else self.params(step)
        self.current = info
        if not self.control.quiet:
            self.control.checkpoint(f"before step {step.id!r}", step=step.id, seq=info.seq)
        trip = self.watcher.tripped() if self.watcher else None
        if trip is not None:
            self.suspend(trip, step, info, interrupted=False)
        attempt = 1
        while True:
            t0 = time.perf_counter()
            try:
                result = self.attempt(step, info, params, attempt)
                break
            except Suspend as s:
                self.suspend(s.trip, step, info, interrupted=True)
                continue
            except BaseException as exc:
                duration = time.perf_counter() - t0
                trip = self.watcher.tripped(exc) if self.watcher and isinstance(exc, DeviceError) else None
                if trip is not None:
                    self.suspend(trip, step, info, interrupted=True, error=exc)
                    continue
                if self.retry_allowed(step, exc, attempt):
                    self.retry(step, info, exc, attempt)
                    attempt += 1
                    continue
                self.step_failed(step, info, exc, duration)
                if self.skip_failed(step, info, exc):
                    return
                if isinstance(exc, (KeyboardInterrupt, RunAborted)):
                    raise
                raise StepFailed from exc
        self.step_done(step, info, result, time.perf_counter() - t0)

    def attempt(self, step: CompiledStep, info: StepInfo, params: BaseModel, attempt: int) -> BaseModel:
        """Run the step once; its outputs, or the exception it raised."""
        asks = step.kind.asks_operator
        deadline = self.clock.monotonic() + step.timeout_s if step.timeout_s else None
        ctx = StepContext(
            info,
            self.devices,
            self.clock,
            StepLogger(lambda v: self.logged(info, v)),
            self.recipe_dir,
            self.c.calibration,
            deadline,
            self.cancelled,
            self.info.run_dir,
            (lambda camera, frame: self.frame_grabbed(info, camera, frame)) if self.keep_frames else None,
            lambda device, command, target: self.moved(info, device, command, target),
            checkpoint=lambda: self.safe_point(info),
            ask=(lambda question, details: self.ask(info, question, details)) if asks else None,
            upcoming=(lambda: self.upcoming(info)) if asks else None,
        )
        self.check_record()  # a write that failed after the last step (its step_finished, a frame)
        extra = {"attempt": attempt} if attempt > 1 else {}
        self.record.event(
            "step_started",
            step=step.id,
            use=step.kind.name,
            seq=info.seq,
            iteration=list(info.iteration),
            **extra,
        )
        self.obs.step_started(self.info, info)
        if step.timeout_s:
            with step_alarm(step.timeout_s, step.id):
                result = step.kind.run(ctx, params)
        else:
            result = step.kind.run(ctx, params)
        self.check_record()
        if not isinstance(result, step.kind.outputs):
            raise PluginError(
                f"step type {step.kind.name!r} ({step.kind.plugin}) returned "
                f"{type(result).__name__}, not its Outputs model {step.kind.outputs.__name__}"
            )
        return result

    def check_record(self) -> None:
        """RecordUnwritable once the record, or an observer keeping files in it (frames, the
        recording), has found the disk full: the run stops rather than go on unrecorded."""
        failed = self.record.unwritten or self.obs.unwritable
        if failed is not None:
            raise RecordUnwritable(f"the run record: {write_failure(failed)}; the run stops")

    def step_done(self, step: CompiledStep, info: StepInfo, result: BaseModel, duration: float) -> None:
        outputs = result.model_dump()
        self.outputs[step.id] = outputs
        self.step_status[step.id] = "ok"
        self.record.event(
            "step_finished",
            step=step.id,
            seq=info.seq,
            status="ok",
            duration_s=duration,
            outputs=outputs,
            state=self.device_state(),
        )
        self.obs.step_finished(self.info, info, StepResult("ok", duration, outputs))

    def logged(self, info: StepInfo, value: LoggedValue) -> None:
        self.record.event("value", step=info.id, seq=info.seq, kind=type(value).__name__, value=_brief(value))
        self.obs.value_logged(self.info, info, value)

    # ------------------------------------------------------------------ references
    def located(self, path: tuple[Any, ...], message: str) -> RecipeError:
        return self.c.source.error(path, message)

    def lookup(self, ref: expr.Ref) -> Any:
        head, rest = ref.path[0], ref.path[1:]
        if head == "vars":
            value: Any = self.c.recipe.vars
        elif head in self.outputs:
            value = self.outputs[head]
        else:
            why = self.step_status.get(str(head), "has not run")
            raise expr.ExprError(f"${{{ref.text}}} has no value: step {head!r} {why}", ref.offset)
        for part in rest:
            try:
                value = value[part]
            except (KeyError, IndexError, TypeError):
                raise expr.ExprError(f"${{{ref.text}}}: no element {part!r}", ref.offset) from None
        return value

    def evaluate(self, t: expr.Template, path: tuple[Any, ...]) -> Any:
        try:
            return expr.render(t, self.lookup)
        except expr.ExprError as exc:
            raise self.located(path, exc.message) from None

    def params(self, step: CompiledStep) -> BaseModel:
        base = (*step.path, "with")
        resolved = expr.substitute(step.with_, base, self.evaluate)
        try:
            return validate_strict(step.kind.params, resolved)
        except ValidationError as exc:
            diag = Diagnostics()
            report_validation(
                exc,
                resolved,
                base,
                self.c.source,
                diag,
                what=f"step {step.id!r} ({step.kind.name}), references resolved",
            )
            raise RecipeError.many(diag.problems) from None

    # ------------------------------------------------------------------ the end
    def finish(
        self, status: RunStatus, truth_initial: dict[str, Any], duration: float, started: bool
    ) -> dict[str, Any]:
        problems = self.stop_devices()  # first, whatever else fails: nothing may keep a device moving
        reports = self.device_reports()
        if self.server is not None:
            self.server.close()
            self.server = None
        if problems:
            self.record.event("warning", message="stopping devices: " + "; ".join(problems))
        outputs: dict[str, Any] = {}
        for name, value in self.c.outputs.items():
            try:
                outputs[name] = (
                    self.evaluate(value, ("outputs", name)) if isinstance(value, expr.Template) else value
                )
            except RecipeError as exc:
                outputs[name] = None
                if status == "succeeded":
                    self.record.event("warning", message=str(exc))
        truth_final = self.truth()
        summary: dict[str, Any] = {
            "run_id": self.info.run_id,
            "recipe": self.c.recipe.name,
            "recipe_file": self.c.source.file,
            "recipe_dir": str(self.recipe_dir.resolve()),
            "run_dir": str(self.info.run_dir),
            "status": status,
            "dry_run": self.dry_run,
            "emulated": self.emulate,
            "started_wall": self.info.started_wall,
            "duration_s": round(duration, 6),
            "steps_executed": self.seq,
            "outputs": outputs,
            "steps": self.outputs,
            "error": self.error,
            "device_problems": problems,
            "control": self.control.stats.as_dict() | {"retried_steps": dict(self.retried)},
        }
        if self.resume is not None:
            before = self.resume.previous
            for key in ("recipe_file", "recipe_dir"):
                summary[key] = before.get(key, summary[key])
            summary["started_wall"] = before.get("started_wall", summary["started_wall"])
            summary["control"] = _add_control(before.get("control"), summary["control"])
            summary["duration_s"] = round(float(before.get("duration_s") or 0.0) + duration, 6)
            summary["resumed"] = [
                *(before.get("resumed") or []),
                {
                    "part": self.resume.part,
                    "after": before.get("status"),
                    "from_step": self.resumed_from,
                    "reused_steps": len(self.resume.outputs),
                    "duration_s": round(duration, 6),
                },
            ]
        if reports:
            summary["device_reports"] = reports
        if truth_initial or truth_final:
            summary["truth"] = _merge_truth(truth_initial, truth_final)
        summary = jsonable_object(summary)
        if self.record.unwritten is not None or self.obs.unwritable is not None:
            self.record.release_reserve()  # the room kept for this: the events waiting, the summary
        written = True
        try:
            self.record.write_summary(summary)
        except RecordUnwritable as exc:
            written = False
            summary["record_error"] = f"{exc}; once there is room, `microalign repair {self.info.run_dir}`"
        if started:
            unwritable = self.obs.unwritable
            self.obs.run_finished(self.info, summary)
            if self.obs.unwritable is not unwritable and self.obs.unwritable is not None:
                # an observer's files (the frames, the recording) could not all be written
                summary["record_error"] = (
                    f"the run record is incomplete: {write_failure(self.obs.unwritable)}"
                )
        self.record.event(
            "run_finished",
            status=status,
            error=self.error,
            **({} if written else {"summary_written": False}),
            **({"record_error": summary["record_error"]} if summary.get("record_error") else {}),
        )
        self.record.close()
        lost = self.record.lost()
        if lost is not None and "record_error" not in summary:
            summary["record_error"] = f"the run record is incomplete: {lost}"
        return summary


def _add_control(before: Any, now: dict[str, Any]) -> dict[str, Any]:
    """A resumed run's control tallies: the earlier parts' and this part's together."""
    if not isinstance(before, dict):
        return now
    out = dict(now)
    for key, value in now.items():
        old = before.get(key)
        if isinstance(value, (int, float)) and isinstance(old, (int, float)):
            out[key] = round(old + value, 3)
        elif isinstance(value, list) and isinstance(old, list):
            out[key] = [*old, *value]
        elif isinstance(value, dict) and isinstance(old, dict):
            out[key] = {k: old.get(k, 0) + value.get(k, 0) for k in {*old, *value}}
    return out


def _read_text(path: str) -> str | None:
    try:
        return Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return None


def _merge_truth(initial: dict[str, Any], final: dict[str, Any]) -> dict[str, Any]:
    """Flatten the devices' truth: with one simulated world (the usual case) its keys are the
    truth; the world reports its own initial and final state."""
    merged = final or initial
    if len(merged) == 1:
        return dict(next(iter(merged.values())))
    return merged


def _brief(value: LoggedValue) -> dict[str, Any]:
    """What events.jsonl keeps of a logged value: everything but pixel data."""
    out: dict[str, Any] = {}
    for name in value.__dataclass_fields__:
        v = getattr(value, name)
        if name == "image":
            out["shape"] = list(getattr(v, "shape", ()))
            out["dtype"] = str(getattr(v, "dtype", type(v).__name__))
        else:
            out[name] = v
    return out
