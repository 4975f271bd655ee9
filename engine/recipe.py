"""The recipe models (pydantic v2, ``extra="forbid"``): Recipe, DeviceSpec, Step, Repeat.

These models check the recipe's shape. What depends on the registered plugins (a step's
``with:`` against its type's Params, device capabilities, references and their types) is
checked by :mod:`microalign.engine.check`, which also turns every error into a located one.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, WithJsonSchema

IDENTIFIER = r"^[A-Za-z_][A-Za-z0-9_]*$"

__all__ = ["DeviceFake", "DeviceSpec", "Recipe", "Repeat", "RepeatItem", "Step", "StepItem"]

Identifier = Annotated[
    str,
    Field(
        pattern=IDENTIFIER,
        description="A name usable in references: letters, digits and _, not starting with a digit.",
    ),
]


Condition = Annotated[
    Any,
    WithJsonSchema({"anyOf": [{"type": "string"}, {"type": "boolean"}, {"type": "null"}]}),
]
"""A ``${...}`` condition (or true/false). Typed ``Any`` here on purpose: the checker reports a
wrong value once, as "must be a condition", instead of one error per union member."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True, frozen=True)


class DeviceFake(_Strict):
    """The device used instead under ``--dry-run``."""

    use: str = Field(description="Device type of the fake, e.g. sim.camera.")
    with_: dict[str, Any] = Field(
        default_factory=dict, alias="with", description="Parameters of the fake device type."
    )


class DeviceSpec(_Strict):
    """A device of the recipe: its type, its parameters, and its fake for dry runs."""

    use: str | None = Field(
        None,
        description="Device type, e.g. sutter.mp285; leave out for a device used only by dry runs.",
    )
    with_: dict[str, Any] = Field(
        default_factory=dict, alias="with", description="Parameters of the device type."
    )
    fake: DeviceFake | None = Field(
        None, description="Device used by --dry-run instead; a simulated device needs none."
    )


class Step(_Strict):
    """One step: a registered step type run with parameters."""

    id: Identifier = Field(description="Unique name of the step; its outputs are ${ID.OUTPUT}.")
    use: str = Field(description="Step type, e.g. focus or fit.")
    with_: dict[str, Any] = Field(
        default_factory=dict, alias="with", description="Parameters of the step type; may hold ${...}."
    )
    when: Condition = Field(None, description="Run the step only when this ${...} condition is true.")
    timeout_s: float | None = Field(
        None, gt=0, description="Fail the step if it runs longer than this (seconds)."
    )
    description: str = Field("", description="What the step is for, shown in the run's log.")


class Repeat(_Strict):
    """A closed loop: run ``steps`` until ``until`` holds, at most ``max`` times."""

    max: int = Field(ge=1, le=10_000, description="Most iterations before giving up.")
    until: Condition = Field(description="${...} condition checked after each iteration.")
    steps: list[StepItem] = Field(min_length=1, description="The loop's body.")
    fail_if_not_converged: bool = Field(
        False, description="End the run failed if max iterations pass without 'until' holding."
    )


class RepeatItem(_Strict):
    """A ``repeat:`` block in a step list, optionally with an ``id`` (outputs ``iterations``,
    ``converged``) and a ``when`` condition."""

    id: Identifier | None = Field(
        None, description="Name of the loop; ${ID.iterations} and ${ID.converged} after it."
    )
    repeat: Repeat = Field(description="The loop.")
    when: Condition = Field(None, description="Run the loop only when this holds.")
    description: str = Field("", description="What the loop is for.")


def _step_kind(value: Any) -> str:
    if isinstance(value, dict) and "repeat" in value:
        return "repeat-item"
    return "step-item"


StepItem = Annotated[
    Annotated[Step, Tag("step-item")] | Annotated[RepeatItem, Tag("repeat-item")],
    Discriminator(_step_kind),
]


class Recipe(_Strict):
    """A microalign recipe."""

    name: str = Field(min_length=1, description="Name of the recipe (used in run folder names).")
    description: str = Field("", description="What the recipe does.")
    vars: dict[Identifier, Any] = Field(
        default_factory=dict, description="Values a user can override with --set vars.NAME=VALUE."
    )
    devices: dict[Identifier, DeviceSpec] = Field(default_factory=dict, description="The devices, by name.")
    calibration: str | None = Field(None, description="Calibration file, relative to the recipe's folder.")
    steps: list[StepItem] = Field(min_length=1, description="The steps, run in order.")
    outputs: dict[Identifier, Any] = Field(
        default_factory=dict, description="What the recipe reports: name -> ${...} reference."
    )


Repeat.model_rebuild()
