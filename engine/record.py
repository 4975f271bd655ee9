"""The run record: one folder per run that survives any ending.

``logs/<YYYYmmdd-HHMMSS>-<recipe>-<id>/`` holds

- ``events.jsonl``: one JSON object per event, flushed as it is written, ending with the
  ``run_finished`` event and the final status (after a failure, an exception or SIGINT too);
- ``recipe.resolved.yaml``: the recipe as run (``--set`` applied);
- ``summary.json``: status, outputs, per-step outputs, errors, and ``truth`` when simulated
  (written atomically: a reader never sees half a file);
- ``run.rrd``: the Rerun recording, written by the recorder plugin.
"""

from __future__ import annotations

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

__all__ = ["RunRecord", "jsonable", "new_run_dir"]


def new_run_dir(logs: Path, recipe_name: str, wall: float | None = None) -> tuple[str, Path]:
    """Create a fresh run folder; returns ``(run_id, path)``."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(wall if wall is not None else time.time()))
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", recipe_name).strip("-")[:40] or "recipe"
    for _ in range(100):
        run_id = secrets.token_hex(3)
        path = logs / f"{stamp}-{slug}-{run_id}"
        try:
            path.mkdir(parents=True, exist_ok=False)
        except FileExistsError:
            continue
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


class RunRecord:
    """Writes a run's folder. Every method is safe to call after a failure."""

    def __init__(self, run_dir: Path) -> None:
        self.dir = run_dir
        # unbuffered: each event is one write() to the OS, so a killed process loses nothing
        self._events: IO[bytes] | None = open(run_dir / "events.jsonl", "ab", buffering=0)  # noqa: SIM115
        self._t0 = time.perf_counter()

    def write_recipe(self, data: Any, source_text: str | None = None) -> None:
        """The recipe as run: the source itself (comments kept) when nothing was overridden."""
        if source_text is not None:
            (self.dir / "recipe.resolved.yaml").write_text(source_text, encoding="utf-8")
            return
        dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)  # libyaml when present: 10x faster
        text = yaml.dump(jsonable(data), Dumper=dumper, sort_keys=False, allow_unicode=True)
        (self.dir / "recipe.resolved.yaml").write_text(text, encoding="utf-8")

    def event(self, event: str, **fields: Any) -> None:
        """Append one event and flush it to the OS (a killed process loses nothing written)."""
        if self._events is None:
            return
        obj = {"t_s": time.perf_counter() - self._t0, "event": event, **fields}
        try:  # fast path: plain data
            line = _ENCODER.encode(obj)
        except ValueError:  # NaN or infinity somewhere: spell them as strings
            line = json.dumps(jsonable(obj), separators=(",", ":"))
        self._events.write((line + "\n").encode("utf-8"))

    def write_summary(self, summary: Mapping[str, Any]) -> None:
        tmp = self.dir / "summary.json.tmp"
        tmp.write_text(json.dumps(jsonable(summary), indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, self.dir / "summary.json")

    def close(self) -> None:
        if self._events is not None:
            self._events.close()
            self._events = None
