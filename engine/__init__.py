"""microalign's workflow engine: recipes, plugins, the runner and the run record.

The public names a plugin needs are re-exported here::

    from microalign.engine import StepContext, hookimpl, step, device, DeviceRef
    from microalign.engine.protocols import Camera, FocusStage, Manipulator, Platform

They are loaded on first use (PEP 562), so that ``microalign --help`` pays for none of them.
This package knows nothing of microscopes and imports no plugin and no device.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from microalign.engine.clock import Clock, FakeClock, RealClock
    from microalign.engine.context import (
        Answer,
        DeviceContext,
        EmulationContext,
        EmulatorOptions,
        StepContext,
        StepLogger,
    )
    from microalign.engine.diagnostics import Problem, RecipeError
    from microalign.engine.errors import (
        DeviceError,
        DeviceFault,
        FitError,
        LimitError,
        MeasurementError,
        MicroalignError,
        PluginError,
        RunAborted,
        StepTimeout,
        TransportError,
    )
    from microalign.engine.hookspecs import hookimpl, hookspec
    from microalign.engine.registry import DeviceRef, DeviceType, StepType, device, step

_EXPORTS = {
    "clock": ("Clock", "FakeClock", "RealClock"),
    "context": (
        "Answer",
        "DeviceContext",
        "EmulationContext",
        "EmulatorOptions",
        "StepContext",
        "StepLogger",
    ),
    "diagnostics": ("Problem", "RecipeError"),
    "errors": (
        "DeviceError",
        "DeviceFault",
        "FitError",
        "LimitError",
        "MeasurementError",
        "MicroalignError",
        "PluginError",
        "RunAborted",
        "StepTimeout",
        "TransportError",
    ),
    "hookspecs": ("hookimpl", "hookspec"),
    "registry": ("DeviceRef", "DeviceType", "StepType", "device", "step"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "Answer",
    "Clock",
    "DeviceContext",
    "DeviceError",
    "DeviceFault",
    "DeviceRef",
    "DeviceType",
    "EmulationContext",
    "EmulatorOptions",
    "FakeClock",
    "FitError",
    "LimitError",
    "MeasurementError",
    "MicroalignError",
    "PluginError",
    "Problem",
    "RealClock",
    "RecipeError",
    "RunAborted",
    "StepContext",
    "StepLogger",
    "StepTimeout",
    "StepType",
    "TransportError",
    "device",
    "hookimpl",
    "hookspec",
    "step",
]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'microalign.engine' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"microalign.engine.{module}"), name)
    globals()[name] = value
    return value
