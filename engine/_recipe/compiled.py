"""A checked recipe, compiled for the runner: steps with their types resolved, ``${...}``
parsed, static params validated once, devices per mode."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from microalign.engine._core.registry import DeviceType, StepType
from microalign.engine._recipe import expr
from microalign.engine._recipe.model import Recipe, Retry, Watch
from microalign.engine._recipe.source import Located, Path_

__all__ = ["Compiled", "CompiledDevice", "CompiledRepeat", "CompiledStep", "CompiledWatch", "Mode"]

Mode = str
"""``"real"`` (the devices' ``use``) or ``"fake"`` (what ``--dry-run`` opens)."""


@dataclass(frozen=True)
class CompiledStep:
    id: str
    kind: StepType
    with_: Any
    """The ``with:`` tree, strings with ``${...}`` replaced by :class:`expr.Template`."""
    static_params: BaseModel | None
    """The validated params when ``with:`` holds no reference (validated once)."""
    when: expr.Template | bool | None
    timeout_s: float | None
    path: Path_
    retry: Retry | None = None
    on_error: str = "fail"


@dataclass(frozen=True)
class CompiledWatch:
    """A checked ``watch:`` entry: its name (the id, or ``DEVICE.KIND``) and where it is."""

    name: str
    spec: Watch
    path: Path_


@dataclass(frozen=True)
class CompiledRepeat:
    id: str | None
    max: int
    until: expr.Template | bool
    body: tuple[CompiledStep | CompiledRepeat, ...]
    when: expr.Template | bool | None
    fail_if_not_converged: bool
    path: Path_


@dataclass(frozen=True)
class CompiledDevice:
    name: str
    kind: DeviceType
    params: BaseModel


@dataclass
class Compiled:
    recipe: Recipe
    source: Located
    steps: tuple[CompiledStep | CompiledRepeat, ...]
    devices: dict[Mode, dict[str, CompiledDevice]]
    """Devices per mode: ``"real"`` (``use``) and ``"fake"`` (what ``--dry-run`` opens)."""
    outputs: dict[str, Any]
    calibration: Path | None
    ids: dict[str, str] = field(default_factory=dict)
    """Step id -> step type (``"repeat"`` for loops)."""
    watch: tuple[CompiledWatch, ...] = ()
