"""Reading a run record back: the one reader of ``events.jsonl``, ``summary.json`` and
``frames/frames.jsonl``.

Two manners. The *tolerant* readers (:func:`read_events`, :func:`glance_events`,
:func:`read_summary`, :func:`read_frames_index`) serve the commands that look at any record, a
killed or damaged one too (``runs``, ``show``, ``prune``, ``repair``, ``resume``): they return
what they could read and the problems met, and never raise for a bad file. The *strict* ones
(:func:`read_events_strict`, :func:`read_summary_strict`) serve code that needs a whole record
(a test) and raise ``ValueError`` naming the file and the line at fault. :func:`load_summary`
decodes summary.json for a caller that words its own errors (``resume``, a re-execution).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from microalign.engine._record.layout import EVENTS, SUMMARY, frames_index

__all__ = [
    "TORN",
    "glance_events",
    "load_summary",
    "parse_line",
    "read_events",
    "read_events_strict",
    "read_frames_index",
    "read_summary",
    "read_summary_strict",
]

TORN = f"{EVENTS} ends in a torn line (the process died while writing it)"
_VALUE_PREFIX = b'"event":"value"'
_TAIL_BYTES = 1 << 16


def parse_line(line: bytes) -> dict[str, Any] | None:
    """One record line as an object, or None if it is not one (not JSON, not UTF-8, an integer
    of 4,300 digits, nested too deep, not an object)."""
    try:
        obj = json.loads(line)
    except (ValueError, RecursionError):
        return None
    return obj if isinstance(obj, dict) else None


def _is_value(line: bytes) -> bool:
    # the writer puts t_s then event first: a value event is known without parsing it
    return _VALUE_PREFIX in line[:64]


def read_events(run_dir: Path, *, values: bool = False) -> tuple[list[dict[str, Any]], list[str]]:
    """Every event in ``events.jsonl`` (the bulky ``value`` ones only if asked) and the problems
    met: lines that are not events, a torn last line, a file that cannot be read."""
    try:
        data = (run_dir / EVENTS).read_bytes()
    except FileNotFoundError:
        return [], [f"no {EVENTS}"]
    except OSError as exc:
        return [], [f"{EVENTS} cannot be read: {exc.strerror or exc}"]
    lines = data.split(b"\n")
    torn = lines.pop() != b""
    events: list[dict[str, Any]] = []
    bad = 0
    for line in lines:
        if not values and _is_value(line):
            continue
        obj = parse_line(line)
        if obj is None:
            bad += 1
        else:
            events.append(obj)
    problems = [f"{EVENTS}: {bad} line(s) are not events"] if bad else []
    if torn:
        problems.append(TORN)
    return events, problems


def glance_events(run_dir: Path) -> tuple[dict[str, Any] | None, dict[str, Any] | None, str | None]:
    """The first and last whole events and a problem, as :func:`read_events` would find them,
    reading only the head and tail of ``events.jsonl`` (a long run's is large; listing the runs
    must stay fast)."""
    try:
        with open(run_dir / EVENTS, "rb") as f:
            head = f.readline()
            size = f.seek(0, 2)
            f.seek(max(0, size - _TAIL_BYTES))
            tail = f.read()
    except FileNotFoundError:  # a summary alone: nothing to glance at, nothing wrong
        return None, None, None
    except OSError as exc:
        return None, None, f"{EVENTS} cannot be read: {exc.strerror or exc}"
    first = parse_line(head) if head.endswith(b"\n") else None
    lines = tail.split(b"\n")
    torn = lines.pop() != b""  # the piece after the last newline: empty unless torn
    if size > _TAIL_BYTES:
        lines = lines[1:]  # the first piece may start mid-line
    last = next((e for e in map(parse_line, reversed(lines)) if e is not None), None)
    if first is None and size:
        problem = TORN if torn and not head.endswith(b"\n") else f"{EVENTS}: the first line is not an event"
        return None, last, problem
    return first, last, TORN if torn else None


def read_events_strict(run_dir: Path, *, values: bool = True) -> list[dict[str, Any]]:
    """Every event of ``events.jsonl``, in order; ``ValueError`` at the first line that is not
    one (``FILE:LINE: ...``), a torn last line included."""
    path = run_dir / EVENTS
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read: {exc.strerror or exc}") from None
    events: list[dict[str, Any]] = []
    lines = data.split(b"\n")
    if lines.pop() != b"":
        raise ValueError(f"{path}:{len(lines) + 1}: a torn line (the process died while writing it)")
    for n, line in enumerate(lines, 1):
        if not values and _is_value(line):
            continue
        obj = parse_line(line)
        if obj is None or not isinstance(obj.get("event"), str):
            raise ValueError(f"{path}:{n}: not an event: {line[:80]!r}")
        events.append(obj)
    return events


def load_summary(run_dir: Path) -> Any:
    """summary.json decoded, whatever it holds, for a caller that words its own errors:
    ``FileNotFoundError`` if there is none, ``OSError`` if it cannot be read, ``ValueError`` if it
    is not UTF-8 JSON (an integer of 4,300 digits included), ``RecursionError`` if it nests too
    deep."""
    return json.loads((run_dir / SUMMARY).read_text(encoding="utf-8"))


def read_summary(run_dir: Path) -> tuple[dict[str, Any] | None, str | None]:
    """``(summary, problem)``; both None when there is no summary.json."""
    if not (run_dir / SUMMARY).exists():
        return None, None
    try:
        data = load_summary(run_dir)
    except OSError as exc:
        return None, f"{SUMMARY} cannot be read: {exc.strerror or exc}"
    except UnicodeDecodeError:
        return None, f"{SUMMARY} is not UTF-8 text"
    except json.JSONDecodeError as exc:
        if not exc.doc.strip():
            return None, f"{SUMMARY} is empty"
        return None, f"{SUMMARY} is not valid JSON: {exc}"
    except (ValueError, RecursionError) as exc:  # an integer of 4300 digits, nesting too deep
        return None, f"{SUMMARY} cannot be read as a run's: {type(exc).__name__}: {str(exc)[:80]}"
    if not isinstance(data, dict) or not isinstance(data.get("status"), str):
        return None, f"{SUMMARY} holds no run status"
    return data, None


def read_summary_strict(run_dir: Path) -> dict[str, Any]:
    """summary.json, or ``ValueError`` naming it and what is wrong (missing included)."""
    summary, problem = read_summary(run_dir)
    if summary is None:
        raise ValueError(
            f"{run_dir / SUMMARY}: {problem or 'missing (the run has not ended, or was killed)'}"
        )
    return summary


def read_frames_index(run_dir: Path) -> tuple[list[dict[str, Any]], int]:
    """The lines of ``frames/frames.jsonl`` that are objects, and how many were not (a torn
    last line from a killed run, counted). No index: ``([], 0)``."""
    try:
        data = frames_index(run_dir).read_bytes()
    except FileNotFoundError:
        return [], 0
    entries: list[dict[str, Any]] = []
    bad = 0
    for line in data.split(b"\n"):
        if not line.strip():
            continue
        obj = parse_line(line)
        if obj is None:
            bad += 1
        else:
            entries.append(obj)
    return entries, bad
