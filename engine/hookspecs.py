"""The hook specifications of microalign: the whole plugin interface, one place.

A plugin is a module or object with functions marked ``@hookimpl`` and named like the specs
below. Built-in step types, device types and observers are ordinary plugins; third-party ones
are found through the ``microalign`` entry-point group. A function named ``microalign_*`` that
matches no spec is refused when the plugin manager is built (a misspelled hook never goes
silently uncalled).

Registration hooks are called once, when the plugin manager is built. Lifecycle hooks are
called by the runner, in this order for every run: ``run_started``, then per step execution
``step_started``, any number of ``value_logged``, ``step_finished``; finally ``run_finished``
(also after a failure or an abort). An observer that raises is reported and detached; it never
ends the run.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:
    from microalign.engine._core.events import ControlEvent, RepairedFile, RunInfo, StepInfo, StepResult
    from microalign.engine._core.registry import DeviceType, StepType
    from microalign.engine.values import GrabbedFrame, LoggedValue

hookspec = pluggy.HookspecMarker("microalign")
hookimpl = pluggy.HookimplMarker("microalign")


@hookspec
def microalign_register_steps(register: Callable[[StepType], None]) -> None:
    """Register step types: call ``register(step_type)`` once per type (see ``@step``)."""


@hookspec
def microalign_register_devices(register: Callable[[DeviceType | type], None]) -> None:
    """Register device types: call ``register(cls)`` once per class decorated with ``@device``."""


@hookspec
def microalign_register_emulators(
    register: Callable[[str, str, Callable[[Any], Any]], None],
) -> None:
    """Register wire-protocol emulators for ``microalign emulate NAME``: call
    ``register(name, description, start)``; ``start(options)`` serves on a pseudo-terminal and
    returns an object with ``path`` (the port) and ``close()``. ``options`` is the command's
    ``EmulatorOptions`` (:mod:`microalign.devices.serial.emulate`): faults, the bench's
    seed, homing, the time scale, and a dict shared by the emulators of one command."""


@hookspec(firstresult=True)
def microalign_replay_devices(frames_dir: Path) -> dict[str, dict[str, Any]] | None:
    """The devices that replay a run's recorded frames (``replay --reexecute``): recipe device
    specs (``{name: {"use": TYPE, "with": {...}}}``) standing in for the run's devices, read from
    the run's ``frames/`` folder."""


@hookspec
def microalign_check_calibration(path: Path) -> None:
    """Check a recipe's calibration file before any device opens (``validate`` and ``run``);
    raise :class:`~microalign.engine._core.errors.RecipeError` with every problem, located. The
    engine does not read calibration files: the plugin that defines their format does."""


@hookspec
def microalign_repair_record(run_dir: Path) -> RepairedFile | None:
    """``microalign repair`` on a killed run's folder: make whole the file this plugin writes
    into the record (the recorder: ``run.rrd``), keeping the original, and say what was found
    and done; None if the plugin wrote nothing there. Called after the engine has made its own
    files whole (events, frames) and before it writes the summary."""


@hookspec
def microalign_run_started(run: RunInfo) -> None:
    """A run has opened its devices and is about to run its first step."""


@hookspec
def microalign_step_started(run: RunInfo, step: StepInfo) -> None:
    """A step execution starts (its parameters are resolved)."""


@hookspec
def microalign_value_logged(run: RunInfo, step: StepInfo, value: LoggedValue) -> None:
    """A step logged an intermediate value (image, points, circle, vector, scalar, text, ...)."""


@hookspec
def microalign_frame_grabbed(run: RunInfo, step: StepInfo, frame: GrabbedFrame) -> None:
    """A step grabbed a frame from a camera (through ``ctx.device(name, Camera)``); ``frame``
    carries the image and the state of every moving device when it was taken."""


@hookspec
def microalign_step_finished(run: RunInfo, step: StepInfo, result: StepResult) -> None:
    """A step execution ended (ok, failed, skipped, aborted or timed out)."""


@hookspec
def microalign_control_event(run: RunInfo, event: ControlEvent) -> None:
    """The run was paused or resumed, a step retried or its error skipped, the run suspended
    by a ``watch:`` condition or resumed after it, or the operator answered a ``confirm``."""


@hookspec
def microalign_run_finished(run: RunInfo, summary: Mapping[str, Any]) -> None:
    """The run ended and every device was stopped; ``summary`` is what ``summary.json`` holds.
    Observers flush and close their outputs here."""
