"""Running a compiled recipe: devices, steps in order, ``when``, ``repeat``, timeouts, signals.

However a run ends (success, a failing step, an exception inside a step, SIGINT or SIGTERM),
every device gets ``stop()`` then ``close()``, ``summary.json`` is written, observers get
``run_finished`` and ``events.jsonl`` ends with the final status.
"""

from __future__ import annotations

import sys
import time
import traceback
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from microalign.engine import expr
from microalign.engine.clock import Clock, RealClock
from microalign.engine.compiled import Compiled, CompiledDevice, CompiledRepeat, CompiledStep
from microalign.engine.context import Answer, DeviceContext, EmulationContext, StepContext, StepLogger
from microalign.engine.control import RunControl
from microalign.engine.diagnostics import Diagnostics, RecipeError
from microalign.engine.errors import (
    DeviceError,
    LimitError,
    MeasurementError,
    MicroalignError,
    PluginError,
    RunAborted,
    StepTimeout,
)
from microalign.engine.located_errors import report_validation, validate_strict
from microalign.engine.observe import Observers
from microalign.engine.protocols import Camera, FocusStage, Frame, GroundTruth, Manipulator, Platform
from microalign.engine.record import RunRecord, jsonable, new_run_dir
from microalign.engine.registry import device_refs
from microalign.engine.resume import Resume
from microalign.engine.run import ControlEvent, RecordingOptions, RunInfo, RunStatus, StepInfo, StepResult
from microalign.engine.signals import abort_on_sigterm, no_interrupts, step_alarm
from microalign.engine.values import GrabbedFrame, LoggedValue
from microalign.engine.watch import Suspend, Trip, Watcher
from microalign.engine.watch import describe as describe_watch

__all__ = ["RunResult", "Runner"]


@dataclass
class RunResult:
    """How a run ended; ``summary`` is what ``summary.json`` holds."""

    run_dir: Path
    status: RunStatus
    summary: dict[str, Any] = field(default_factory=dict)


class _StepFailed(Exception):
    """Internal: a step failed; the error is already recorded."""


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
                run_id, run_dir = new_run_dir(self.logs_dir, name, self.clock.wall())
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
            except _StepFailed:
                status = "failed"
            except MicroalignError as exc:
                status = "failed"
                self.error = self.error or {"kind": type(exc).__name__, "message": str(exc)}
            finally:
                with no_interrupts():
                    summary = self.finish(status, truth_initial, time.perf_counter() - t0, started)
        return RunResult(run_dir, summary["status"], summary)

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

    # ------------------------------------------------------------------ devices
    def open_devices(self, specs: Mapping[str, CompiledDevice]) -> None:
        missing = [n for n, s in self.c.recipe.devices.items() if n not in specs and (self.dry_run or s.use)]
        if missing and self.dry_run:
            raise MicroalignError(
                "cannot dry-run: device(s) "
                + ", ".join(repr(m) for m in missing)
                + " have no 'fake:' and are not simulated"
            )
        for name in _device_order(specs):
            spec = specs[name]
            ctx = DeviceContext(name, self.devices, self.clock, self.recipe_dir)
            real = self.c.devices["real"].get(name) if self.emulate else None
            if real is not None and real.kind.emulator is not None:
                self.open_emulated(name, spec, real, ctx)
                continue
            self.devices[name] = self.open_device(name, spec, ctx)
            self.record.event("device_opened", device=name, type=spec.kind.name)

    def open_device(self, name: str, spec: CompiledDevice, ctx: DeviceContext, params: Any = None) -> object:
        """Build and open one device; an unexpected exception becomes a DeviceError naming it."""
        try:
            dev = spec.kind.cls(spec.params if params is None else params, ctx)
        except MicroalignError:
            raise
        except Exception as exc:
            raise DeviceError(name, "open", None, f"{type(exc).__name__}: {exc}") from exc
        self.devices[name] = dev  # stopped and closed at the end even if open() fails
        try:
            dev.open()
        except MicroalignError:
            raise
        except Exception as exc:
            raise DeviceError(name, "open", None, f"{type(exc).__name__}: {exc}") from exc
        return dev

    def open_emulated(
        self, name: str, fake: CompiledDevice, real: CompiledDevice, ctx: DeviceContext
    ) -> None:
        """``--emulate``: open the fake, serve the real driver's protocol backed by it, and open
        the real driver on the emulator's port. Steps and other devices see the real driver."""
        emulator = real.kind.emulator
        if emulator is None:
            raise MicroalignError(f"device {name!r} ({real.kind.name}) has no emulator")
        backing = self.open_device(name, fake, ctx)
        del self.devices[name]
        self.backing[name] = backing
        emulation = EmulationContext(name, self.emulators, self.closers)
        try:
            params = emulator(real.params, backing, emulation)
        except MicroalignError:
            raise
        except Exception as exc:
            raise DeviceError(name, "emulate", None, f"{type(exc).__name__}: {exc}") from exc
        self.open_device(name, real, ctx, params)
        self.record.event(
            "device_opened",
            device=name,
            type=real.kind.name,
            emulated_by=fake.kind.name,
            port=getattr(params, "port", None),
        )

    def describe_devices(self) -> dict[str, dict[str, Any]]:
        """What the run record says of each device a step can use (see ``RunInfo.devices``)."""
        out: dict[str, dict[str, Any]] = {}
        for name, dev in self.devices.items():
            kind = _kind(dev)
            if kind is None:
                continue
            entry: dict[str, Any] = {"kind": kind, "type": type(dev).__name__}
            spec = self.c.devices["fake" if self.dry_run else "real"].get(name)
            if spec is not None:
                entry["type"] = spec.kind.name
            try:
                if isinstance(dev, Camera):
                    entry["size_px"] = list(dev.image_size_px())
                else:
                    entry["limits"] = jsonable(_limits(dev))
                    entry["initial"] = _position(dev)
                    if isinstance(dev, Platform):
                        entry["stacking"] = dev.stacking()
            except MicroalignError as exc:
                entry["error"] = str(exc)
            out[name] = entry
        return out

    def device_state(self) -> dict[str, Any]:
        """Every moving device's position, read back now (a device that fails to answer: null)."""
        state: dict[str, Any] = {}
        for name, dev in self.devices.items():
            if isinstance(dev, (Manipulator, Platform, FocusStage)) and not isinstance(dev, GroundTruth):
                try:
                    state[name] = _position(dev)
                except MicroalignError:
                    state[name] = None
        return state

    def restore(self, state: Mapping[str, Any]) -> None:
        """Resuming: put every moving device back where the record last saw it (a device that is
        there already does not move; one outside its limits is refused before it moves)."""
        for name, value in state.items():
            dev = self.devices.get(name)
            if value is None or dev is None:
                continue
            if isinstance(dev, Manipulator):
                x, y, z = (float(v) for v in value)
                dev.move_to((x, y, z))
            elif isinstance(dev, Platform):
                tx, ty = (float(v) for v in value)
                dev.rotate_to((tx, ty))
            elif isinstance(dev, FocusStage):
                dev.move_to(float(value))
        self.record.event("devices_restored", state=dict(state))

    def moved(self, info: StepInfo, device: str, command: str, target: Any) -> None:
        """A step commands a move: record it, and refuse it if it breaks the limits given."""
        self.plan.append(
            {"step": info.id, "seq": info.seq, "device": device, "command": command, "target": target}
        )
        self.record.event("move", step=info.id, seq=info.seq, device=device, command=command, target=target)
        limits = self.limits.get(device)
        if limits is None:
            return
        values = target if isinstance(target, list) else [target]
        ranges = [limits] if not isinstance(limits[0], list | tuple) else list(limits)
        names = ("theta_x", "theta_y") if len(values) == 2 else ("x", "y", "z") if len(values) == 3 else ("",)
        unit = "deg" if len(values) == 2 else "um"
        for axis, value, (lo, hi) in zip(names, values, ranges, strict=False):
            if not lo <= value <= hi:
                what = f"{axis} = {value:g} {unit}" if axis else f"{value:g} {unit}"
                shown = ", ".join(f"{v:g}" for v in values)
                raise LimitError(
                    device,
                    f"{command}([{shown}])" if isinstance(target, list) else f"{command}({shown})",
                    None,
                    f"{what} is outside the limits [{lo:g}, {hi:g}] {unit} of the real device; nothing moved",
                )

    def frame_grabbed(self, info: StepInfo, camera: str, frame: Frame) -> None:
        grabbed = GrabbedFrame(
            self.frames_seen, camera, frame.image, frame.timestamp_s, dict(frame.meta), self.device_state()
        )
        self.frames_seen += 1
        self.obs.frame_grabbed(self.info, info, grabbed)

    def truth(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, dev in self.devices.items():
            if isinstance(dev, GroundTruth):
                try:
                    out[name] = jsonable(dev.truth())
                except Exception as exc:  # truth is for the record; never fail a run on it
                    out[name] = {"error": f"{type(exc).__name__}: {exc}"}
        return out

    def stop_devices(self) -> list[str]:
        problems: list[str] = []
        for group in (self.devices, self.backing):
            for name, dev in reversed(list(group.items())):
                for action in ("stop", "close"):
                    try:
                        getattr(dev, action)()
                    except Exception as exc:  # every device must get stop() and close()
                        problems.append(f"{name}.{action}(): {type(exc).__name__}: {exc}")
                self.record.event(
                    "device_closed", device=name, **({"backing": True} if group is self.backing else {})
                )
        for close in reversed(self.closers):
            try:
                close()
            except Exception as exc:  # an emulator that will not close must not lose the record
                problems.append(f"closing an emulator: {type(exc).__name__}: {exc}")
        self.closers.clear()
        return problems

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
                raise _StepFailed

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
                if step.on_error == "skip" and self.error is not None and _skippable(exc):
                    self.skip_failed(step, info)
                    return
                if isinstance(exc, (KeyboardInterrupt, RunAborted)):
                    raise
                raise _StepFailed from exc
        self.step_done(step, info, result, time.perf_counter() - t0)

    def attempt(self, step: CompiledStep, info: StepInfo, params: BaseModel, attempt: int) -> BaseModel:
        """Run the step once; its outputs, or the exception it raised."""
        deadline = self.clock.monotonic() + step.timeout_s if step.timeout_s else None
        ctx = StepContext(
            info,
            self.devices,
            self.clock,
            StepLogger(lambda v: self.logged(info, v)),
            self.recipe_dir,
            self.c.calibration,
            deadline,
            lambda: self.aborted or self.control.aborting,
            self.info.run_dir,
            (lambda camera, frame: self.frame_grabbed(info, camera, frame)) if self.keep_frames else None,
            lambda device, command, target: self.moved(info, device, command, target),
            checkpoint=lambda: self.safe_point(info),
            ask=lambda question, details: self.ask(info, question, details),
            upcoming=lambda: self.upcoming(info),
        )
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
        if not isinstance(result, step.kind.outputs):
            raise PluginError(
                f"step type {step.kind.name!r} ({step.kind.plugin}) returned "
                f"{type(result).__name__}, not its Outputs model {step.kind.outputs.__name__}"
            )
        return result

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

    def skip_failed(self, step: CompiledStep, info: StepInfo) -> None:
        """``on_error: skip``: the failure is recorded and the run goes on without the outputs."""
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

    # ------------------------------------------------------------------ run control
    def safe_point(self, info: StepInfo) -> None:
        """Inside a step (``check_cancelled()``): hold while paused; suspend on a watch."""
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
            raise _StepFailed from exc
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
        problems = self.stop_devices()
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
        if truth_initial or truth_final:
            summary["truth"] = _merge_truth(truth_initial, truth_final)
        summary = jsonable(summary)
        self.record.write_summary(summary)
        if started:
            self.obs.run_finished(self.info, summary)
        self.record.event("run_finished", status=status, error=self.error)
        self.record.close()
        return summary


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
    """``on_error: skip`` covers failures and timeouts, never an abort."""
    return not isinstance(exc, (KeyboardInterrupt, RunAborted))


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


def _kind(dev: object) -> str | None:
    """The capability a recorded device has (a manipulator before a focus stage: both have
    ``position_um``, only a manipulator ``move_by``)."""
    if isinstance(dev, GroundTruth):
        return None
    for protocol, kind in (
        (Camera, "camera"),
        (Manipulator, "manipulator"),
        (Platform, "platform"),
        (FocusStage, "focus_stage"),
    ):
        if isinstance(dev, protocol):
            return kind
    return None


def _position(dev: object) -> Any:
    if isinstance(dev, Manipulator):
        return list(dev.position_um())
    if isinstance(dev, Platform):
        return list(dev.angles_deg())
    if isinstance(dev, FocusStage):
        return dev.position_um()
    return None


def _limits(dev: object) -> Any:
    if isinstance(dev, Platform):
        return dev.limits_deg()
    if isinstance(dev, (Manipulator, FocusStage)):
        return dev.limits_um()
    return None


def _device_order(specs: Mapping[str, CompiledDevice]) -> list[str]:
    """Recipe order, except that a device comes after the devices its params name."""
    order: list[str] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if name in order or name not in specs:
            return
        if name in visiting:
            raise MicroalignError(f"devices refer to each other in a cycle through {name!r}")
        visiting.add(name)
        for fname, _ in device_refs(specs[name].kind.params):
            visit(getattr(specs[name].params, fname))
        visiting.discard(name)
        order.append(name)

    for name in specs:
        visit(name)
    return order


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
