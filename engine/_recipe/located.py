"""Validating user data strictly, and turning pydantic's errors into located, readable problems."""

from __future__ import annotations

import difflib
import json
import re
from collections.abc import Callable
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError
from pydantic_core import ErrorDetails

from microalign.engine._core.errors import Diagnostics
from microalign.engine._recipe.model import IDENTIFIER
from microalign.engine._recipe.source import Located, Path_

__all__ = ["data_path", "model_keys", "path_name", "report_errors", "report_validation", "validate_strict"]

M = TypeVar("M", bound=BaseModel)


def validate_strict(model: type[M], data: Any) -> M:
    """Validate YAML-shaped data without coercion: ``true`` is not 1, ``"5"`` is not a number.

    Pydantic's strict JSON mode is exactly that (lists still fill tuples, integers fill floats),
    so the data goes through JSON; what the recipe loader produces always can."""
    return model.model_validate_json(json.dumps(data, allow_nan=True), strict=True)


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


def model_keys(model: type[BaseModel]) -> list[str]:
    """The keys a model accepts, as a recipe writes them (aliases such as ``with``)."""
    return [info.alias or name for name, info in model.model_fields.items()]


def path_name(path: Path_, *, whole: bool = False) -> str:
    """``limits_um[1]`` for ``(..., "limits_um", 1)``: the last key and the indexes after it;
    with ``whole=True`` the whole path, ``hole.vector`` for ``("hole", "vector")``."""
    if not path:
        return "value"
    i = 0 if whole else len(path)
    while not whole and i > 0 and isinstance(path[i - 1], int):
        i -= 1
    start = max(i - 1, 0) if not whole else 0
    out = ""
    for part in path[start:]:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _short(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (bool, type(None))) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_WORDS = (
    (re.compile(r" or instance of \w+"), ""),  # pydantic names our model classes: users never see them
    (re.compile(r"a valid (dictionary|object)|an object"), "a mapping"),
    (re.compile(r"a valid (list|array)"), "a list"),
    (re.compile(r"^Value error, "), ""),  # a validator's own message needs no prefix
)


def _is_name_error(err: Any) -> bool:
    return bool(err["type"] == "string_pattern_mismatch" and err.get("ctx", {}).get("pattern") == IDENTIFIER)


def _message(err: Any) -> str:
    if _is_name_error(err):
        return (
            f"{err.get('input')!r} is not a valid name: use letters, digits and _, not starting with a digit"
        )
    msg = str(err["msg"])
    for pattern, repl in _WORDS:
        msg = pattern.sub(repl, msg)
    return msg[0].lower() + msg[1:]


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
    ``skip`` drops errors at paths already reported otherwise (a broken ``${...}``, a value the
    loader refused); ``fields_at`` lists the keys allowed at a path (for "did you mean")."""
    report_errors(
        exc.errors(include_url=False), data, base, src, diag, fields_at=fields_at, skip=skip, what=what
    )


def report_errors(
    details: list[ErrorDetails],
    data: Any,
    base: Path_,
    src: Located,
    diag: Diagnostics,
    *,
    fields_at: Callable[[Path_], list[str] | None] = lambda _p: None,
    skip: Callable[[Path_], bool] = lambda _p: False,
    what: str = "",
) -> None:
    """:func:`report_validation` for errors already taken out of their exception (some of them,
    or with their ``input`` shown as the recipe writes it)."""
    prefix = f"{what}: " if what else ""
    errors = []
    for err in details:
        path, rest = data_path(data, tuple(err["loc"]))
        full = (*base, *path)
        skipped = skip(path) and err["type"] != "extra_forbidden"  # a key misspelled: its value is no excuse
        if not skipped and not any(src.is_invalid(full[:n]) for n in range(len(full), 0, -1)):
            errors.append((err, path, rest, full))
    extras: dict[Path_, list[str]] = {}
    for err, path, _, _ in errors:
        if err["type"] == "extra_forbidden" and path:
            extras.setdefault(path[:-1], []).append(str(path[-1]))
    for err, path, rest, full in errors:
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
            if difflib.get_close_matches(name, extras.get(path, []), n=1):
                continue  # the misspelled key is reported as unknown, with the hint
            _add(src, diag, full, f"{prefix}missing required key {name!r}", key=True)
        elif "[key]" in rest:
            _add(src, diag, full, f"{prefix}{_message(err)}", key=True)
        else:
            got = f" (got {_short(err.get('input'))})" if "input" in err and not _is_name_error(err) else ""
            # inside a step's or device's parameters the whole path reads best (hole.vector)
            _add(src, diag, full, f"{prefix}{path_name(path, whole=bool(what))}: {_message(err)}{got}")


def _add(src: Located, diag: Diagnostics, path: Path_, message: str, *, key: bool = False) -> None:
    file, span = src.locate(path, key=key)
    diag.add(file, span.line, span.col, message)
