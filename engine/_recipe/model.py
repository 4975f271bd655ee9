"""The recipe models (pydantic v2, ``extra="forbid"``): Recipe, DeviceSpec, Step, Repeat.

These models check the recipe's shape. What depends on the registered plugins (a step's
``with:`` against its type's Params, device capabilities, references and their types) is
checked by :mod:`microalign.engine._recipe.check`, which also turns every error into a located one.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, WithJsonSchema, model_validator

IDENTIFIER = r"^[A-Za-z_][A-Za-z0-9_]*$"

__all__ = [
    "DeviceFake",
    "DeviceSpec",
    "ErrorKind",
    "Recipe",
    "Repeat",
    "RepeatItem",
    "Retry",
    "Step",
    "StepItem",
    "Watch",
]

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


ErrorKind = Literal["device_error", "measurement_error"]
"""What a retry answers: a device that failed (a timeout on the wire, a refused command) or data
that gave no trustworthy result (a fit without enough points, a flat focus curve)."""

_ALL_ERRORS: tuple[ErrorKind, ...] = ("device_error", "measurement_error")


class Retry(_Strict):
    """Run a failing step again, after a delay, for the kinds of error given."""

    max: int = Field(ge=1, le=100, description="Retries after the first attempt (1: two attempts at most).")
    delay_s: float = Field(1.0, ge=0, le=3600, description="Wait before each retry (seconds).")
    on: list[ErrorKind] = Field(
        default_factory=lambda: list(_ALL_ERRORS),
        min_length=1,
        description="Which errors are retried: device_error, measurement_error (default both).",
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
        None,
        gt=0,
        le=604_800,
        description="Fail the step if it runs longer than this (seconds, at most a week).",
    )
    description: str = Field("", description="What the step is for, shown in the run's log.")
    retry: Retry | None = Field(None, description="Run the step again when it fails with these errors.")
    on_error: Literal["fail", "skip"] = Field(
        "fail",
        description="fail: the run fails with the step; skip: the run goes on without the step's "
        "outputs (allowed only when nothing after the step uses them).",
    )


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


class Watch(_Strict):
    """A condition on a device's state that suspends the run while it holds: motion stops, the
    run waits for it to clear (or fails after ``timeout_s``) and runs the interrupted step again.
    Give exactly one of ``flags``, ``frames`` and ``inside``."""

    id: Identifier | None = Field(None, description="Name of the condition in the run's record.")
    device: Identifier = Field(description="The device watched.")
    flags: list[Annotated[str, Field(pattern=r"^[A-Z]{2}$")]] | None = Field(
        None,
        description="Trips while the device reports one of these warning flags (e.g. FS); [] for any flag.",
    )
    frames: bool | None = Field(
        None, description="true: trips when the camera fails to deliver a frame; clears when one comes."
    )
    inside: list[Annotated[list[float], Field(min_length=2, max_length=2)]] | None = Field(
        None,
        description="Trips while the device's position is outside this box: one [low, high] per axis "
        "(um for stages and manipulators, deg for a platform).",
    )
    timeout_s: float = Field(60.0, gt=0, le=86_400, description="Fail the run if it has not cleared by then.")
    poll_s: float = Field(0.2, gt=0, le=60, description="How often a tripped condition is looked at again.")
    max_trips: int = Field(
        10, ge=1, le=10_000, description="Fail the run when it trips more often than this."
    )

    @model_validator(mode="after")
    def _one_condition(self) -> Watch:
        given = [k for k in ("flags", "frames", "inside") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"give exactly one of flags, frames or inside (got {', '.join(given) or 'none'})"
            )
        if self.frames is False:
            raise ValueError("frames: false watches nothing; leave the condition out instead")
        for lo, hi in self.inside or ():
            if not lo <= hi:
                raise ValueError(f"inside: [{lo:g}, {hi:g}] is not a [low, high] range")
        return self


class Recipe(_Strict):
    """A microalign recipe."""

    name: str = Field(min_length=1, description="Name of the recipe (used in run folder names).")
    description: str = Field("", description="What the recipe does.")
    vars: dict[Identifier, Any] = Field(
        default_factory=dict, description="Values a user can override with --set vars.NAME=VALUE."
    )
    devices: dict[Identifier, DeviceSpec] = Field(default_factory=dict, description="The devices, by name.")
    calibration: str | None = Field(
        None,
        description="A shipped calibration by name (e.g. paper), or a calibration file's path "
        "relative to the recipe's folder (e.g. ./bench.yaml).",
    )
    steps: list[StepItem] = Field(min_length=1, description="The steps, run in order.")
    outputs: dict[Identifier, Any] = Field(
        default_factory=dict, description="What the recipe reports: name -> ${...} reference."
    )
    watch: list[Watch] = Field(
        default_factory=list, description="Conditions on device state that suspend the run while they hold."
    )


Repeat.model_rebuild()
