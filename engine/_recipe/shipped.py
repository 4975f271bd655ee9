"""The recipes and calibration files that ship with microalign, found by name.

They are package data of ``microalign.recipes`` (the repository's ``recipes/`` folder), so an
installed microalign has them wherever it is run from: ``microalign run align_tube_to_hole``
runs the shipped recipe, and a recipe's ``calibration: paper`` names the shipped
``calibration/paper.yaml``.

The rule that tells a name from a path is the same everywhere: a *name* is letters, digits,
``_``, ``-`` and ``.``, with no path separator and no ``.yaml``/``.yml`` suffix. A recipe
argument that is an existing file is always that file; a recipe name is looked up only when no
such file exists. A recipe's ``calibration:`` value that is a name is always a shipped
calibration (write ``./paper.yaml`` for a file beside the recipe).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from microalign.engine._core.errors import RecipeError

__all__ = [
    "PACKAGE",
    "NotShipped",
    "ShippedRecipe",
    "calibration_names",
    "is_name",
    "recipe_names",
    "resolve_recipe",
    "shipped_calibration",
    "shipped_dir",
    "shipped_recipe",
    "shipped_recipes",
]

PACKAGE = "microalign.recipes"
"""The resource package holding the shipped recipes (``*.yaml``) and ``calibration/*.yaml``."""
CALIBRATION_DIR = "calibration"
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}")
_SUFFIXES = (".yaml", ".yml")


class NotShipped(LookupError):
    """A name that is neither a file nor a shipped recipe or calibration; the message lists
    what is shipped."""


@dataclass(frozen=True)
class ShippedRecipe:
    """One shipped recipe: its ``name`` (the file's stem), where it is, and its description."""

    name: str
    path: Path
    description: str


def is_name(text: str) -> bool:
    """True for a bare name (``paper``, ``align_tube_to_hole``), false for anything path-like."""
    return bool(_NAME.fullmatch(text)) and not text.lower().endswith(_SUFFIXES)


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def shipped_dir() -> Path:
    """The folder of the shipped recipes (inside the installed package, or the checkout's
    ``recipes/`` in an editable install)."""
    return Path(str(resources.files(PACKAGE))).resolve()  # in a checkout, microalign/recipes is a link


def recipe_names() -> list[str]:
    """The shipped recipes' names, sorted."""
    return sorted(p.stem for p in shipped_dir().glob("*.yaml"))


def calibration_names() -> list[str]:
    """The shipped calibration files' names, sorted."""
    return sorted(p.stem for p in (shipped_dir() / CALIBRATION_DIR).glob("*.yaml"))


def shipped_recipe(name: str) -> Path:
    """The shipped recipe ``name`` (``.yaml`` optional); :class:`NotShipped` if there is none."""
    stem = name[:-5] if name.endswith(".yaml") else name
    path = shipped_dir() / f"{stem}.yaml"
    if not (_NAME.fullmatch(stem) and _is_file(path)):
        raise NotShipped(f"no shipped recipe {name!r} (shipped: {', '.join(recipe_names()) or 'none'})")
    return path


def shipped_calibration(name: str) -> Path:
    """The shipped calibration file ``name``; :class:`NotShipped` if there is none."""
    path = shipped_dir() / CALIBRATION_DIR / f"{name}.yaml"
    if not (is_name(name) and _is_file(path)):
        raise NotShipped(
            f"no shipped calibration {name!r} (shipped: {', '.join(calibration_names()) or 'none'}; "
            "a file beside the recipe is written as a path, e.g. ./my_calibration.yaml)"
        )
    return path


def resolve_recipe(arg: str | Path) -> Path:
    """A recipe argument as a file: the file itself when it exists, else the shipped recipe of
    that name. A name that is neither is a :class:`RecipeError` listing the shipped recipes; a
    path that does not exist is returned as it is (the loader says "no such file")."""
    path = Path(arg)
    try:
        if path.exists() or not is_name(str(arg).removesuffix(".yaml")):
            return path
    except (OSError, ValueError):  # a NUL in the name, a name too long: the loader reports it
        return path
    try:
        return shipped_recipe(str(arg))
    except NotShipped:
        raise RecipeError(
            str(arg),
            1,
            1,
            "no such file, and no shipped recipe of that name "
            f"(shipped: {', '.join(recipe_names())}; `microalign recipes` lists them)",
        ) from None


def shipped_recipes() -> list[ShippedRecipe]:
    """Every shipped recipe with its ``description:``."""
    from microalign.engine._recipe.source import load_file

    out = []
    for name in recipe_names():
        path = shipped_dir() / f"{name}.yaml"
        data = load_file(path).data
        description = data.get("description") if isinstance(data, dict) else None
        out.append(ShippedRecipe(name, path, str(description or "")))
    return out


def find_calibration(text: str) -> Path:
    """A calibration file given on a command line: a shipped calibration's name (``paper``) or a
    path. ``MicroalignError`` if it is neither, saying what is shipped."""
    from microalign.engine._core.errors import MicroalignError

    if is_name(text):
        try:
            return shipped_calibration(text)
        except NotShipped as exc:
            raise MicroalignError(str(exc)) from None
    try:
        path = Path(text).resolve()
        found, there = path.is_file(), path.exists()
    except (OSError, ValueError, RuntimeError) as exc:  # a NUL, a name too long, a symlink loop
        raise MicroalignError(f"calibration file {text} cannot be looked for: {exc}") from None
    if there and not found:
        raise MicroalignError(
            f"calibration file {text} is not a regular file (a directory, a FIFO or a device)"
        )
    if not found:
        raise MicroalignError(f"calibration file {text} not found")
    return path
