"""What observers are told about a run: frozen records passed to the lifecycle hooks."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "ControlEvent",
    "RecordOptions",
    "RepairedFile",
    "RunInfo",
    "RunStatus",
    "StepInfo",
    "StepResult",
    "StepStatus",
]

StepStatus = Literal["ok", "failed", "skipped", "aborted", "timeout"]
RunStatus = Literal["running", "succeeded", "failed", "aborted"]


@dataclass(frozen=True)
class RecordOptions:
    """What a run's record holds besides its events and summary, and who may read it. (What a
    plugin writes, ``run.rrd`` for one, is the plugin's own option: ``RunInfo.options``.)"""

    frames: bool = True
    """Keep every grabbed frame, lossless, with the devices' state, in ``frames/``."""
    shared: bool = False
    """The run folder readable by other users (mode 0755); by default only its owner may read it,
    or reach its control socket (0700)."""


@dataclass(frozen=True)
class RunInfo:
    """A run, as observers see it."""

    run_id: str
    recipe_name: str
    run_dir: Path
    dry_run: bool
    started_wall: float
    record: RecordOptions = field(default_factory=RecordOptions)
    options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """The plugins' own options, by group name (``microalign run``'s option groups, see
    :class:`~microalign.engine.RunOptions`): each a dict from option to value. A group is absent
    when the run's caller gave none of it: its plugin then uses its defaults."""
    scratch: bool = False
    """A throw-away run (the pre-flight's dry run): plugins keep no files of their own."""
    cameras: tuple[str, ...] = ()
    """Names of the recipe's camera devices (for the recorder's layout)."""
    emulated: bool = False
    """A dry run whose serial devices use their real drivers on emulators (``--emulate``)."""
    devices: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """The devices steps can use, once open: name -> ``kind`` (camera, focus_stage, platform,
    manipulator), ``type``, and for moving ones ``limits`` and ``initial`` (the position read
    back at the start), for a platform ``stacking``, for a camera ``size_px``."""
    calibration: Path | None = None
    """The recipe's calibration file, if it has one."""
    part: int = 0
    """0 for a run; N for its Nth resumption (``run --resume``), recorded into the same folder."""


@dataclass(frozen=True)
class StepInfo:
    """One execution of a step (a step inside a ``repeat`` executes once per iteration)."""

    id: str
    use: str
    seq: int
    """Position of this execution in the run (0, 1, 2, ...): the ``step`` timeline."""
    iteration: tuple[int, ...] = ()
    """Iteration number of each enclosing ``repeat`` (outermost first, from 1)."""


@dataclass(frozen=True)
class StepResult:
    """How a step execution ended."""

    status: StepStatus
    duration_s: float
    outputs: Mapping[str, Any] = field(default_factory=dict)
    error: str | None = None


@dataclass(frozen=True)
class ControlEvent:
    """Something the run's control did: a pause, a resume, a retry, a suspension, an answer.

    ``event`` is its name in ``events.jsonl`` (``paused``, ``resumed``, ``step_retry``,
    ``step_error_skipped``, ``suspended``, ``suspension_cleared``, ``confirmed``, ``declined``).
    """

    event: str
    level: str
    """``info`` or ``warning``."""
    message: str
    """A line for people: the console and Rerun's ``/log`` show it."""
    fields: Mapping[str, Any] = field(default_factory=dict)
    step: StepInfo | None = None
    """The step it happened in or before (None before the first)."""


@dataclass(frozen=True)
class RepairedFile:
    """What a plugin's ``microalign_repair_record`` found of its file in a killed run's record."""

    kind: str
    """What the file is, a key of ``repair.json`` (the recorder's: ``"recording"``)."""
    state: str
    """How it was found or left: e.g. ``"complete"``, ``"repaired"``, ``"unrepairable"``."""
    actions: tuple[str, ...] = ()
    """What was done, one sentence each (shown by ``repair`` and kept in ``repair.json``)."""
