"""microalign's workflow engine: recipes, plugins, the runner and the run record.

This module is the engine's public face: everything a plugin, a device or a script needs is
importable from here, and nothing else is promised::

    from microalign.engine import StepContext, hookimpl, step, device, DeviceRef, MeasurementError
    from microalign.engine.protocols import Camera, FocusStage, Manipulator, Platform
    from microalign.engine.values import Image, Points2D
    from microalign.engine.testing import run_recipe, read_events

The public modules are this facade, :mod:`~microalign.engine.protocols` (what a device is),
:mod:`~microalign.engine.values` (what a step can log), :mod:`~microalign.engine.hookspecs` (the
hooks), :mod:`~microalign.engine.testing` (running a recipe in-process, reading its record) and
``python -m microalign.engine``. The sub-packages whose names start with ``_`` are the engine's
own: their names and contents change without notice, and an import-linter contract keeps the
built-in plugins and devices off them. docs/architecture.md draws the layers.

Names are loaded on first use (PEP 562), so that ``microalign --help`` pays for none of them.
This package knows nothing of microscopes and imports no plugin and no device.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from microalign.engine._cli.common import (
        EXIT_FAILED,
        EXIT_OK,
        EXIT_USAGE,
        Command,
        RunOptions,
        UsageError,
        logs_dir,
    )
    from microalign.engine._cli.console import (
        Console,
    )
    from microalign.engine._core.clock import (
        Clock,
        FakeClock,
        RealClock,
    )
    from microalign.engine._core.context import (
        Answer,
        DeviceContext,
        EmulationContext,
        StepContext,
        StepLogger,
    )
    from microalign.engine._core.errors import (
        DeviceError,
        DeviceFault,
        Diagnostics,
        FitError,
        LimitError,
        MeasurementError,
        MicroalignError,
        PluginError,
        Problem,
        RecipeError,
        RunAborted,
        StepTimeout,
        TransportError,
    )
    from microalign.engine._core.events import (
        ControlEvent,
        RecordOptions,
        RepairedFile,
        RunInfo,
        RunStatus,
        StepInfo,
        StepResult,
        StepStatus,
    )
    from microalign.engine._core.manager import (
        Plugins,
        load_plugins,
    )
    from microalign.engine._core.registry import (
        DeviceRef,
        DeviceType,
        StepType,
        device,
        step,
    )
    from microalign.engine._recipe.compiled import (
        Compiled,
    )
    from microalign.engine._recipe.load import (
        load_recipe,
    )
    from microalign.engine._recipe.located import (
        model_keys,
        report_validation,
        validate_strict,
    )
    from microalign.engine._recipe.shipped import (
        find_calibration,
        resolve_recipe,
    )
    from microalign.engine._recipe.source import (
        DataPath,
        FileRefused,
        Located,
        load_file,
        load_text,
        read_limited,
    )
    from microalign.engine._record.layout import (
        DEVICES,
        FRAMES_DIR,
        FRAMES_INDEX,
        RECORDING,
    )
    from microalign.engine._record.listing import (
        resolve_run,
    )
    from microalign.engine._run.preflight import (
        needs_preflight,
        preflight,
    )
    from microalign.engine._run.reexecute import (
        reexecute,
    )
    from microalign.engine._run.standalone import (
        run_alone,
    )
    from microalign.engine.hookspecs import (
        hookimpl,
        hookspec,
    )

_EXPORTS = {
    "_cli.common": (
        "Command",
        "EXIT_FAILED",
        "EXIT_OK",
        "EXIT_USAGE",
        "RunOptions",
        "UsageError",
        "logs_dir",
    ),
    "_cli.console": ("Console",),
    "_core.clock": (
        "Clock",
        "FakeClock",
        "RealClock",
    ),
    "_core.context": (
        "Answer",
        "DeviceContext",
        "EmulationContext",
        "StepContext",
        "StepLogger",
    ),
    "_core.errors": (
        "DeviceError",
        "DeviceFault",
        "Diagnostics",
        "FitError",
        "LimitError",
        "MeasurementError",
        "MicroalignError",
        "PluginError",
        "Problem",
        "RecipeError",
        "RunAborted",
        "StepTimeout",
        "TransportError",
    ),
    "_core.events": (
        "ControlEvent",
        "RecordOptions",
        "RepairedFile",
        "RunInfo",
        "RunStatus",
        "StepInfo",
        "StepResult",
        "StepStatus",
    ),
    "_core.manager": (
        "Plugins",
        "load_plugins",
    ),
    "_core.registry": (
        "DeviceRef",
        "DeviceType",
        "StepType",
        "device",
        "step",
    ),
    "_recipe.compiled": ("Compiled",),
    "_recipe.load": ("load_recipe",),
    "_recipe.located": (
        "model_keys",
        "report_validation",
        "validate_strict",
    ),
    "_recipe.shipped": (
        "find_calibration",
        "resolve_recipe",
    ),
    "_recipe.source": (
        "DataPath",
        "FileRefused",
        "Located",
        "load_file",
        "load_text",
        "read_limited",
    ),
    "_record.layout": (
        "DEVICES",
        "FRAMES_DIR",
        "FRAMES_INDEX",
        "RECORDING",
    ),
    "_record.listing": ("resolve_run",),
    "_run.preflight": (
        "needs_preflight",
        "preflight",
    ),
    "_run.reexecute": ("reexecute",),
    "_run.standalone": ("run_alone",),
    "hookspecs": (
        "hookimpl",
        "hookspec",
    ),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "DEVICES",
    "EXIT_FAILED",
    "EXIT_OK",
    "EXIT_USAGE",
    "FRAMES_DIR",
    "FRAMES_INDEX",
    "RECORDING",
    "Answer",
    "Clock",
    "Command",
    "Compiled",
    "Console",
    "ControlEvent",
    "DataPath",
    "DeviceContext",
    "DeviceError",
    "DeviceFault",
    "DeviceRef",
    "DeviceType",
    "Diagnostics",
    "EmulationContext",
    "FakeClock",
    "FileRefused",
    "FitError",
    "LimitError",
    "Located",
    "MeasurementError",
    "MicroalignError",
    "PluginError",
    "Plugins",
    "Problem",
    "RealClock",
    "RecipeError",
    "RecordOptions",
    "RepairedFile",
    "RunAborted",
    "RunInfo",
    "RunOptions",
    "RunStatus",
    "StepContext",
    "StepInfo",
    "StepLogger",
    "StepResult",
    "StepStatus",
    "StepTimeout",
    "StepType",
    "TransportError",
    "UsageError",
    "device",
    "find_calibration",
    "hookimpl",
    "hookspec",
    "load_file",
    "load_plugins",
    "load_recipe",
    "load_text",
    "logs_dir",
    "model_keys",
    "needs_preflight",
    "preflight",
    "read_limited",
    "reexecute",
    "report_validation",
    "resolve_recipe",
    "resolve_run",
    "run_alone",
    "step",
    "validate_strict",
]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'microalign.engine' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"microalign.engine.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return [*globals(), *__all__]
