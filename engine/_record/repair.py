"""``microalign repair RUN_DIR``: what a killed run leaves, made whole, and the run marked killed.

A run whose process was killed (SIGKILL, a power cut) has no ``summary.json``, no
``run_finished`` event, perhaps a torn last line in ``events.jsonl`` and in
``frames/frames.jsonl``, and a ``run.rrd`` without its footer. Everything it wrote before that
is intact: events are flushed one by one, the recording after every step, a frame's line only
once its PNG is on disk. Repair:

- keeps every whole event; a torn last line is moved to ``events.torn`` (nothing is deleted);
- rebuilds the summary from the events: each finished step's outputs (the last execution's, as
  the runner keeps them), the repeats' iterations, the recipe's outputs where they can be
  evaluated from those, the step that was running, status ``killed``;
- asks each plugin that writes into the record to make its file whole
  (``microalign_repair_record``): the recorder repairs ``run.rrd`` with Rerun's own tools and
  keeps the original as ``run.rrd.killed``;
- ends ``frames.jsonl`` at its last whole line (the torn part to ``frames.torn``);
- appends a ``run_finished`` event (``status: killed``, ``repaired: true``) and writes
  ``summary.json`` and ``repair.json`` (what was found and done).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microalign.engine._core.errors import MicroalignError, RecipeError, write_failure
from microalign.engine._recipe import expr
from microalign.engine._recipe.source import load_file
from microalign.engine._record.layout import (
    CONTROL_SOCKET,
    EVENTS,
    FRAMES_DIR,
    FRAMES_INDEX,
    REPAIR,
    RESOLVED_RECIPE,
    SUMMARY,
    SUMMARY_TMP,
    frames_index,
)
from microalign.engine._record.reader import read_summary
from microalign.engine._record.writer import RESERVE_NAME, record_busy

__all__ = ["Repair", "repair_run"]


@dataclass
class Repair:
    """What repair found and did."""

    run_dir: Path
    events: int = 0
    steps_finished: int = 0
    running: str | None = None
    frames: int = 0
    actions: list[str] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=lambda: {"recording": "absent"})
    """The plugins' files by kind, and how each was found or left (``repair.json`` has them at
    its top level: ``"recording": "repaired"``)."""
    status: str = "killed"  # the status the record ends with
    summary_kept: bool = False
    """The run had ended whole (``--force``): only its files were looked at, its events and
    summary left as they are."""

    @property
    def recording(self) -> str:
        return self.files.get("recording", "absent")

    def as_json(self) -> dict[str, Any]:
        return {
            "run_dir": str(self.run_dir),
            "events": self.events,
            "steps_finished": self.steps_finished,
            "running": self.running,
            "frames": self.frames,
            **self.files,
            "actions": self.actions,
            "status": self.status,
            **({"summary_kept": True} if self.summary_kept else {}),
        }


def _split_torn(path: Path, torn: Path) -> tuple[list[str], bool]:
    """The whole lines of a JSON-lines file; a torn last line is moved to ``torn``."""
    data = path.read_bytes()
    lines = data.split(b"\n")
    whole, tail = lines[:-1], lines[-1]
    good: list[str] = []
    for i, raw in enumerate(whole):
        try:
            json.loads(raw)
            good.append(raw.decode("utf-8"))
        except (ValueError, RecursionError):  # not JSON or UTF-8; a 4300-digit integer; too deep
            if i == len(whole) - 1 and not tail:  # the last line, torn and then ended by a newline
                tail = raw
            else:
                raise MicroalignError(
                    f"{path}:{i + 1}: not JSON: this is not a run's own file, not repairing"
                ) from None
    if not tail.strip():
        return good, False
    torn.write_bytes(tail)
    path.write_bytes(("\n".join(good) + "\n").encode("utf-8") if good else b"")
    return good, True


def _outputs(run_dir: Path, steps: dict[str, Any]) -> dict[str, Any]:
    """The recipe's outputs that can be evaluated from the finished steps' outputs (others: None).

    The recipe is read as the runner reads it (YAML 1.2, :mod:`~microalign.engine._recipe.source`):
    read by YAML 1.1, ``on`` would be true and ``0o17`` a string, and an output differ from the
    one the run would have given."""
    try:
        recipe = load_file(run_dir / RESOLVED_RECIPE, lenient=True).data
    except RecipeError:  # missing, unreadable or not YAML: no outputs can be evaluated
        return {}
    declared = recipe.get("outputs") if isinstance(recipe, dict) else None
    if not isinstance(declared, dict):
        return {}
    variables = recipe.get("vars") if isinstance(recipe.get("vars"), dict) else {}

    def lookup(ref: expr.Ref) -> Any:
        head, rest = ref.path[0], ref.path[1:]
        value: Any = variables if head == "vars" else steps[str(head)]
        for part in rest:
            value = value[part]
        return value

    out: dict[str, Any] = {}
    for name, text in declared.items():
        try:
            template = expr.parse_template(text) if isinstance(text, str) else None
            out[name] = expr.render(template, lookup) if template is not None else text
        except (expr.ExprError, KeyError, IndexError, TypeError):
            out[name] = None
    return out


def repair_run(run_dir: Path, hook: Any = None, *, force: bool = False) -> Repair:
    """Make a killed run's record whole and mark it ``killed`` (see the module's docstring); or
    a finished run's whose summary could not be written (a full disk), with its true status.
    ``hook`` is the plugin manager's ``pm.hook``: the plugins' files are repaired through it (none
    without it)."""
    try:
        return _repair(run_dir, force, hook)
    except OSError as exc:
        raise MicroalignError(
            f"{run_dir}: cannot repair: {write_failure(exc)}; nothing was lost, run repair again"
        ) from None


def _repair(run_dir: Path, force: bool, hook: Any) -> Repair:
    events_path = run_dir / EVENTS
    if not events_path.is_file():
        raise MicroalignError(f"{run_dir}: not a run folder (no {EVENTS})")
    if record_busy(run_dir):
        raise MicroalignError(
            f"{run_dir}: the run is live (its process, or a resume of it, holds the record): repair is "
            "for a run whose process is gone"
        )
    if not force:
        ended, _ = read_summary(run_dir)  # a corrupt one, holding no run status, ends nothing
        if ended is not None:
            raise MicroalignError(f"{run_dir}: the run ended ({ended['status']}): nothing to repair")
    report = Repair(run_dir)
    lines, torn = _split_torn(events_path, run_dir / "events.torn")
    if torn:
        report.actions.append(f"a torn last line of {EVENTS} moved to events.torn")
    events = [json.loads(line) for line in lines]
    report.events = len(events)
    created: dict[str, Any] = next((e for e in events if e.get("event") == "run_created"), {})
    steps: dict[str, Any] = {}
    running: dict[int, str] = {}
    executed = 0
    last_error: dict[str, Any] | None = None
    finished: dict[str, Any] | None = None
    ended_whole: dict[str, Any] | None = None
    for e in events:
        kind = e.get("event")
        if kind == "step_started":
            running[e.get("seq", -1)] = e.get("step", "?")
            executed += 1
        elif kind == "step_finished":
            running.pop(e.get("seq", -1), None)
            if e.get("status") == "ok":
                steps[e["step"]] = e.get("outputs", {})
                report.steps_finished += 1
            elif e.get("error"):
                last_error = {"kind": "StepFailed", "message": e.get("error"), "step": e.get("step")}
        elif kind == "step_skipped":
            steps.pop(e.get("step"), None)
            executed += 1
        elif kind == "repeat_finished" and e.get("id"):
            steps[e["id"]] = {"iterations": e.get("iterations"), "converged": e.get("converged")}
        elif kind == "run_finished":
            if e.get("summary_written") is not False and force and (run_dir / SUMMARY).is_file():
                ended_whole = e  # it ended whole: with --force, only its files (the recording) are repaired
            elif e.get("summary_written") is not False:
                raise MicroalignError(
                    f"{run_dir}: the run finished ({e.get('status')}) but has no {SUMMARY}; not a kill"
                )
            finished = e  # its summary could not be written (a full disk): rebuilt with its status
    report.running = next(iter(running.values()), None)
    where = f" during step {report.running!r}" if report.running else ""
    message = f"the run's process ended without finishing (killed?){where}"
    for leftover in (RESERVE_NAME, CONTROL_SOCKET, SUMMARY_TMP):
        if (run_dir / leftover).exists():
            (run_dir / leftover).unlink()
            report.actions.append(f"{leftover}, left by the run, removed")
    frames = frames_index(run_dir)
    if frames.is_file():
        good, torn_frames = _split_torn(frames, run_dir / FRAMES_DIR / "frames.torn")
        report.frames = len(good)
        if torn_frames:
            report.actions.append(
                f"a torn last line of {FRAMES_DIR}/{FRAMES_INDEX} moved to {FRAMES_DIR}/frames.torn"
            )
    for repaired in hook.microalign_repair_record(run_dir=run_dir) if hook is not None else ():
        report.files[repaired.kind] = repaired.state
        report.actions.extend(repaired.actions)
    if ended_whole is not None:
        report.status, report.summary_kept = str(ended_whole.get("status")), True
        report.actions.append(f"{EVENTS} and {SUMMARY} kept as they are: the run had ended")
        _write(run_dir / REPAIR, json.dumps(report.as_json(), indent=2) + "\n")
        return report
    name = run_dir.name
    summary = {
        "run_id": created.get("run_id", name.rsplit("-", 1)[-1]),
        "recipe": created.get("recipe", "?"),
        "recipe_file": created.get("file"),
        "recipe_dir": created.get("recipe_dir"),
        "run_dir": str(run_dir),
        "status": finished.get("status", "failed") if finished else "killed",
        "dry_run": bool(created.get("dry_run", False)),
        "emulated": bool(created.get("emulated", False)),
        "started_wall": created.get("started_wall"),
        "duration_s": round(float(events[-1].get("t_s", 0.0)), 6) if events else 0.0,
        "steps_executed": executed,
        "outputs": _outputs(run_dir, steps),
        "steps": steps,
        "error": {
            "kind": "killed",
            "message": message,
            **({"step": report.running} if report.running else {}),
        },
        "device_problems": [],
        "repaired": report.as_json(),
    }
    if finished is not None:
        report.status = str(summary["status"])
        summary["repaired"] = report.as_json()
        summary["error"] = finished.get("error")
        summary["record_incomplete"] = (
            "the summary was rebuilt from the events: it was not written at the end"
        )
    if last_error is not None:
        summary["last_step_error"] = last_error
    if finished is not None:
        report.actions.append(
            f"{SUMMARY} rebuilt from the events; the run finished ({summary['status']}) but its "
            "summary had not been written"
        )
    else:
        report.actions.append(f"{SUMMARY} rebuilt from the events; the run marked killed")
    # repair.json first and summary.json (atomically) next: the summary is what says "repaired"
    _write(run_dir / REPAIR, json.dumps(report.as_json(), indent=2) + "\n")
    tmp = run_dir / SUMMARY_TMP
    try:
        _write(tmp, json.dumps(summary, indent=2, default=str) + "\n")
        os.replace(tmp, run_dir / SUMMARY)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    if finished is not None:
        return report
    with events_path.open("a", encoding="utf-8") as f:
        last_t = events[-1].get("t_s", 0.0) if events else 0.0
        f.write(
            json.dumps(
                {
                    "t_s": last_t,
                    "event": "run_finished",
                    "status": "killed",
                    "error": summary["error"],
                    "repaired": True,
                }
            )
            + "\n"
        )
    return report


def _write(path: Path, text: str) -> None:
    """``path.write_text`` whose failure names the file (a failed write() alone does not)."""
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, exc.filename or str(path)) from None
