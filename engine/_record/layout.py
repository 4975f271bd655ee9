"""Every file a run record holds, by name: the one place the record's layout is spelled.

A run folder ``LOGS/YYYYMMDD-HHMMSS-SLUG-ID/`` holds, as the run goes on:

==========================  ============================================================
``events.jsonl``            one JSON object per line: what happened, in order (the log)
``summary.json``            how the run ended, its outputs and devices (written last)
``recipe.resolved.yaml``    the recipe as run: ``--set`` overrides applied
``devices.json``            the devices' own descriptions, for a re-execution
``frames/``                 every grabbed frame, lossless, and ``frames/frames.jsonl``
``run.rrd``                 the Rerun recording (when recording is on)
``control.sock``            the live run's control socket (gone when it ends)
``repair.json``             what ``microalign repair`` did (a killed run only)
``reexecution.json``        a re-execution's comparison with the run it replays
==========================  ============================================================
"""

from __future__ import annotations

from pathlib import Path

from microalign.engine._core.ctl import SOCKET_NAME

__all__ = [
    "CONTROL_SOCKET",
    "DEVICES",
    "EVENTS",
    "FRAMES_DIR",
    "FRAMES_INDEX",
    "RECORDING",
    "REEXECUTION",
    "REPAIR",
    "RESOLVED_RECIPE",
    "SUMMARY",
    "SUMMARY_TMP",
    "frames_index",
    "is_run",
]

EVENTS = "events.jsonl"
SUMMARY = "summary.json"
SUMMARY_TMP = SUMMARY + ".tmp"
"""summary.json is written here first and renamed: a reader never sees half of it."""
RESOLVED_RECIPE = "recipe.resolved.yaml"
DEVICES = "devices.json"
FRAMES_DIR = "frames"
FRAMES_INDEX = "frames.jsonl"
"""In :data:`FRAMES_DIR`: one line per kept frame (camera, file, stage position)."""
RECORDING = "run.rrd"
CONTROL_SOCKET = SOCKET_NAME
"""The transport's own name (:mod:`microalign.engine._core.ctl`, a layer below the record, serves
it): one spelling for the server, its clients and the readers of a record."""
REPAIR = "repair.json"
REEXECUTION = "reexecution.json"


def frames_index(run_dir: Path) -> Path:
    return run_dir / FRAMES_DIR / FRAMES_INDEX


def is_run(path: Path) -> bool:
    """Whether ``path`` looks like a run folder: it holds an event log or a summary."""
    return (path / EVENTS).is_file() or (path / SUMMARY).is_file()
