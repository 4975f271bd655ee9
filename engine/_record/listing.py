"""The run records under a logs folder: read them and list them (``microalign runs``);
:mod:`microalign.engine._record.show` shows one (``microalign show``).

Reads what :mod:`microalign.engine._record.writer` writes, through
:mod:`microalign.engine._record.reader`; writes nothing. A folder that cannot be read
cleanly (a run killed mid-way, a torn last line in ``events.jsonl``, a corrupt ``summary.json``)
is listed with its ``problem``: one bad folder never hides the others nor raises.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from microalign.engine._core.errors import MicroalignError
from microalign.engine._record.layout import CONTROL_SOCKET, EVENTS, SUMMARY, is_run
from microalign.engine._record.reader import glance_events, read_summary

__all__ = [
    "MAX_COLUMNS",
    "STATUSES",
    "RunEntry",
    "RunsTable",
    "check_status",
    "find_runs",
    "format_output",
    "format_runs",
    "output_names",
    "read_entry",
    "resolve_run",
    "run_folder",
    "runs_json",
    "runs_table",
    "select_runs",
]

STATUSES = ("succeeded", "failed", "aborted", "killed", "running", "paused", "incomplete", "unreadable")
"""What a listed run's status can be: the runner's final ones, ``killed`` (marked so by
``microalign repair``), ``running`` and ``paused`` (its control socket answers), ``incomplete``
(events but no summary and no live run: killed and not yet repaired) and ``unreadable``
(``summary.json`` is corrupt)."""

_NAME = re.compile(r"(?P<stamp>\d{8}-\d{6})-(?P<slug>.+)-(?P<id>[0-9a-f]{6})")
_TIME = "%Y-%m-%d %H:%M:%S"
_LOGS_HINT = "point at another with --logs DIR or $MICROALIGN_LOGS"
_FAILED = ("failed", "timeout", "aborted")
_NON_FINITE = ("nan", "inf", "-inf")
"""How summary.json spells the non-finite floats."""


@dataclass(frozen=True)
class RunEntry:
    """One run folder as listed."""

    run_dir: Path
    run_id: str
    started: datetime | None
    """Local, timezone-aware; from ``summary.json``, else from the folder name."""
    recipe: str
    status: str
    """One of :data:`STATUSES`."""
    dry_run: bool
    emulated: bool
    duration_s: float | None
    """For an ``incomplete`` run: the time up to its last recorded event."""
    error: str | None
    """The first line of the run's error message."""
    problem: str | None = None
    """Why the folder could not be read cleanly."""
    outputs: Mapping[str, Any] = field(default_factory=dict)
    """The recipe's outputs as ``summary.json`` holds them, in the recipe's declared order (a name
    whose reference had no value holds None); empty for a run without a summary."""


# ------------------------------------------------------------------ reading one folder
def _num(value: Any) -> float | None:
    """A float from summary data: numbers, and the strings non-finite floats are stored as."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str) and value in _NON_FINITE:
        return float(value)
    return None


def _from_name(run_dir: Path) -> tuple[str, str, datetime | None]:
    """``(run_id, recipe, started)`` from a folder named ``<YYYYmmdd-HHMMSS>-<recipe>-<id>``."""
    m = _NAME.fullmatch(run_dir.name)
    if m is None:
        return run_dir.name, "?", None
    try:
        started = datetime.strptime(m["stamp"], "%Y%m%d-%H%M%S").astimezone()
    except ValueError:
        started = None
    return m["id"], m["slug"], started


def _first_line(text: Any) -> str | None:
    if text is None:
        return None
    lines = str(text).strip().splitlines()
    return lines[0] if lines else None


def _error_message(error: Any) -> str | None:
    return _first_line(error.get("message") if isinstance(error, dict) else error)


def read_entry(run_dir: Path) -> RunEntry:
    """One run folder as listed; never raises for what is inside the folder."""
    run_id, recipe, started = _from_name(run_dir)
    summary, problem = read_summary(run_dir)
    if summary is not None:
        wall = _num(summary.get("started_wall"))
        if wall is not None and math.isfinite(wall):
            started = datetime.fromtimestamp(wall).astimezone()
        outputs = summary.get("outputs")
        status = summary["status"]
        if (live := _live(run_dir)) != "incomplete":
            status = live  # a resumed run: its old summary stays until it ends
        return RunEntry(
            run_dir,
            str(summary.get("run_id") or run_id),
            started,
            str(summary.get("recipe") or recipe),
            status,
            summary.get("dry_run") is True,
            summary.get("emulated") is True,
            _num(summary.get("duration_s")),
            _error_message(summary.get("error")),
            outputs={str(k): v for k, v in outputs.items()} if isinstance(outputs, dict) else {},
        )
    first, last, events_problem = glance_events(run_dir)
    created = first if first is not None and first.get("event") == "run_created" else {}
    duration = _num(last.get("t_s")) if last is not None else None
    error = _error_message(last.get("error")) if last is not None else None
    return RunEntry(
        run_dir,
        str(created.get("run_id") or run_id),
        started,
        str(created.get("recipe") or recipe),
        "unreadable" if problem else _live(run_dir),
        created.get("dry_run") is True,
        created.get("emulated") is True,
        duration,
        error,
        "; ".join(p for p in (problem, events_problem) if p) or None,
    )


def _live(run_dir: Path) -> str:
    """``running`` or ``paused`` if the run's process answers on its control socket, else
    ``incomplete``."""
    from microalign.engine._core.ctl import request

    if not os.path.lexists(run_dir / CONTROL_SOCKET):
        return "incomplete"
    try:
        reply = request(run_dir, "status", timeout_s=1.0)
    except MicroalignError:
        return "incomplete"
    return "paused" if reply.get("state") == "paused" else "running"


# ------------------------------------------------------------------ listing
def _run_folders(logs_dir: Path) -> list[Path]:
    if not logs_dir.exists():
        raise MicroalignError(f"no run records at {logs_dir}: the folder does not exist ({_LOGS_HINT})")
    if not logs_dir.is_dir():
        raise MicroalignError(f"{logs_dir} is not a folder of run records ({_LOGS_HINT})")
    try:
        return [p for p in logs_dir.iterdir() if p.is_dir() and is_run(p)]
    except OSError as exc:
        raise MicroalignError(f"cannot list {logs_dir}: {exc.strerror or exc}") from None


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


def find_runs(logs_dir: Path) -> list[RunEntry]:
    """Every run folder directly under ``logs_dir`` (one holding events.jsonl or summary.json),
    newest first."""
    entries = [read_entry(p) for p in _run_folders(logs_dir)]

    def newest(e: RunEntry) -> tuple[float, str]:
        return (e.started.timestamp() if e.started else _mtime(e.run_dir), e.run_dir.name)

    return sorted(entries, key=newest, reverse=True)


def select_runs(
    entries: Sequence[RunEntry],
    *,
    recipe: str | None = None,
    status: str | None = None,
    limit: int | None = None,
) -> list[RunEntry]:
    """The entries whose recipe name contains ``recipe`` (any case) and whose status is
    ``status`` (or starts with it: ``fail``), at most the first (newest) ``limit``."""
    chosen = list(entries)
    if recipe:
        chosen = [e for e in chosen if recipe.lower() in e.recipe.lower()]
    if status:
        wanted = _status(status)
        chosen = [e for e in chosen if e.status == wanted]
    if limit is not None:
        if limit < 0:
            raise MicroalignError(f"-n {limit}: give a count of runs, 0 or more")
        chosen = chosen[:limit]
    return chosen


def check_status(text: str) -> str:
    """The status ``--status TEXT`` names (a status or the start of one); MicroalignError if none."""
    return _status(text)


def _status(text: str) -> str:
    key = text.strip().lower()
    matches = [s for s in STATUSES if s.startswith(key)] if key else []
    if key in STATUSES:
        return key
    if len(matches) == 1:
        return matches[0]
    raise MicroalignError(f"--status {text!r}: not a run status; one of {', '.join(STATUSES)}")


def _mode(dry_run: bool, emulated: bool) -> str:
    return "emulated" if emulated else "dry run" if dry_run else ""


def _duration(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "-"
    if seconds < 60:
        return f"{seconds:.2f} s"
    minutes, secs = divmod(round(seconds), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    return f"{minutes // 60} h {minutes % 60:02d} min"


def _when(started: datetime | None) -> str:
    return started.strftime(_TIME) if started else "-"


MAX_COLUMNS = 6
"""At most this many output columns in a table, unless they are named (``--columns``)."""
_SHORT = 32
"""A string output longer than this makes no column (a path, a message)."""


def _scalar(value: Any) -> bool:
    """Whether an output value makes a column: a number, a boolean or a short one-line string."""
    if isinstance(value, (bool, int, float)):
        return True
    return isinstance(value, str) and len(value) <= _SHORT and "\n" not in value


def _numeric(value: Any) -> bool:
    if isinstance(value, str):
        return value in _NON_FINITE
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def format_output(value: Any) -> str:
    """An output value in a table cell: numbers to 4 significant digits (whole numbers under a
    million as they are), booleans as YAML writes them, no value as ``-``, strings cut short, a
    list or a table by its size."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int) and abs(value) < 1_000_000:
        return str(value)
    if isinstance(value, (int, float)):
        return f"{value:.4g}"
    if isinstance(value, list):
        return f"({len(value)} values)"
    if isinstance(value, dict):
        return "(table)"
    return _cut(" ".join(str(value).split()), _SHORT)


def output_names(entries: Iterable[RunEntry]) -> list[str]:
    """Every output name of the entries, whatever its value: newest run first, each run's in its
    recipe's declared order."""
    return list(dict.fromkeys(name for e in entries for name in e.outputs))


@dataclass(frozen=True)
class RunsTable:
    """The cells of ``microalign runs``' table (:func:`runs_table`)."""

    header: tuple[str, ...]
    rows: list[tuple[str, ...]]
    """One per entry. An output cell is blank for a run without that output, ``-`` for a run whose
    output has no value."""
    right: frozenset[int]
    """The columns aligned right: duration and the numeric outputs."""
    left_out: list[str]
    """The scalar outputs that got no column: beyond :data:`MAX_COLUMNS`, or too wide for ``width``."""


def _output_cell(entry: RunEntry, name: str) -> str:
    return format_output(entry.outputs[name]) if name in entry.outputs else ""


def runs_table(
    entries: Sequence[RunEntry],
    *,
    columns: Sequence[str] | None = None,
    width: int | None = None,
    most: int = MAX_COLUMNS,
) -> RunsTable:
    """The table of ``entries``: started, recipe, status, duration, then their outputs, then the
    run folder.

    The output columns are ``columns`` if given; else every output that is a scalar (a number, a
    boolean, a short string) in at least one entry, in the order of :func:`output_names`, and of
    more than ``most`` the ``most`` present in the most entries. ``width`` (the terminal's)
    shortens lines: the run id instead of the folder name, then the recipe cut, then (unless
    ``columns`` is given) the outputs present in the fewest entries left out.
    """
    scalar = [n for n in output_names(entries) if any(_scalar(e.outputs.get(n)) for e in entries)]
    present = {n: sum(n in e.outputs for e in entries) for n in scalar}
    ranked = sorted(scalar, key=lambda n: -present[n])  # stable: ties keep their order
    names = list(columns) if columns is not None else [n for n in scalar if n in ranked[:most]]

    def build(names: Sequence[str], short: bool, recipe_w: int | None) -> list[tuple[str, ...]]:
        header = ("started", "recipe", "status", "duration", *names, "run")
        rows = [
            (
                _when(e.started),
                e.recipe if recipe_w is None else _cut(e.recipe, recipe_w),
                e.status + (f" ({m})" if (m := _mode(e.dry_run, e.emulated)) else ""),
                _duration(e.duration_s),
                *(_output_cell(e, n) for n in names),
                e.run_id if short else e.run_dir.name,
            )
            for e in entries
        ]
        return [header, *rows]

    def fit(names: Sequence[str]) -> list[tuple[str, ...]]:
        table = build(names, True, None)
        over = _line_width(table) - (width or 0)
        recipe_w = max(len(r[1]) for r in table)
        if over > 0 and recipe_w > 8:
            table = build(names, True, max(8, recipe_w - over))
        return table

    table = build(names, False, None)
    if width is not None and _line_width(table) > width:
        table = fit(names)
        while columns is None and names and _line_width(table) > width:
            names.remove(next(n for n in reversed(ranked) if n in names))
            table = fit(names)
    right = {3} | {
        4 + i
        for i, n in enumerate(names)
        if all(_numeric(e.outputs[n]) for e in entries if e.outputs.get(n) is not None)
    }
    left_out = [n for n in scalar if n not in names] if columns is None else []
    return RunsTable(table[0], table[1:], frozenset(right), left_out)


def format_runs(
    entries: Sequence[RunEntry],
    *,
    width: int | None = None,
    logs_dir: Path | None = None,
    recipe: str | None = None,
    status: str | None = None,
    columns: Sequence[str] | None = None,
) -> str:
    """A table, one line per run (see :func:`runs_table`), a line on the output columns left out,
    then the problems of folders that could not be read cleanly.

    ``logs_dir``, ``recipe`` and ``status`` only word the message for no runs.
    """
    if not entries:
        where = f" under {logs_dir}" if logs_dir is not None else ""
        which = [f"recipe matching {recipe!r}"] if recipe else []
        which += [f"status {_status(status)}"] if status else []
        return f"no runs{where}" + (" with " + " and ".join(which) if which else "")
    t = runs_table(entries, columns=columns, width=width)
    table = [t.header, *t.rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(t.header))]
    lines = [
        "  ".join(
            c.rjust(w) if i in t.right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
        ).rstrip()
        for r in table
    ]
    if t.left_out:
        n = len(t.left_out)
        names = ", ".join(t.left_out[:6]) + (f" and {n - 6} more" if n > 6 else "")
        lines += [
            "",
            f"{n} more output column{'s' * (n != 1)} left out ({names}): "
            "`--recipe NAME` narrows the list, `--columns a,b` picks the columns",
        ]
    problems = [f"  {e.run_dir.name}: {e.problem}" for e in entries if e.problem]
    return "\n".join(lines + (["", "problems:", *problems] if problems else []))


def _line_width(table: Sequence[Sequence[str]]) -> int:
    return sum(max(len(r[i]) for r in table) for i in range(len(table[0]))) + 2 * (len(table[0]) - 1)


def _cut(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def _json_float(value: float | None) -> float | str | None:
    return value if value is None or math.isfinite(value) else str(value)


def runs_json(entries: Sequence[RunEntry]) -> list[dict[str, Any]]:
    """The entries as plain JSON data (``--json``), with every output; times in ISO 8601 with the
    UTC offset."""
    return [
        {
            "run_dir": str(e.run_dir),
            "run_id": e.run_id,
            "started": e.started.isoformat(timespec="seconds") if e.started else None,
            "recipe": e.recipe,
            "status": e.status,
            "dry_run": e.dry_run,
            "emulated": e.emulated,
            "duration_s": _json_float(e.duration_s),
            "outputs": dict(e.outputs),
            "error": e.error,
            "problem": e.problem,
        }
        for e in entries
    ]


# ------------------------------------------------------------------ one run
def run_folder(path: Path) -> Path:
    """The run folder ``path`` names: the folder itself, or its summary.json or events.jsonl."""
    if path.is_file() and path.name in (SUMMARY, EVENTS) and is_run(path.parent):
        return path.parent
    if path.is_dir() and is_run(path):
        return path
    if path.is_dir():
        raise MicroalignError(f"{path} is not a run folder: it holds neither {EVENTS} nor {SUMMARY}")
    if path.exists():
        raise MicroalignError(f"{path} is not a run folder, nor the {SUMMARY} or {EVENTS} of one")
    raise MicroalignError(f"{path}: no such run folder")


def resolve_run(arg: str, logs_dir: Path) -> Path:
    """The run folder ``arg`` names: a path (see :func:`run_folder`), else a run id or folder
    name under ``logs_dir``, or the start of exactly one."""
    path = Path(arg)
    if path.exists() or "/" in arg or not arg:
        return run_folder(path)
    if not logs_dir.is_dir():
        raise MicroalignError(
            f"no run {arg!r}: not a path, and there are no run records at {logs_dir} to look it up in "
            f"({_LOGS_HINT})"
        )
    ids = {p: _from_name(p)[0] for p in _run_folders(logs_dir)}
    exact = [p for p, i in ids.items() if arg in (i, p.name)]
    found = exact or sorted(
        (p for p, i in ids.items() if i.startswith(arg) or p.name.startswith(arg)), reverse=True
    )
    if len(found) == 1:
        return found[0]
    if not found:
        raise MicroalignError(
            f"no run {arg!r} under {logs_dir}: not a path, nor the start of a run id or folder name there "
            "(`microalign runs` lists them)"
        )
    names = ", ".join(p.name for p in found[:10]) + (
        f" and {len(found) - 10} more" if len(found) > 10 else ""
    )
    raise MicroalignError(
        f"run {arg!r} is ambiguous: {len(found)} runs under {logs_dir} match ({names}); give more of the id"
    )
