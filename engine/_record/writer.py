"""The run record: one folder per run that survives any ending.

``logs/<YYYYmmdd-HHMMSS>-<recipe>-<id>/`` holds

- ``events.jsonl``: one JSON object per event, flushed as it is written, ending with the
  ``run_finished`` event and the final status (after a failure, an exception or SIGINT too);
- ``recipe.resolved.yaml``: the recipe as run (``--set`` applied);
- ``summary.json``: status, outputs, per-step outputs, errors, and ``truth`` when simulated
  (written atomically: a reader never sees half a file);
- ``run.rrd``: the Rerun recording, written by the recorder plugin.

A full disk must not cost the end of a record: each record keeps ``.space-reserve``
(:data:`RESERVE_BYTES` of zeros) from its start and gives it up when a write fails, so that the
summary and the last events still fit; events that cannot be written wait in memory and are
written as soon as they can. A record that could not be written whole says so
(:attr:`RunRecord.unwritten`, and ``summary_written: false`` on ``run_finished``).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
import secrets
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import yaml

from microalign.engine._core.errors import MicroalignError, RecordUnwritable, write_failure
from microalign.engine._record.layout import EVENTS, RESOLVED_RECIPE, SUMMARY, SUMMARY_TMP

__all__ = [
    "RESERVE_BYTES",
    "RESERVE_NAME",
    "RecordBusy",
    "RunRecord",
    "jsonable",
    "new_run_dir",
    "record_busy",
]

RESERVE_NAME = ".space-reserve"
RESERVE_BYTES = 1 << 20
"""Room kept for the end of a record on a full disk: a dry-run alignment's summary is about
0.2 MB, and the events after a failure a few kB."""
PENDING_MAX_BYTES = 64 << 20
"""Events held in memory while the disk is full, at most (the rest are counted, not kept)."""


def new_run_dir(
    logs: Path, recipe_name: str, wall: float | None = None, shared: bool = False
) -> tuple[str, Path]:
    """Create a fresh run folder, mode 0700 (0755 when ``shared``) whatever the umask; returns
    ``(run_id, path)``. Owner-only, no other user can read the record or put a socket of their
    own where ``microalign ctl`` looks for the run's."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(wall if wall is not None else time.time()))
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", recipe_name).strip("-")[:40] or "recipe"
    for _ in range(100):
        run_id = secrets.token_hex(3)
        path = logs / f"{stamp}-{slug}-{run_id}"
        logs.mkdir(parents=True, exist_ok=True)
        try:
            path.mkdir(mode=0o700, exist_ok=False)
        except FileExistsError:
            continue
        os.chmod(path, 0o755 if shared else 0o700)
        return run_id, path
    raise OSError(f"cannot create a unique run folder under {logs}")


def jsonable(value: Any) -> Any:
    """Plain JSON data from outputs and logged values (numpy arrays and scalars, tuples, paths);
    non-finite floats become strings so the file stays strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars, without importing numpy
    if callable(tolist):
        return jsonable(tolist())
    dump = getattr(value, "model_dump", None)
    if callable(dump):
        return jsonable(dump(mode="json"))
    return repr(value)


def jsonable_object(value: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`jsonable` of a mapping, typed as the JSON object it is."""
    return {str(k): jsonable(v) for k, v in value.items()}


def _default(value: Any) -> Any:
    converted = jsonable(value)
    if converted is value or (isinstance(converted, str) and not isinstance(value, (str, Path))):
        return repr(value)
    return converted


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_default)


class RecordBusy(MicroalignError):
    """Another process writes this run record: the run is live, or being resumed."""


def record_busy(run_dir: Path) -> bool:
    """Whether a live process holds the record of ``run_dir`` (its events file's lock)."""
    try:
        with open(run_dir / EVENTS, "rb") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return True
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    except OSError:
        return False
    return False


class RunRecord:
    """Writes a run's folder. Every method is safe to call after a failure, and none raises
    because the disk is full except :meth:`write_recipe` and :meth:`write_summary`
    (:class:`RecordUnwritable`)."""

    def __init__(self, run_dir: Path) -> None:
        self.dir = run_dir
        # unbuffered: each event is one write() to the OS, so a killed process loses nothing
        self._events: IO[bytes] | None = open(run_dir / EVENTS, "ab", buffering=0)  # noqa: SIM115
        try:  # one writer at a time: the run, or one resume of it (the lock goes with the process)
            fcntl.flock(self._events.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._events.close()
            self._events = None
            raise RecordBusy(
                f"{run_dir}: the run record is in use by another process (the run itself, or a resume "
                "of it, is still going: see `microalign ctl status`)"
            ) from None
        self._t0 = time.perf_counter()
        self.unwritten: OSError | None = None  # the first write that failed
        self._pending: list[bytes] = []  # events not yet written, in order
        self._pending_bytes = 0
        self.dropped = 0  # events beyond PENDING_MAX_BYTES, lost
        self._reserve: Path | None = run_dir / RESERVE_NAME
        try:
            with open(self._reserve, "wb") as f:
                f.write(bytes(RESERVE_BYTES))
        except OSError:  # already too full to keep one: the record goes on without
            self._reserve.unlink(missing_ok=True)
            self._reserve = None

    def write_recipe(self, data: Any, source_text: str | None = None) -> None:
        """The recipe as run: the source itself (comments kept) when nothing was overridden."""
        if source_text is None:
            dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)  # libyaml when present: 10x faster
            source_text = yaml.dump(jsonable(data), Dumper=dumper, sort_keys=False, allow_unicode=True)
        try:
            (self.dir / RESOLVED_RECIPE).write_text(source_text, encoding="utf-8")
        except OSError as exc:
            self._failed(exc)
            raise RecordUnwritable(f"the run record: {write_failure(exc)}") from None

    def event(self, event: str, **fields: Any) -> None:
        """Append one event and flush it to the OS (a killed process loses nothing written)."""
        if self._events is None:
            return
        obj = {"t_s": time.perf_counter() - self._t0, "event": event, **fields}
        try:  # fast path: plain data
            line = _ENCODER.encode(obj)
        except ValueError:  # NaN or infinity somewhere: spell them as strings
            line = json.dumps(jsonable(obj), separators=(",", ":"))
        data = (line + "\n").encode("utf-8")
        if self._pending:
            self._hold(data)
            self._flush_pending()
            return
        self._write(data)

    def _write(self, data: bytes) -> bool:
        """Write ``data`` whole (a short write is finished later); whether all of it went."""
        if self._events is None:
            return False
        try:
            done = self._events.write(data) or 0
        except OSError as exc:
            self._failed(OSError(exc.errno, exc.strerror, str(self.dir / EVENTS)))
            done = 0
        if done < len(data):
            self._pending.insert(0, data[done:])
            self._pending_bytes += len(data) - done
            return False
        return True

    def _hold(self, data: bytes) -> None:
        if self._pending_bytes + len(data) > PENDING_MAX_BYTES:
            self.dropped += 1
            return
        self._pending.append(data)
        self._pending_bytes += len(data)

    def _flush_pending(self) -> None:
        while self._pending and self._events is not None:
            data = self._pending.pop(0)
            self._pending_bytes -= len(data)
            if not self._write(data):
                return

    def _failed(self, exc: OSError) -> None:
        if self.unwritten is None:
            self.unwritten = exc

    def release_reserve(self) -> bool:
        """Give the reserve's room to the record's end; whether there was one to give."""
        if self._reserve is None:
            return False
        try:
            self._reserve.unlink(missing_ok=True)
        except OSError:
            pass
        self._reserve = None
        self._flush_pending()
        return True

    def write_summary(self, summary: Mapping[str, Any]) -> None:
        """``summary.json``, atomically; on a full disk with the reserve's room, else
        :class:`RecordUnwritable` (nothing half-written is left)."""
        text = json.dumps(jsonable(summary), indent=2) + "\n"
        tmp = self.dir / SUMMARY_TMP
        while True:
            try:
                tmp.write_text(text, encoding="utf-8")
                os.replace(tmp, self.dir / SUMMARY)
                return
            except OSError as exc:
                try:
                    tmp.unlink(missing_ok=True)
                except OSError:
                    pass
                if self.release_reserve():
                    continue
                exc = OSError(exc.errno, exc.strerror, exc.filename or str(tmp))
                self._failed(exc)
                raise RecordUnwritable(f"the run record's summary: {write_failure(exc)}") from None

    def lost(self) -> str | None:
        """What of the record is not on disk (after :meth:`close`), or None when it is whole."""
        waiting = len(self._pending) + self.dropped
        if waiting and self.unwritten is not None:
            return f"{waiting} event(s) not written to {EVENTS}: {write_failure(self.unwritten)}"
        return None

    def close(self) -> None:
        if self._pending:
            self.release_reserve()
        if self._reserve is not None:
            try:
                self._reserve.unlink(missing_ok=True)
            except OSError:
                pass
            self._reserve = None
        if self._events is not None:
            try:
                self._events.close()
            except OSError as exc:
                self._failed(exc)
            self._events = None
