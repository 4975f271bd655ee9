"""Running a compiled recipe: the run's lifecycle, and its steps in order.

The :class:`Runner` makes the run's record, tells what the run is, serves its control socket,
handles its signals, and writes its summary. It composes the run from parts with one job each,
made once the record exists: the run's progress (:class:`RunState`), its devices
(:class:`DeviceSet`), and, once those are open, the supervisor of its safe points
(:class:`Supervisor`), its failure policy (:class:`StepPolicy`) and the :class:`Sequencer` that
runs the steps with them: ``when``, ``repeat``, each step's attempts under its ``timeout_s``.

However a run ends (success, a failing step, an exception inside a step, SIGINT or SIGTERM),
every device gets ``stop()`` then ``close()``, ``summary.json`` is written, observers get
``run_finished`` and ``events.jsonl`` ends with the final status.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ValidationError

from microalign.engine._core.clock import Clock, RealClock
from microalign.engine._core.context import StepContext, StepLogger
from microalign.engine._core.errors import (
    Diagnostics,
    MicroalignError,
    PluginError,
    RecipeError,
    RecordUnwritable,
    RunAborted,
    write_failure,
)
from microalign.engine._core.events import RecordOptions, RunInfo, RunStatus, StepInfo, StepResult
from microalign.engine._core.observers import Observers
from microalign.engine._recipe import expr
from microalign.engine._recipe.compiled import Compiled, CompiledRepeat, CompiledStep
from microalign.engine._recipe.located import report_validation, validate_strict
from microalign.engine._recipe.model import Retry
from microalign.engine._record.writer import RunRecord, jsonable_object, new_run_dir
from microalign.engine._run.control import RunControl, SigintPauses, answer
from microalign.engine._run.devices import DeviceSet
from microalign.engine._run.policy import StepFailed, StepPolicy, refuse_unanswerable
from microalign.engine._run.resume import Resume
from microalign.engine._run.signals import abort_on_sigterm, no_interrupts, step_alarm
from microalign.engine._run.state import RunState
from microalign.engine._run.supervisor import Supervisor, Suspension, SuspensionFailed
from microalign.engine._run.watch import Watcher
from microalign.engine.protocols import Camera, Frame
from microalign.engine.values import LoggedValue

if TYPE_CHECKING:
    from microalign.engine._core.ctl import ControlServer

__all__ = ["RunResult", "Runner", "Sequencer"]


@dataclass
class RunResult:
    """How a run ended; ``summary`` is what ``summary.json`` holds."""

    run_dir: Path
    status: RunStatus
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _Run:
    """One run's parts that exist from its record's creation to its summary (the devices may
    never open): what the end of the run reads, however the run ends."""

    record: RunRecord
    info: RunInfo
    """The run as its record began it (the observers are told it with its devices, once open)."""
    items: tuple[CompiledStep | CompiledRepeat, ...]
    """What this run runs: the recipe's items (a resumed run: from the first that did not finish)."""
    resumed_from: str | None
    """Where a resumed run goes on: the first step it runs (``item N`` if it has no id)."""
    state: RunState
    devices: DeviceSet
    server: ControlServer | None
    t0: float
    """``time.perf_counter()`` as the run began: its duration counts from here."""


class Runner:
    """Runs one compiled recipe once."""

    def __init__(
        self,
        compiled: Compiled,
        observers: Observers,
        *,
        dry_run: bool,
        logs_dir: Path,
        clock: Clock | None = None,
        record: RecordOptions | None = None,
        options: Mapping[str, Mapping[str, Any]] | None = None,
        scratch: bool = False,
        recipe_dir: Path | None = None,
        emulate: bool = False,
        resume: Resume | None = None,
        limits: Mapping[str, Any] | None = None,
        control: RunControl | None = None,
        plan_ahead: tuple[list[dict[str, Any]], list[int]] | None = None,
    ) -> None:
        self.compiled = compiled
        self.obs = observers
        self.dry_run = dry_run
        self.emulate = emulate and dry_run
        """Under a dry run, serial devices use their real drivers on emulators (``--emulate``)."""
        self.logs_dir = logs_dir
        self.clock = clock or RealClock()
        self.control = control or RunControl()
        """Pause, resume, abort and the operator's answers (the CLI's: Ctrl-C pauses)."""
        self.control.clock = self.clock  # one clock for the run: pauses, delays and deadlines
        self.record = record or RecordOptions()
        self.options = dict(options or {})
        """The plugins' own options, by group (``RunInfo.options``)."""
        self.scratch = scratch
        """A throw-away run, the pre-flight's (``RunInfo.scratch``)."""
        self.recipe_dir = recipe_dir or Path.cwd()
        self.resume = resume
        self.limits = dict(limits or {})
        """Limits to check every commanded move against before the device moves (the pre-flight
        of a real run checks the real devices' limits on the simulated bench)."""
        self.plan_ahead = plan_ahead
        """The pre-flight's moves and the seqs of its asking steps: what ``confirm`` shows."""
        self.plan: list[dict[str, Any]] = []
        """Every move the steps commanded: step, device, command, absolute target (the
        pre-flight's plan, ``run --plan``)."""
        self.asked: list[int] = []
        """Seqs of the step executions that asked the operator."""

    # ------------------------------------------------------------------ the run
    def run(self) -> RunResult:
        """Run the recipe once: however it ends, its result (only a run refused before it starts,
        or whose record cannot be made, raises :class:`MicroalignError`)."""
        refuse_unanswerable(self.compiled, self.dry_run, self.control)
        run = self.begin()
        status: RunStatus = "failed"
        truth_initial: dict[str, Any] = {}
        started: RunInfo | None = None
        sigint = SigintPauses(self.control).installed() if self.control.pause_on_sigint else nullcontext()
        with abort_on_sigterm(partial(self.control.abort, "SIGTERM")), sigint:
            try:
                run.devices.open()
                truth_initial = run.devices.truth()
                info = replace(
                    run.info, devices=run.devices.describe(), calibration=self.compiled.calibration
                )
                if self.resume is not None and self.resume.state:
                    run.devices.restore(self.resume.state)
                sequencer = self.sequencer(run, info)
                self.obs.run_started(info)
                started = info
                run.record.event("run_started")
                sequencer.run(run.items)
                status = "succeeded"
            except (KeyboardInterrupt, RunAborted) as exc:
                status = "aborted"
                why = str(exc) if isinstance(exc, RunAborted) else self.control.abort_reason
                run.state.run_ended("aborted", why)
            except StepFailed:
                status = "failed"
            except MicroalignError as exc:
                status = "failed"
                run.state.run_ended(type(exc).__name__, str(exc))
            finally:
                with no_interrupts():
                    summary = self.finish(run, status, truth_initial, time.perf_counter() - run.t0, started)
        return RunResult(run.info.run_dir, summary["status"], summary)

    def begin(self) -> _Run:
        """The run's record, begun (``run_created``, or ``run_resumed`` in the record resumed),
        and the parts that live as long as it: its progress, its devices (none open yet), and
        the control socket that serves ``ctl``."""
        name, resume = self.compiled.recipe.name, self.resume
        if resume is not None:
            run_id, run_dir = resume.run_id, resume.run_dir
        else:
            try:
                run_id, run_dir = new_run_dir(self.logs_dir, name, self.clock.wall(), self.record.shared)
            except OSError as exc:
                raise MicroalignError(
                    f"cannot create a run folder under {self.logs_dir}: {exc.strerror or exc}"
                ) from None
        record = RunRecord(run_dir)
        self.obs.lost_files.clear()
        self.obs.on_failure = lambda message: record.event("warning", message=message)
        specs = self.compiled.devices["fake" if self.dry_run else "real"]
        cameras = tuple(n for n, d in specs.items() if d.kind.provides(Camera))
        info = RunInfo(
            run_id,
            name,
            run_dir,
            self.dry_run,
            self.clock.wall(),
            self.record,
            self.options,
            self.scratch,
            cameras,
            self.emulate,
        )
        items, resumed_from = self.compiled.steps, None
        if resume is not None:
            info = replace(info, part=resume.part)
            items = self.compiled.steps[resume.skip :]
            first = items[0] if items else None
            resumed_from = getattr(first, "id", None) or (f"item {resume.skip + 1}" if first else None)
            record.event(
                "run_resumed", part=resume.part, from_step=resumed_from, reused=sorted(resume.outputs)
            )
        else:
            src = self.compiled.source
            record.write_recipe(src.data, None if src.overrides else _read_text(src.file))
            record.event(
                "run_created",
                run_id=run_id,
                recipe=name,
                dry_run=self.dry_run,
                emulated=self.emulate,
                file=src.file,
                recipe_dir=str(self.recipe_dir.resolve()),
                started_wall=info.started_wall,
            )
        t0 = time.perf_counter()
        state = RunState(self.compiled, resume)
        devices = DeviceSet(
            self.compiled,
            record,
            self.clock,
            self.recipe_dir,
            dry_run=self.dry_run,
            emulate=self.emulate,
            limits=self.limits,
            plan=self.plan,
            frames_kept=resume.frames if resume is not None else 0,
        )
        server = self.serve_control(record, info, state)
        return _Run(record, info, items, resumed_from, state, devices, server, t0)

    def serve_control(self, record: RunRecord, info: RunInfo, state: RunState) -> ControlServer | None:
        """Let ``ctl status`` describe the run, and serve ``ctl`` on the run's control socket if
        asked to (None: not asked, or it could not be served: the run goes on without)."""
        self.control.describe = lambda: {
            "run_id": info.run_id,
            "recipe": self.compiled.recipe.name,
            "run_dir": str(info.run_dir),
            "dry_run": self.dry_run,
            "step": None if state.current is None else state.current.id,
            "seq": None if state.current is None else state.current.seq,
            "steps_executed": state.executed,
        }
        if not self.control.serve:
            return None
        from microalign.engine._core.ctl import ControlServer

        server = ControlServer(info.run_dir, partial(answer, self.control))
        try:
            server.start()
        except MicroalignError as exc:  # the run goes on; only ctl is missing
            record.event("warning", message=f"no control socket: {exc}")
            print(f"warning: no control socket: {exc}", file=sys.stderr)
            return None
        record.event("control_socket", path=str(server.path))
        return server

    def sequencer(self, run: _Run, info: RunInfo) -> Sequencer:
        """The steps' runner for this run, with its supervisor and failure policy, once the
        devices are open (``info`` describes them)."""
        watcher = Watcher(self.compiled.watch, run.devices.by_name)
        supervisor = Supervisor(
            self.control,
            watcher,
            run.devices,
            run.record,
            self.obs,
            info,
            run.state,
            self.clock,
            dry_run=self.dry_run,
            plan_ahead=self.plan_ahead,
            asked=self.asked,
        )
        policy = StepPolicy(
            self.control, watcher, run.record, self.obs, info, run.state, supervisor.control_event
        )
        return Sequencer(
            self.compiled,
            self.obs,
            run.record,
            info,
            self.clock,
            self.recipe_dir,
            keep_frames=self.record.frames and self.obs.wants_frames,
            devices=run.devices,
            state=run.state,
            supervisor=supervisor,
            policy=policy,
        )

    # ------------------------------------------------------------------ the end
    def finish(
        self,
        run: _Run,
        status: RunStatus,
        truth_initial: dict[str, Any],
        duration: float,
        started: RunInfo | None,
    ) -> dict[str, Any]:
        """Stop and close the devices, then write the summary and the run's last event; the
        summary. ``started``: what the observers were told at ``run_started`` (None: they were
        not, and are not told the end either)."""
        record, state, info = run.record, run.state, run.info
        problems = run.devices.close()  # first, whatever else fails: nothing may keep a device moving
        reports = run.devices.reports()
        if run.server is not None:
            run.server.close()
        if problems:
            record.event("warning", message="stopping devices: " + "; ".join(problems))

        def output(template: expr.Template, path: tuple[Any, ...]) -> Any:
            """One reference of an output (a whole output, or an item of a list or map of them)."""
            try:
                return state.evaluate(template, path)
            except RecipeError as exc:
                if status == "succeeded":
                    record.event("warning", message=str(exc))
                return None

        outputs = {
            name: expr.substitute(value, ("outputs", name), output)
            for name, value in self.compiled.outputs.items()
        }
        truth_final = run.devices.truth()
        summary: dict[str, Any] = {
            "run_id": info.run_id,
            "recipe": self.compiled.recipe.name,
            "recipe_file": self.compiled.source.file,
            "recipe_dir": str(self.recipe_dir.resolve()),
            "run_dir": str(info.run_dir),
            "status": status,
            "dry_run": self.dry_run,
            "emulated": self.emulate,
            "started_wall": info.started_wall,
            "duration_s": round(duration, 6),
            "steps_executed": state.executed,
            "outputs": outputs,
            "steps": state.outputs,
            "error": state.error,
            "device_problems": problems,
            "control": self.control.stats.as_dict() | {"retried_steps": dict(state.retried)},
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
                    "from_step": run.resumed_from,
                    "reused_steps": len(self.resume.outputs),
                    "duration_s": round(duration, 6),
                },
            ]
        if reports:
            summary["device_reports"] = reports
        if truth_initial or truth_final:
            summary["truth"] = _merge_truth(truth_initial, truth_final)
        summary = jsonable_object(summary)
        if record.unwritten is not None or self.obs.unwritable is not None:
            record.release_reserve()  # the room kept for this: the events waiting, the summary
        elif self.obs.lost_files:  # a plugin's file it could not write, the disk not full
            summary["record_error"] = self._lost_files()
        written = True
        try:
            record.write_summary(summary)
        except RecordUnwritable as exc:
            written = False
            summary["record_error"] = f"{exc}; once there is room, `microalign repair {info.run_dir}`"
        if started is not None:
            unwritable = self.obs.unwritable
            self.obs.run_finished(started, summary)
            if self.obs.unwritable is not unwritable and self.obs.unwritable is not None:
                # an observer's files (the frames, the recording) could not all be written
                summary["record_error"] = (
                    f"the run record is incomplete: {write_failure(self.obs.unwritable)}"
                )
            elif self.obs.lost_files and "record_error" not in summary:
                summary["record_error"] = self._lost_files()
        self.obs.on_failure = None
        record.event(
            "run_finished",
            status=status,
            error=state.error,
            **({} if written else {"summary_written": False}),
            **({"record_error": summary["record_error"]} if summary.get("record_error") else {}),
        )
        record.close()
        lost = record.lost()
        if lost is not None and "record_error" not in summary:
            summary["record_error"] = f"the run record is incomplete: {lost}"
        return summary

    def _lost_files(self) -> str:
        lost = "; ".join(write_failure(exc) for exc in self.obs.lost_files)
        return f"the run record is incomplete: {lost}"


class Sequencer:
    """Runs the recipe's items in order: a step's ``when``, a ``repeat``'s iterations and its
    ``until``, each step's attempts under its ``timeout_s``, with what the failure policy decides
    of one that raises applied, and what each step gives recorded."""

    def __init__(
        self,
        compiled: Compiled,
        obs: Observers,
        record: RunRecord,
        info: RunInfo,
        clock: Clock,
        recipe_dir: Path,
        *,
        keep_frames: bool,
        devices: DeviceSet,
        state: RunState,
        supervisor: Supervisor,
        policy: StepPolicy,
    ) -> None:
        self.compiled = compiled
        self.obs = obs
        self.record = record
        self.info = info
        self.clock = clock
        self.recipe_dir = recipe_dir
        self.keep_frames = keep_frames
        """Hand every frame a step grabs to the observers (kept in ``frames/``)."""
        self.devices = devices
        self.state = state
        self.supervisor = supervisor
        self.policy = policy

    def run(self, items: tuple[CompiledStep | CompiledRepeat, ...], iteration: tuple[int, ...] = ()) -> None:
        for item in items:
            if isinstance(item, CompiledRepeat):
                self.repeat(item, iteration)
            else:
                self.step(item, iteration)

    def condition(self, cond: expr.Template | bool | None, path: tuple[Any, ...]) -> bool:
        if cond is None or isinstance(cond, bool):
            return cond is not False
        value = self.state.evaluate(cond, path)
        if not isinstance(value, bool):
            raise self.state.located(path, f"condition gave {value!r}, not true or false")
        return value

    def repeat(self, loop: CompiledRepeat, iteration: tuple[int, ...]) -> None:
        if not self.condition(loop.when, (*loop.path, "when")):
            self.record.event("repeat_skipped", id=loop.id)
            return
        converged = False
        k = 0
        for k in range(1, loop.max + 1):
            self.record.event("iteration_started", id=loop.id, iteration=k)
            self.run(loop.body, (*iteration, k))
            if self.condition(loop.until, (*loop.path, "repeat", "until")):
                converged = True
                break
        self.record.event("repeat_finished", id=loop.id, iterations=k, converged=converged)
        if loop.id is not None:
            self.state.repeated(loop.id, k, converged)
        if not converged:
            msg = f"repeat {loop.id or ''} reached max={loop.max} without its 'until' holding"
            self.record.event("warning", message=msg)
            if loop.fail_if_not_converged:
                self.state.run_failed("MeasurementError", msg)
                raise StepFailed

    def step(self, step: CompiledStep, iteration: tuple[int, ...]) -> None:
        info = self.state.execution(step, iteration)
        if step.when is not None and not self.condition(step.when, (*step.path, "when")):
            self.state.skipped(step.id)
            self.record.event("step_skipped", step=step.id, seq=info.seq)
            self.obs.step_finished(self.info, info, StepResult("skipped", 0.0))
            return
        params = step.static_params if step.static_params is not None else self.params(step)
        self.state.running(info)
        suspension = self.supervisor.before_step(info)
        if suspension is not None:
            self.suspend(step, info, suspension)
        attempt = 1
        while True:
            t0 = time.perf_counter()
            try:
                result = self.attempt(step, info, params, attempt)
                break
            except BaseException as exc:
                duration = time.perf_counter() - t0
                decision = self.policy.decide(step, exc, attempt)
                if isinstance(decision, Suspension):
                    self.suspend(step, info, decision)
                elif isinstance(decision, Retry):
                    self.policy.retry(info, exc, attempt, decision)
                    attempt += 1
                elif decision == "skip":
                    self.policy.skip(step, info, exc, duration)
                    return
                else:
                    self.policy.fail(step, info, exc, duration)
        self.done(step, info, result, time.perf_counter() - t0)

    def suspend(self, step: CompiledStep, info: StepInfo, suspension: Suspension) -> None:
        """Wait the suspension out; one that cannot clear fails the step (neither retried nor
        skipped: the watch said the bench is not fit to go on)."""
        try:
            self.supervisor.suspend(info, suspension)
        except SuspensionFailed as failed:
            self.policy.fail(step, info, failed.error, failed.held_s)

    def attempt(self, step: CompiledStep, info: StepInfo, params: BaseModel, attempt: int) -> BaseModel:
        """Run the step once; its outputs, or the exception it raised."""
        asks = step.kind.asks_operator
        supervisor = self.supervisor
        deadline = self.clock.monotonic() + step.timeout_s if step.timeout_s else None
        ctx = StepContext(
            info,
            self.devices.by_name,
            self.clock,
            StepLogger(lambda v: self.logged(info, v)),
            self.recipe_dir,
            self.compiled.calibration,
            deadline,
            supervisor.cancelled,
            self.info.run_dir,
            (lambda camera, frame: self.frame_grabbed(info, camera, frame)) if self.keep_frames else None,
            lambda device, command, target: self.devices.moved(info, device, command, target),
            checkpoint=lambda: supervisor.safe_point(info),
            ask=(lambda question, details: supervisor.ask(info, question, details)) if asks else None,
            upcoming=(lambda: supervisor.upcoming(info)) if asks else None,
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
        if step.timeout_s and self.clock.real:
            # the deadline is ctx's, on the run's clock, seen at each check_cancelled(); on the
            # machine's clock a signal timer of the same length also cuts a blocking call short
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

    def done(self, step: CompiledStep, info: StepInfo, result: BaseModel, duration: float) -> None:
        outputs = result.model_dump()
        self.state.finished(step.id, outputs)
        self.record.event(
            "step_finished",
            step=step.id,
            seq=info.seq,
            status="ok",
            duration_s=duration,
            outputs=outputs,
            state=self.devices.state(),
        )
        self.obs.step_finished(self.info, info, StepResult("ok", duration, outputs))

    def logged(self, info: StepInfo, value: LoggedValue) -> None:
        self.record.event("value", step=info.id, seq=info.seq, kind=type(value).__name__, value=_brief(value))
        self.obs.value_logged(self.info, info, value)

    def frame_grabbed(self, info: StepInfo, camera: str, frame: Frame) -> None:
        self.obs.frame_grabbed(self.info, info, self.devices.grabbed(camera, frame))

    def params(self, step: CompiledStep) -> BaseModel:
        """The step's params, its references resolved now, validated as strictly as a recipe's."""
        base = (*step.path, "with")
        resolved = expr.substitute(step.with_, base, self.state.evaluate)
        try:
            return validate_strict(step.kind.params, resolved)
        except ValidationError as exc:
            diag = Diagnostics()
            report_validation(
                exc,
                resolved,
                base,
                self.compiled.source,
                diag,
                what=f"step {step.id!r} ({step.kind.name}), references resolved",
            )
            raise RecipeError.many(diag.problems) from None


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
