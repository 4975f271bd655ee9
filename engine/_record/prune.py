"""Deleting old run records (``microalign prune``).

With ``keep`` every run record but the newest ``keep`` goes, with ``before`` those started before
that time, with both only those beyond the newest ``keep`` *and* started before ``before``. The
``recipe`` and ``status`` filters choose the records first, as in ``microalign runs``: ``keep``
counts among those.

Only run records are touched: a folder directly under the logs folder, named like a run folder
(``<YYYYmmdd-HHMMSS>-<recipe>-<id>``), holding ``events.jsonl`` or ``summary.json``. Anything else
there (``bench.json``, a README, a folder of one's own) is neither deleted nor counted. Kept
whatever the rules say, each with the reason:

- a live run: its control socket answers, or is there and does not refuse a connection;
- a symbolic link: neither it nor what it points to is deleted;
- an unfinished record written to in the last :data:`RECENT_S` seconds: a run starting, whose
  control socket is not up yet.

A record is checked again just before it is deleted. A record that cannot be deleted (or not
wholly) is reported, and the others go on.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from microalign.engine._core.errors import MicroalignError
from microalign.engine._record.layout import CONTROL_SOCKET, EVENTS
from microalign.engine._record.listing import (
    _NAME,
    RunEntry,
    _live,
    _when,
    find_runs,
    select_runs,
)
from microalign.engine._record.reader import glance_events
from microalign.engine._record.show import _size

__all__ = ["RECENT_S", "PruneReport", "Record", "format_prune", "parse_before", "prune", "prune_json"]

RECENT_S = 60.0
"""An unfinished record written to this recently is kept: its run may be starting."""

_RULES = ("newest", "recent")
"""The reasons for keeping a record that are the rules themselves (``--keep``, ``--before``)."""


@dataclass(frozen=True)
class Record:
    """One run record prune looked at."""

    entry: RunEntry
    bytes: int = 0
    """Its size (of what is to be deleted); what was freed for a deleted or failed one."""
    why: str | None = None
    """Why it is kept: ``newest``, ``recent`` (the rules), ``no_time`` (``before`` given, its start
    unknown), ``live``, ``link``, ``starting``."""
    reason: str | None = None
    """The same in words."""
    error: str | None = None
    """Why it could not be deleted (wholly)."""


@dataclass(frozen=True)
class PruneReport:
    """What :func:`prune` chose and did."""

    logs_dir: Path
    dry_run: bool
    keep: int | None
    before: datetime | None
    recipe: str | None
    status: str | None
    records: int
    """How many run records the filters chose."""
    delete: list[Record]
    """The records chosen to go, newest first, with their sizes (what a dry run lists)."""
    deleted: list[Record]
    failed: list[Record]
    kept: list[Record]
    """Every other chosen record, with the reason."""

    @property
    def protected(self) -> list[Record]:
        """The kept records that the rules would have deleted."""
        return [r for r in self.kept if r.why not in _RULES]

    @property
    def bytes(self) -> int:
        return sum(r.bytes for r in self.delete)

    @property
    def freed(self) -> int:
        return sum(r.bytes for r in (*self.deleted, *self.failed))


def parse_before(text: str) -> datetime:
    """The time ``--before TEXT`` gives: an ISO 8601 date or date and time, local unless it has a
    UTC offset; MicroalignError naming ``text`` otherwise."""
    try:
        when = datetime.fromisoformat(text.strip())
    except ValueError:
        raise MicroalignError(
            f"--before {text!r}: not an ISO date or date and time; give e.g. 2026-12-01 or "
            "2026-12-01T12:00 (local time, unless it ends in a UTC offset such as +01:00 or Z)"
        ) from None
    return when if when.tzinfo is not None else when.astimezone()


# ------------------------------------------------------------------ what must stay
def _why_live(run_dir: Path) -> str | None:
    """Why the run in ``run_dir`` may be live, from its control socket; None if it is not."""
    from microalign.engine._core.ctl import _at

    path = run_dir / CONTROL_SOCKET
    if not os.path.lexists(path):
        return None
    if (state := _live(run_dir)) != "incomplete":
        return f"{state}: its control socket answers"
    try:  # no answer: a killed run's socket refuses connections; anything else may be a live run
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
            probe.settimeout(1.0)
            _at(path, probe.connect)
    except (FileNotFoundError, ConnectionRefusedError):
        return None
    except OSError as exc:
        return f"its control socket neither answers nor refuses ({exc.strerror or exc}): it may be live"
    return "its control socket takes connections but gives no answer: it may be live"


def _protected(entry: RunEntry, *, fresh: bool = False) -> tuple[str, str] | None:
    """``(why, reason)`` if the record must stay whatever the rules say. ``fresh``: ask the control
    socket again rather than trust the entry's status."""
    run_dir = entry.run_dir
    if run_dir.is_symlink():
        try:
            target = f" (to {os.readlink(run_dir)})"
        except OSError:
            target = ""
        return "link", f"a symbolic link{target}: prune deletes no link, nor what it points to"
    if entry.status in ("running", "paused") and not fresh:
        return "live", f"{entry.status}: its control socket answers"
    if live := _why_live(run_dir):
        return "live", live
    events = run_dir / EVENTS
    try:
        age = time.time() - events.stat().st_mtime
    except OSError:
        return None
    _, last, _ = glance_events(run_dir)
    if age < RECENT_S and (last is None or last.get("event") != "run_finished"):
        return "starting", (
            f"unfinished, and written to {max(age, 0):.0f} s ago: the run may be starting "
            f"(kept for {RECENT_S:.0f} s)"
        )
    return None


def _size_of(path: Path) -> int:
    """The bytes of the files under ``path``, following no link."""
    total, folders = 0, [path]
    while folders:
        try:
            with os.scandir(folders.pop()) as it:
                for item in it:
                    try:
                        if item.is_dir(follow_symlinks=False):
                            folders.append(Path(item.path))
                        else:
                            total += item.stat(follow_symlinks=False).st_size
                    except OSError:
                        continue
        except OSError:
            continue
    return total


def _remove(run_dir: Path) -> str | None:
    """Delete ``run_dir`` (not a link: checked) and all it holds; what went wrong, if anything."""
    errors: list[str] = []

    def note(where: str, exc: BaseException) -> None:
        shown = os.path.relpath(where, run_dir) if where != str(run_dir) else "the folder"
        errors.append(f"{shown}: {getattr(exc, 'strerror', None) or exc}")

    if run_dir.is_symlink():
        return "a symbolic link: not deleted"
    if sys.version_info >= (3, 12):
        shutil.rmtree(run_dir, onexc=lambda _f, where, exc: note(where, exc))
    else:
        shutil.rmtree(run_dir, onerror=lambda _f, where, info: note(where, info[1]))
    if not errors and not os.path.lexists(run_dir):
        return None
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return "cannot delete " + (errors[0] + more if errors else "it wholly")


# ------------------------------------------------------------------ prune
def prune(
    logs_dir: Path,
    *,
    keep: int | None = None,
    before: datetime | None = None,
    recipe: str | None = None,
    status: str | None = None,
    dry_run: bool = False,
) -> PruneReport:
    """Choose the run records under ``logs_dir`` to delete (see the module's docstring) and,
    unless ``dry_run``, delete them."""
    if keep is None and before is None:
        raise MicroalignError("prune needs keep (the newest to keep), before (a time) or both")
    if keep is not None and keep < 0:
        raise MicroalignError(f"keep {keep}: give a count of runs to keep, 0 or more")
    chosen = [
        e
        for e in select_runs(find_runs(logs_dir), recipe=recipe, status=status)
        if _NAME.fullmatch(e.run_dir.name)
    ]
    delete: list[Record] = []
    kept: list[Record] = []
    for i, e in enumerate(chosen):
        if keep is not None and i < keep:
            kept.append(Record(e, why="newest", reason=f"among the newest {keep}"))
        elif before is not None and e.started is None:
            kept.append(Record(e, why="no_time", reason="its start time is unknown"))
        elif before is not None and e.started is not None and e.started >= before:
            kept.append(
                Record(e, why="recent", reason=f"started {_when(e.started)}, not before {_time_of(before)}")
            )
        elif guard := _protected(e):
            kept.append(Record(e, why=guard[0], reason=guard[1]))
        else:
            delete.append(Record(e, _size_of(e.run_dir)))
    deleted: list[Record] = []
    failed: list[Record] = []
    for r in [] if dry_run else delete:
        if guard := _protected(r.entry, fresh=True):  # it may have come alive since
            kept.append(Record(r.entry, why=guard[0], reason=guard[1]))
            continue
        error = _remove(r.entry.run_dir)
        if error is None:
            deleted.append(r)
        else:
            left = _size_of(r.entry.run_dir) if os.path.lexists(r.entry.run_dir) else 0
            failed.append(Record(r.entry, max(r.bytes - left, 0), error=error))
    return PruneReport(
        logs_dir, dry_run, keep, before, recipe, status, len(chosen), delete, deleted, failed, kept
    )


def _time_of(when: datetime) -> str:
    local = when.astimezone()
    return _when(local) if local.utcoffset() == when.utcoffset() else when.isoformat(sep=" ")


# ------------------------------------------------------------------ reporting
def _rules(report: PruneReport) -> str:
    rules = [f"--keep {report.keep}"] if report.keep is not None else []
    rules += [f"--before {_time_of(report.before)}"] if report.before is not None else []
    rules += [f"--recipe {report.recipe!r}"] if report.recipe else []
    rules += [f"--status {report.status}"] if report.status else []
    return ", ".join(rules)


def _rows(records: Sequence[Record], size: bool = True) -> list[str]:
    if not records:
        return []
    w_name = max(len(r.entry.run_dir.name) for r in records)
    w_status = max(len(r.entry.status) for r in records)
    return [
        f"  {r.entry.run_dir.name:<{w_name}}  {r.entry.status:<{w_status}}  {_size(r.bytes):>9}".rstrip()
        if size
        else f"  {r.entry.run_dir.name:<{w_name}}  {r.reason}"
        for r in records
    ]


def format_prune(report: PruneReport) -> str:
    """What prune chose and did, for people."""
    n, where = report.records, f"run record{'s' * (report.records != 1)} under {report.logs_dir}"
    lines: list[str] = []
    if report.dry_run:
        if report.delete:
            lines.append(f"would delete {len(report.delete)} of {n} {where} ({_rules(report)}):")
            lines += [*_rows(report.delete), f"  total {_size(report.bytes)} in {len(report.delete)} records"]
        else:
            lines.append(f"nothing to delete: {n} {where} ({_rules(report)})")
    elif report.deleted or report.failed:
        if report.deleted:
            lines.append(
                f"deleted {len(report.deleted)} of {n} {where} ({_rules(report)}), "
                f"{_size(report.freed)} freed:"
            )
            lines += _rows(report.deleted)
        else:
            lines.append(f"deleted none of {n} {where} ({_rules(report)})")
        if report.failed:
            lines.append(f"could not delete {len(report.failed)}:")
            w = max(len(r.entry.run_dir.name) for r in report.failed)
            lines += [f"  {r.entry.run_dir.name:<{w}}  {r.error}" for r in report.failed]
            partly = sum(r.bytes for r in report.failed)
            if partly and not report.deleted:
                lines.append(f"  {_size(partly)} freed by deleting part of them")
    else:
        lines.append(f"nothing to delete: {n} {where} ({_rules(report)})")
    if report.protected:
        lines.append("kept, though the rules would delete them:")
        lines += _rows(report.protected, size=False)
    by_rule = {why: sum(r.why == why for r in report.kept) for why in _RULES}
    if any(by_rule.values()):
        said = [f"the newest {by_rule['newest']}"] if by_rule["newest"] else []
        if by_rule["recent"] and report.before is not None:
            said.append(f"{by_rule['recent']} started since {_time_of(report.before)}")
        lines.append(f"kept {sum(by_rule.values())} by the rules: " + " and ".join(said))
    return "\n".join(lines)


def _record_json(r: Record) -> dict[str, Any]:
    e = r.entry
    return {
        "run_dir": str(e.run_dir),
        "name": e.run_dir.name,
        "run_id": e.run_id,
        "recipe": e.recipe,
        "status": e.status,
        "started": e.started.isoformat(timespec="seconds") if e.started else None,
    }


def prune_json(report: PruneReport) -> dict[str, Any]:
    """The report as plain JSON data (``--json``). ``delete`` is what was chosen to go (all a dry
    run does), ``deleted`` what went, ``failed`` what could not go wholly, ``kept`` every other
    chosen record with why (``newest``, ``recent``, ``no_time``, ``live``, ``link``, ``starting``)."""
    return {
        "logs": str(report.logs_dir),
        "dry_run": report.dry_run,
        "keep": report.keep,
        "before": report.before.isoformat() if report.before else None,
        "recipe": report.recipe,
        "status": report.status,
        "records": report.records,
        "delete": [{**_record_json(r), "bytes": r.bytes} for r in report.delete],
        "deleted": [{**_record_json(r), "bytes": r.bytes} for r in report.deleted],
        "failed": [{**_record_json(r), "bytes": r.bytes, "error": r.error} for r in report.failed],
        "kept": [{**_record_json(r), "why": r.why, "reason": r.reason} for r in report.kept],
        "bytes": report.bytes,
        "freed_bytes": report.freed,
    }
