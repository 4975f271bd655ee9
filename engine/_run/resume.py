"""``microalign run --resume RUN_DIR``: continue a failed, aborted or killed run.

The run record says which steps finished and what they output. The recipe (the record's
``recipe.resolved.yaml``) runs again from the first top-level item that did not finish (a
``repeat`` holding the failed step runs again whole), with the outputs of the items before it
reused, into the same record: events appended, frames appended, the resumed part's recording in
``run.resume-N.rrd``, merged into ``run.rrd`` at the end.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microalign.engine._core.errors import MicroalignError
from microalign.engine._recipe.compiled import Compiled, CompiledRepeat, CompiledStep
from microalign.engine._record.layout import EVENTS, SUMMARY, frames_index
from microalign.engine._record.reader import load_summary, read_events
from microalign.engine._record.writer import record_busy

__all__ = ["Resume", "plan_resume", "resumable"]

RESUMABLE = ("failed", "aborted", "killed")


@dataclass(frozen=True)
class Resume:
    """Where a resumed run starts and what it reuses."""

    run_dir: Path
    run_id: str
    skip: int
    """How many top-level items finished and are not run again."""
    outputs: dict[str, Any]
    """The reused outputs, by step (and repeat) id."""
    part: int
    """1 for the first resumption, 2 for the next, ..."""
    frames: int
    """Frames already kept in ``frames/``."""
    previous: dict[str, Any] = field(default_factory=dict)
    """The summary of the run as it ended."""
    state: dict[str, Any] = field(default_factory=dict)
    """Where the moving devices were when the last reused step finished: restored first."""


def _ids(item: CompiledStep | CompiledRepeat) -> Iterator[str]:
    if isinstance(item, CompiledRepeat):
        if item.id is not None:
            yield item.id
        for inner in item.body:
            yield from _ids(inner)
    else:
        yield item.id


def resumable(run_dir: Path) -> dict[str, Any]:
    """The summary of a run that can be resumed; :class:`MicroalignError` says why not."""
    if record_busy(run_dir):
        raise MicroalignError(
            f"{run_dir}: the run is live (its process, or another resume of it, holds the record): "
            "it cannot be resumed while it runs"
        )
    summary_path = run_dir / SUMMARY
    if not summary_path.is_file():
        if (run_dir / EVENTS).is_file():
            raise MicroalignError(
                f"{run_dir}: the run has no summary (killed?): run `microalign repair {run_dir}` first"
            )
        raise MicroalignError(f"{run_dir}: not a run folder (no {SUMMARY}, no {EVENTS})")
    try:
        previous = load_summary(run_dir)
    except (OSError, ValueError, RecursionError) as exc:
        raise MicroalignError(f"{summary_path}: cannot be read: {exc}") from None
    if not isinstance(previous, dict):
        raise MicroalignError(f"{summary_path}: not a run summary")
    status = previous.get("status")
    if status not in RESUMABLE:
        raise MicroalignError(
            f"{run_dir}: the run {status}: only a failed, aborted or killed run can be resumed"
        )
    return previous


def plan_resume(run_dir: Path, compiled: Compiled) -> Resume:
    """Read the record of ``run_dir`` and decide where the recipe continues."""
    previous = resumable(run_dir)
    events, _ = read_events(run_dir)  # a line that is not an event tells nothing of the steps
    finished = {
        e.get("step") for e in events if e.get("event") == "step_finished" and e.get("status") == "ok"
    }
    finished |= {e.get("step") for e in events if e.get("event") == "step_skipped"}
    loops_done = {e.get("id") for e in events if e.get("event") == "repeat_finished"}
    failing = (previous.get("error") or {}).get("step")
    skip = len(compiled.steps)
    for i, item in enumerate(compiled.steps):
        if isinstance(item, CompiledRepeat):
            done = item.id in loops_done if item.id is not None else all(x in finished for x in _ids(item))
        else:
            done = item.id in finished
        if not done or failing in set(_ids(item)):
            skip = i
            break
    kept = {x for item in compiled.steps[:skip] for x in _ids(item)}
    outputs = {k: v for k, v in (previous.get("steps") or {}).items() if k in kept}
    index = frames_index(run_dir)
    frames = len(index.read_text(encoding="utf-8").splitlines()) if index.is_file() else 0
    part = 1 + len(previous.get("resumed") or [])
    state: dict[str, Any] = {}
    for e in events:
        if e.get("event") == "step_finished" and e.get("status") == "ok" and e.get("step") in kept:
            state = e.get("state") or state
    return Resume(run_dir, str(previous.get("run_id", "")), skip, outputs, part, frames, previous, state)
