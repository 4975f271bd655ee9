"""From a recipe file (and ``--set`` overrides) to a checked, compiled recipe."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from microalign.engine._core.errors import RecipeError
from microalign.engine._core.registry import Registry
from microalign.engine._recipe.check import Compiled, check
from microalign.engine._recipe.source import Located, Path_, load_file, load_text

__all__ = ["apply_override", "load_recipe"]


def load_recipe(path: str | Path, registry: Registry, sets: Iterable[str] = ()) -> Compiled:
    """Load, override, check and compile a recipe; raise :class:`RecipeError` listing every
    problem found."""
    src = load_file(path, lenient=True)
    for text in sets:
        apply_override(src, text)
    return check(src, registry, Path(path).resolve().parent)


def _find_step(items: list[Any], ident: str, path: Path_) -> Path_ | None:
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            continue
        if item.get("id") == ident:
            return (*path, i)
        body = item.get("repeat", {}).get("steps") if isinstance(item.get("repeat"), dict) else None
        if isinstance(body, list):
            found = _find_step(body, ident, (*path, i, "repeat", "steps"))
            if found is not None:
                return found
    return None


def apply_override(src: Located, text: str) -> None:
    """Apply one ``PATH=VALUE`` to the loaded data: ``vars.seed=3``,
    ``devices.bench.with.noise=false``, ``steps.focus_l.with.range_um=40`` (a step by id or
    index). ``VALUE`` is parsed as YAML (``3`` is a number, ``[0, 0, 1]`` a list)."""
    where = f"--set {text}"
    if "=" not in text:
        raise RecipeError(where, 1, 1, "expected PATH=VALUE, e.g. vars.seed=3")
    dotted, raw = text.split("=", 1)
    parts = [p for p in dotted.strip().split(".")]
    if not dotted.strip() or any(not p for p in parts):
        raise RecipeError(where, 1, 1, f"{dotted!r} is not a dotted path such as vars.seed")
    try:
        value = load_text(raw, where).data
    except RecipeError as exc:
        raise RecipeError(where, 1, len(dotted) + 2, exc.problems[0].message) from None
    if not isinstance(src.data, dict):
        raise RecipeError(where, 1, 1, "the recipe is not a mapping; nothing to override")
    cur: Any = src.data
    path: Path_ = ()
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        if isinstance(cur, list):
            if part.lstrip("-").isdigit():
                index = int(part)
                if not -len(cur) <= index < len(cur):
                    raise RecipeError(where, 1, 1, f"{'.'.join(parts[:depth])} has no item {index}")
                key: str | int = index % len(cur)
                path = (*path, key)
            else:
                found = _find_step(cur, part, path) if path == ("steps",) else None
                if found is None:
                    raise RecipeError(where, 1, 1, f"no step with id {part!r} in {'.'.join(parts[:depth])}")
                path = found
                cur = src.data
                for p in found[:-1]:
                    cur = cur[p]
                key = found[-1]
        elif isinstance(cur, dict):
            key = part
            path = (*path, key)
            if not last and not isinstance(cur.get(key), (dict, list)):
                cur[key] = {}
        else:
            raise RecipeError(
                where, 1, 1, f"{'.'.join(parts[:depth])} is a {type(cur).__name__}, not a mapping"
            )
        if last:
            cur[key] = value
            src.overrides[path] = text
        else:
            cur = cur[key]
