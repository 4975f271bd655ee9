"""One run record for people and scripts (``microalign show``): what ran, how it ended, each
step's executions, the run control's events, warnings, the simulator's truth and the files."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microalign.engine._record.layout import SUMMARY
from microalign.engine._record.listing import (
    _FAILED,
    RunEntry,
    _duration,
    _json_float,
    _when,
    read_entry,
    run_folder,
)
from microalign.engine._record.reader import read_events, read_summary

__all__ = ["StepTally", "show_json", "show_run", "step_tallies"]


@dataclass(frozen=True)
class StepTally:
    """How the executions of one step (or one ``repeat``) ended, from ``events.jsonl``."""

    id: str
    use: str | None
    counts: Mapping[str, int] = field(default_factory=dict)
    """Executions by status: ok, failed, skipped, timeout, aborted, unfinished (started, no end)."""
    last: str = "unfinished"
    error: str | None = None
    """The last failed execution's error."""
    loop: str | None = None
    """For a ``repeat``: "2 iterations, converged", "skipped", "stopped in iteration 3"."""


def step_tallies(events: Sequence[Mapping[str, Any]]) -> list[StepTally]:
    """Each step's (and each repeat's) executions, in the order they first ran."""
    uses: dict[str, str | None] = {}
    counts: dict[str, dict[str, int]] = {}
    last: dict[str, str] = {}
    errors: dict[str, str] = {}
    loops: dict[str, str] = {}

    def note(step: str, status: str) -> None:
        tally = counts.setdefault(step, {})
        tally[status] = tally.get(status, 0) + 1
        last[step] = status

    for e in events:
        kind, step = e.get("event"), str(e.get("step") or e.get("id") or "")
        if kind == "step_started":
            uses[step] = str(e.get("use")) if e.get("use") else uses.get(step)
            note(step, "unfinished")
        elif kind == "step_finished":
            status = str(e.get("status") or "?")
            if counts.get(step, {}).get("unfinished"):
                counts[step]["unfinished"] -= 1
            note(step, status)
            if status in _FAILED and e.get("error"):
                errors[step] = str(e["error"])
        elif kind == "step_skipped":
            uses.setdefault(step, None)
            note(step, "skipped")
        elif kind == "iteration_started" and step:
            uses.setdefault(step, "repeat")
            loops[step] = f"stopped in iteration {e.get('iteration')}"
        elif kind == "repeat_finished" and step:
            uses.setdefault(step, "repeat")
            n = e.get("iterations")
            loops[step] = f"{n} iteration{'s' * (n != 1)}, " + (
                "converged" if e.get("converged") else "not converged"
            )
        elif kind == "repeat_skipped" and step:
            uses.setdefault(step, "repeat")
            loops[step] = "skipped"
    return [
        StepTally(
            step,
            use,
            {k: v for k, v in counts.get(step, {}).items() if v},
            last.get(step, "repeat" if step in loops else "unfinished"),
            errors.get(step),
            loops.get(step),
        )
        for step, use in uses.items()
    ]


def _executions(tallies: Sequence[StepTally]) -> dict[str, int]:
    total: dict[str, int] = {}
    for t in tallies:
        for status, n in t.counts.items():
            total[status] = total.get(status, 0) + n
    return total


def _files(run_dir: Path) -> dict[str, tuple[int, int | None]]:
    """``name: (bytes, files)`` for what the folder holds; a sub-folder (``frames/``) is summed,
    with its file count (None for a plain file)."""
    out: dict[str, tuple[int, int | None]] = {}
    try:
        for p in sorted(run_dir.iterdir()):
            if p.is_dir():
                sizes = [f.stat().st_size for f in p.rglob("*") if f.is_file()]
                out[p.name + "/"] = (sum(sizes), len(sizes))
            elif p.is_file():
                out[p.name] = (p.stat().st_size, None)
    except OSError:  # a file vanished or is unreadable: list what could be read
        pass
    return out


def _size(n: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


@dataclass(frozen=True)
class _Run:
    entry: RunEntry
    summary: dict[str, Any] | None
    events: list[dict[str, Any]]
    problems: list[str]
    tallies: list[StepTally]


def _load(run_dir: Path) -> _Run:
    run_dir = run_folder(run_dir)
    entry = read_entry(run_dir)
    summary, summary_problem = read_summary(run_dir)
    events, problems = read_events(run_dir)
    if summary_problem:
        problems = [summary_problem, *problems]
    return _Run(entry, summary, events, problems, step_tallies(events))


def show_json(run_dir: Path) -> dict[str, Any]:
    """One run as JSON data (``--json``): its summary (or what the events tell of a run without
    one), each step's tally, execution counts, problems and the folder's files with sizes."""
    run = _load(run_dir)
    e = run.entry
    created = next((x for x in run.events if x.get("event") == "run_created"), {})
    base: dict[str, Any] = run.summary or {
        "run_id": e.run_id,
        "recipe": e.recipe,
        "recipe_file": created.get("file"),
        "run_dir": str(e.run_dir),
        "status": e.status,
        "dry_run": e.dry_run,
        "emulated": e.emulated,
        "duration_s": _json_float(e.duration_s),
        "error": {"message": e.error} if e.error else None,
    }
    return {
        **base,
        "started": e.started.isoformat(timespec="seconds") if e.started else None,
        "step_counts": [
            {
                "step": t.id,
                "use": t.use,
                "counts": dict(t.counts),
                "last": t.last,
                "error": t.error,
                "loop": t.loop,
            }
            for t in run.tallies
        ],
        "executions": _executions(run.tallies),
        "problems": run.problems,
        "files": {name: size for name, (size, _) in _files(e.run_dir).items()},
    }


def _tally_text(t: StepTally) -> str:
    if t.loop is not None and not t.counts:
        return t.loop
    parts = [f"{n} {status}" for status, n in t.counts.items()]
    if sum(t.counts.values()) == 1:
        return t.last
    return ", ".join(parts) + (f" (last {t.last})" if len(parts) > 1 else "")


def _indented(text: str, prefix: str) -> Iterator[str]:
    for line in text.splitlines():
        yield prefix + line


CONTROL_EVENTS = frozenset(
    {
        "paused",
        "resumed",
        "step_retry",
        "step_error_skipped",
        "suspended",
        "suspension_cleared",
        "confirmed",
        "declined",
    }
)
"""The run control's events (see engine/_run/control.py, engine/_run/supervisor.py and engine/_run/policy.py)."""


def show_run(run_dir: Path) -> str:
    """One run's summary for people: what ran, how it ended, its outputs, each step's
    executions, warnings, device problems, the simulator's truth and the files."""
    from microalign.engine._core.text import format_value

    run = _load(run_dir)
    e, s = run.entry, run.summary or {}
    created = next((x for x in run.events if x.get("event") == "run_created"), {})
    recipe_file = s.get("recipe_file") or created.get("file")
    status = e.status
    if status == "incomplete":
        status += f" (no {SUMMARY} and no live process: the run was killed; `microalign repair` salvages it)"
    duration = _duration(e.duration_s) + (
        " up to the last event" if run.summary is None and e.duration_s else ""
    )
    head = [
        ("run", e.run_id),
        ("recipe", e.recipe + (f" ({recipe_file})" if recipe_file else "")),
        ("folder", str(e.run_dir)),
        ("status", status),
        ("started", _when(e.started)),
        ("duration", duration),
        ("mode", "dry run, serial devices emulated" if e.emulated else "dry run" if e.dry_run else "real"),
    ]
    out = [f"{k:<9} {v}" for k, v in head]
    if run.problems:
        out += ["", "problems:", *(f"  {p}" for p in run.problems)]
    outputs = s.get("outputs") or {}
    if isinstance(outputs, dict) and outputs:
        w = max(len(k) for k in outputs)
        out += ["", "result:", *(f"  {k:<{w}}  {format_value(v)}" for k, v in outputs.items())]
    error = s.get("error") if run.summary is not None else e.error
    if error:
        kind = error.get("kind") if isinstance(error, dict) else None
        message = str(error.get("message") if isinstance(error, dict) else error)
        out += ["", "error" + (f" ({kind}):" if kind else ":"), *_indented(message, "  ")]
    if run.tallies:
        total = _executions(run.tallies)
        n = sum(total.values())
        counts = ", ".join(f"{v} {k}" for k, v in total.items())
        out += ["", f"steps: {n} execution{'s' * (n != 1)}" + (f" ({counts})" if counts else "")]
        w_id = max(len(t.id) for t in run.tallies)
        w_use = max(len(t.use or "-") for t in run.tallies)
        for t in run.tallies:
            out.append(f"  {t.id:<{w_id}}  {t.use or '-':<{w_use}}  {_tally_text(t)}")
            if t.error:
                out.extend(_indented(t.error, "      "))
    control = [str(x.get("message")) for x in run.events if x.get("event") in CONTROL_EVENTS]
    if control:
        out += ["", "run control:", *(f"  {c}" for c in control)]
    warnings = [str(x.get("message")) for x in run.events if x.get("event") == "warning"]
    if warnings:
        out += ["", "warnings:", *(f"  {w}" for w in warnings)]
    device_problems = s.get("device_problems")
    if isinstance(device_problems, list) and device_problems:
        out += ["", "device problems:", *(f"  {p}" for p in device_problems)]
    out += _truth_lines(s.get("truth"), format_value)
    files = _files(e.run_dir)
    if files:
        w = max(len(k) for k in files)
        out += ["", "files:"]
        for name, (size, count) in files.items():
            many = "" if count is None else f"  ({count} file{'s' * (count != 1)})"
            out.append(f"  {name:<{w}}  {_size(size):>9}{many}")
    return "\n".join(out)


def _truth_lines(truth: Any, fmt: Callable[[Any], str]) -> list[str]:
    """The simulator's truth, briefly: its plain values; lists and tables stay in summary.json."""
    if not isinstance(truth, dict) or not truth:
        return []
    plain = {k: v for k, v in truth.items() if isinstance(v, (int, float, str, bool)) and k != "simulated"}
    rest = len(truth) - len(plain) - ("simulated" in truth)
    lines = ["", "truth (simulated):" if truth.get("simulated") is True else "truth:"]
    if plain:
        w = max(len(k) for k in plain)
        lines += [f"  {k:<{w}}  {fmt(v)}" for k, v in plain.items()]
    if rest:
        lines.append(f"  (and {rest} more in {SUMMARY})")
    return lines
