"""What is left of a recipe whose shape is wrong: enough to keep checking the rest.

A wrong part is reported once (by pydantic, with its location); here the parts whose shape is
right are kept, loops are rebuilt around their salvaged bodies, and a placeholder stands for
each step of the wrong shape, so that references to it do not pile up follow-on errors.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, TypeAdapter, ValidationError

from microalign.engine._recipe.located import model_keys, validate_strict
from microalign.engine._recipe.model import DeviceFake, DeviceSpec, Recipe, Repeat, RepeatItem, Step, StepItem
from microalign.engine._recipe.source import Path_

__all__ = ["Item", "Placeholder", "fields_of", "model_at", "salvage"]

_ITEM: TypeAdapter[Any] = TypeAdapter(StepItem)


@dataclass(frozen=True)
class Placeholder:
    """A step-list item whose shape is wrong (already reported): its id, if any, is known to
    exist, so references to it do not pile up more errors."""

    id: str | None


Item = Step | RepeatItem | Placeholder


def salvage(data: dict[str, Any]) -> tuple[Recipe, set[str]]:
    """The parts of a recipe whose shape is right (the rest was reported): enough to go on
    checking references, types and devices. Also returns the names of devices whose spec has
    the wrong shape, so that references to them are not reported again."""
    broken_devices: set[str] = set()
    raw_vars = data.get("vars")
    raw_devices = data.get("devices")
    devices: dict[str, DeviceSpec] = {}
    for name, raw in raw_devices.items() if isinstance(raw_devices, dict) else []:
        try:
            devices[name] = validate_strict(DeviceSpec, raw)
        except ValidationError:
            broken_devices.add(name)
    raw_outputs = data.get("outputs")
    calibration = data.get("calibration")
    recipe = Recipe.model_construct(
        name=str(data.get("name") or "?"),
        description="",
        vars=raw_vars if isinstance(raw_vars, dict) else {},
        devices=devices,
        calibration=calibration if isinstance(calibration, str) else None,
        # placeholders stand in for items of the wrong shape: model_construct on purpose
        steps=salvage_items(data.get("steps")),  # type: ignore[arg-type]
        outputs=raw_outputs if isinstance(raw_outputs, dict) else {},
    )
    return recipe, broken_devices


def salvage_items(raw: Any) -> list[Item]:
    """Step-list items: validated where their shape is right, loops rebuilt around their
    salvaged bodies, placeholders elsewhere."""
    items: list[Item] = []
    for entry in raw if isinstance(raw, list) else []:
        try:
            items.append(_ITEM.validate_json(json.dumps(entry, allow_nan=True), strict=True))
            continue
        except ValidationError:
            pass
        ident = entry.get("id") if isinstance(entry, dict) else None
        ident = ident if isinstance(ident, str) else None
        loop = entry.get("repeat") if isinstance(entry, dict) else None
        if isinstance(loop, dict) and isinstance(loop.get("steps"), list):
            body = Repeat.model_construct(
                max=loop["max"] if isinstance(loop.get("max"), int) and loop["max"] >= 1 else 1,
                until=loop.get("until", True),
                steps=salvage_items(loop["steps"]),  # type: ignore[arg-type]
                fail_if_not_converged=False,
            )
            items.append(
                RepeatItem.model_construct(id=ident, repeat=body, when=entry.get("when"), description="")
            )
        else:
            items.append(Placeholder(ident))
    return items


def _child(value: Any, key: str | int) -> Any:
    if isinstance(value, dict):
        return value.get(key)
    if isinstance(value, list) and isinstance(key, int) and -len(value) <= key < len(value):
        return value[key]
    return None


def model_at(data: Any, path: Path_) -> type[BaseModel] | None:
    """The recipe model that validates the mapping at ``path`` (for "did you mean" hints)."""
    model: type[BaseModel] | None = Recipe
    cur = data
    parts = list(path)
    while parts and model is not None:
        part = parts.pop(0)
        cur = _child(cur, part)
        if model is Recipe and part == "devices" and parts:
            cur = _child(cur, parts.pop(0))
            model = DeviceSpec
        elif model is DeviceSpec and part == "fake":
            model = DeviceFake
        elif model in (Recipe, Repeat) and part == "steps" and parts:
            cur = _child(cur, parts.pop(0))
            model = RepeatItem if isinstance(cur, dict) and "repeat" in cur else Step
        elif model is RepeatItem and part == "repeat":
            model = Repeat
        else:
            model = None
    return model


def fields_of(model: type[BaseModel] | None) -> list[str] | None:
    return model_keys(model) if model is not None else None
