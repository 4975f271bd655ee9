"""The plugin module the entry point names: it registers the example's step and device types.

Only hook functions belong here. The engine imports this module at every start, so it imports
nothing heavy: numpy is imported when the step runs.
"""

from __future__ import annotations

from collections.abc import Callable

from microalign.engine import DeviceType, StepType, hookimpl

from microalign_example.light import RingLight
from microalign_example.sharpness import sharpness


@hookimpl
def microalign_register_steps(register: Callable[[StepType], None]) -> None:
    """Register the example.sharpness step type."""
    register(sharpness)


@hookimpl
def microalign_register_devices(register: Callable[[DeviceType | type], None]) -> None:
    """Register the example.ring_light device type."""
    register(RingLight)
