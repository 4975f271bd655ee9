"""Running one step type on its own, outside a recipe: no devices, no run record.

``microalign analyze`` uses it for the error budget. The parameters are validated strictly,
as a recipe's are; what the step logs as text is returned with its outputs.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from microalign.engine._core.clock import RealClock
from microalign.engine._core.context import StepContext, StepLogger
from microalign.engine._core.errors import MicroalignError
from microalign.engine._core.events import StepInfo
from microalign.engine._core.registry import Registry
from microalign.engine._recipe.located import validate_strict
from microalign.engine.values import LoggedValue, Text

__all__ = ["run_alone"]


def run_alone(
    registry: Registry, step_type: str, params: dict[str, Any], calibration: Path | None = None
) -> tuple[dict[str, Any], list[str]]:
    """Run ``step_type`` with ``params`` (YAML-shaped data); its outputs (JSON-compatible)
    and the lines it logged. A step that asks for a device gets an error naming it."""
    kind = registry.steps.get(step_type)
    if kind is None:
        raise MicroalignError(f"no step type {step_type!r} is registered (is its plugin loaded?)")
    try:
        model = validate_strict(kind.params, params)
    except ValidationError as exc:
        problems = "; ".join(
            ": ".join(
                x for x in (".".join(str(p) for p in e["loc"]), e["msg"].removeprefix("Value error, ")) if x
            )
            for e in exc.errors()
        )
        raise MicroalignError(f"{step_type}: {problems}") from None
    lines: list[str] = []

    def logged(value: LoggedValue) -> None:
        if isinstance(value, Text):
            lines.append(f"{value.level}: {value.text}")

    with tempfile.TemporaryDirectory(prefix="microalign-") as tmp:
        ctx = StepContext(
            StepInfo(step_type, step_type, 0),
            {},
            RealClock(),
            StepLogger(logged),
            Path.cwd(),
            calibration,
            run_dir=Path(tmp),
        )
        outputs = kind.run(ctx, model)
    return outputs.model_dump(mode="json"), lines
