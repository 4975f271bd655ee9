"""Turning pydantic validation errors into located problems with readable messages."""

from __future__ import annotations

import difflib
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from microalign.engine.diagnostics import Diagnostics
from microalign.engine.source import Located, Path_

__all__ = ["data_path", "report_validation"]


def data_path(data: Any, loc: tuple[Any, ...]) -> tuple[Path_, list[Any]]:
    """Follow a pydantic error location through ``data``.

    Returns the part of the path that exists in the data and the rest (a missing key, or a
    tagged-union or validator name that pydantic inserts, which are skipped)."""
    path: list[str | int] = []
    rest: list[Any] = []
    cur = data
    for part in loc:
        if isinstance(cur, dict) and isinstance(part, str) and part in cur:
            path.append(part)
            cur = cur[part]
        elif isinstance(cur, list) and isinstance(part, int) and 0 <= part < len(cur):
            path.append(part)
            cur = cur[part]
        else:
            rest.append(part)
    return tuple(path), rest


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def report_validation(
    exc: ValidationError,
    data: Any,
    base: Path_,
    src: Located,
    diag: Diagnostics,
    *,
    fields_at: Callable[[Path_], list[str] | None] = lambda _p: None,
    skip: Callable[[Path_], bool] = lambda _p: False,
    what: str = "",
) -> None:
    """Add one located problem per pydantic error. ``base`` is where ``data`` sits in the file;
    ``skip`` drops errors at paths holding ``${...}`` (their types are checked statically);
    ``fields_at`` lists the keys allowed at a path (for "did you mean")."""
    prefix = f"{what}: " if what else ""
    for err in exc.errors(include_url=False):
        path, rest = data_path(data, tuple(err["loc"]))
        if skip(path):
            continue
        full = (*base, *path)
        kind = err["type"]
        if kind == "extra_forbidden" and path:
            key = path[-1]
            allowed = fields_at(path[:-1]) or []
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            listed = f"; allowed: {', '.join(allowed)}" if allowed else ""
            _add(src, diag, full, f"{prefix}unknown key {key!r}{hint}{listed}", key=True)
        elif kind == "missing":
            name = next((r for r in reversed(rest) if isinstance(r, str)), "?")
            _add(src, diag, full, f"{prefix}missing required key {name!r}", key=True)
        else:
            name = str(path[-1]) if path else "value"
            msg = err["msg"]
            got = f" (got {_short(err.get('input'))})" if "input" in err else ""
            _add(src, diag, full, f"{prefix}{name}: {msg[0].lower()}{msg[1:]}{got}")


def _add(src: Located, diag: Diagnostics, path: Path_, message: str, *, key: bool = False) -> None:
    file, span = src.locate(path, key=key)
    diag.add(file, span.line, span.col, message)
