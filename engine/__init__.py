"""microalign's workflow engine: recipes, plugins, the runner and the run record.

The public names a plugin needs are re-exported here::

    from microalign.engine import StepContext, hookimpl, step, device, DeviceRef
    from microalign.engine.protocols import Camera, FocusStage, Manipulator, Platform

This package knows nothing of microscopes and imports no plugin and no device.
"""

from microalign.engine.clock import Clock, FakeClock, RealClock
from microalign.engine.context import DeviceContext, StepContext, StepLogger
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

__all__ = [
    "Clock",
    "DeviceContext",
    "DeviceError",
    "DeviceFault",
    "DeviceRef",
    "DeviceType",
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
