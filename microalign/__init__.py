"""microalign from Python: check a recipe, run it, read how it ended::

    import microalign

    recipe = microalign.load("align_tube_to_hole")            # checks it; RecipeError if broken
    result = microalign.run("align_tube_to_hole", dry_run=True, set={"vars.seed": 3})
    result.status, result.outputs["final_angle_deg"], result.run_dir

:func:`run` is ``microalign run`` and :func:`load` is ``microalign validate``, with the same
defaults: a real clock, the Rerun recording on, run records under ``$MICROALIGN_LOGS`` or
``./logs``, a shipped recipe accepted by name. docs/python.md is the guide.

This package's top level is light: names are loaded on first use (PEP 562), so ``import
microalign`` (and every ``microalign`` command, which imports this package first) imports
neither numpy, pydantic nor the engine.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from microalign._api import LoadedRecipe, RunResult, load, run
    from microalign.engine import MicroalignError, PluginError, RecipeError, hookimpl

_WHERE = {
    "LoadedRecipe": "microalign._api",
    "RunResult": "microalign._api",
    "load": "microalign._api",
    "run": "microalign._api",
    "MicroalignError": "microalign.engine",
    "PluginError": "microalign.engine",
    "RecipeError": "microalign.engine",
    "hookimpl": "microalign.engine",
}

__all__ = [
    "LoadedRecipe",
    "MicroalignError",
    "PluginError",
    "RecipeError",
    "RunResult",
    "hookimpl",
    "load",
    "run",
]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'microalign' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return [*globals(), *__all__]
