"""``example.ring_light``: a simulated LED ring light, and the ``Light`` Protocol it satisfies.

The engine's Protocols (``microalign.engine.protocols``) have no light, so this plugin defines
its own. Any class with these methods and ``open/stop/close`` is a ``Light``, whoever wrote it
and without inheriting from anything; a step asks for one with ``DeviceRef(Light)`` and
``ctx.device(name, Light)``, exactly as it asks for a camera.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

from microalign.engine import DeviceContext, DeviceFault, LimitError, device
from microalign.engine.protocols import Device
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["Light", "LightParams", "RingLight"]


@runtime_checkable
class Light(Device, Protocol):
    """A light source whose intensity is set and read back."""

    def set_intensity_pct(self, intensity_pct: float) -> None:
        """Set the intensity, percent of full power; return when the light has settled."""
        ...

    def intensity_pct(self) -> float:
        """The intensity, percent of full power, read back from the device."""
        ...


class LightParams(BaseModel):
    """Parameters of example.ring_light."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    intensity_pct: float = Field(
        50.0, ge=0, le=100, description="Intensity set when the light opens, percent of full power."
    )
    max_intensity_pct: float = Field(
        100.0,
        gt=0,
        le=100,
        description="Refuse to set more than this (LimitError), percent: protects a heat-sensitive sample.",
    )
    levels: int = Field(
        256, ge=2, le=65536, description="Steps of the driver's DAC; the read-back is the step set."
    )
    settle_s: float = Field(
        0.0, ge=0, le=10, description="Time the LEDs take to settle after a change, on the run's clock, s."
    )


@device("example.ring_light", params=LightParams, simulated=True)
class RingLight:
    """A simulated LED ring light: intensity set in percent, read back as its DAC step."""

    def __init__(self, params: LightParams, ctx: DeviceContext) -> None:
        self._params = params
        self._name = ctx.name  # the device's name in the recipe, for error messages
        self._clock = ctx.clock  # the run's clock: fake in tests, so settling costs nothing
        self._level = 0
        self._open = False

    def open(self) -> None:
        """Switch on at the configured intensity."""
        self._open = True
        self.set_intensity_pct(self._params.intensity_pct)

    def stop(self) -> None:
        """Switch off at once (the safe state). Called however a run ends: must never raise."""
        self._level = 0

    def close(self) -> None:
        """Release the driver; later commands fail with DeviceFault."""
        self._open = False

    def set_intensity_pct(self, intensity_pct: float) -> None:
        """Set the intensity, percent; LimitError above ``max_intensity_pct`` (nothing changes)."""
        command = f"set_intensity_pct({intensity_pct!r})"
        if not self._open:
            raise DeviceFault(self._name, command, None, "the light is not open")
        if not 0 <= intensity_pct <= self._params.max_intensity_pct:
            raise LimitError(
                self._name, command, None, f"outside 0..{self._params.max_intensity_pct} percent"
            )
        self._level = round(intensity_pct / 100 * (self._params.levels - 1))
        self._clock.sleep(self._params.settle_s)

    def intensity_pct(self) -> float:
        """The intensity read back, percent: the DAC step that was set."""
        if not self._open:
            raise DeviceFault(self._name, "intensity_pct()", None, "the light is not open")
        return 100 * self._level / (self._params.levels - 1)


if TYPE_CHECKING:  # mypy proves that RingLight satisfies Light, structurally
    _light: type[Light] = RingLight
