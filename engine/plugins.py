"""Building the plugin manager: built-ins first, then entry points, then ``check_pending``.

Built-in plugins are listed by module name and loaded exactly like third-party ones. A
third-party plugin is a module (or object) named by an entry point in the ``microalign`` group::

    [project.entry-points.microalign]
    my_plugin = "my_package.microalign_plugin"

``MICROALIGN_DISABLE_PLUGIN_AUTOLOAD=1`` turns entry-point loading off; ``MICROALIGN_PLUGINS``
(comma-separated module names) or ``microalign -p MODULE`` loads more modules by name.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterable
from dataclasses import dataclass

import pluggy

from microalign.engine import hookspecs
from microalign.engine.errors import PluginError
from microalign.engine.registry import Registry

__all__ = ["BUILTIN_PLUGINS", "Plugins", "load_plugins"]

BUILTIN_PLUGINS: tuple[str, ...] = (
    "microalign.plugins.steps.core",
    "microalign.plugins.steps.focus",
    "microalign.plugins.steps.select",
    "microalign.plugins.steps.fit",
    "microalign.plugins.steps.measure",
    "microalign.plugins.steps.alignment",
    "microalign.plugins.steps.calibrate",
    "microalign.plugins.steps.budget",
    "microalign.plugins.calibration",
    "microalign.plugins.recorder",
    "microalign.plugins.frames",
    "microalign.devices.sim.plugins",
    "microalign.devices.serial.mp285",
    "microalign.devices.serial.zaber",
    "microalign.devices.serial.emulate",
    "microalign.devices.opencv_camera",
    "microalign.devices.files",
)
AUTOLOAD_OFF_ENV = "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD"
EXTRA_PLUGINS_ENV = "MICROALIGN_PLUGINS"


@dataclass
class Plugins:
    """A plugin manager and the step and device types its plugins registered."""

    pm: pluggy.PluginManager
    registry: Registry


def _import(name: str, why: str) -> object:
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise PluginError(f"cannot import plugin module {name!r} ({why}): {exc}") from None


def load_plugins(extra: Iterable[str] = (), *, builtins: Iterable[str] | None = None) -> Plugins:
    """Build the plugin manager and the registry; raise :class:`PluginError` on a bad plugin."""
    pm = pluggy.PluginManager("microalign")
    pm.add_hookspecs(hookspecs)
    for name in BUILTIN_PLUGINS if builtins is None else builtins:
        pm.register(_import(name, "built-in"), name=name)
    if os.environ.get(AUTOLOAD_OFF_ENV, "") in ("", "0"):
        try:
            pm.load_setuptools_entrypoints("microalign")
        except Exception as exc:  # a broken third-party package must not show a traceback
            raise PluginError(f"loading plugins from the 'microalign' entry points failed: {exc}") from None
    names = [n.strip() for n in os.environ.get(EXTRA_PLUGINS_ENV, "").split(",") if n.strip()]
    for name in [*names, *extra]:
        if pm.get_plugin(name) is None:
            module = _import(name, f"from {EXTRA_PLUGINS_ENV} or -p")
            if not pm.is_registered(module):  # already loaded through its entry point
                pm.register(module, name=name)
    try:
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        raise PluginError(
            f"plugin {pm.get_name(exc.plugin) or exc.plugin!r}: {exc} "
            "(hook names start with microalign_ and must match engine/hookspecs.py)"
        ) from None
    return Plugins(pm, _collect(pm))


def _collect(pm: pluggy.PluginManager) -> Registry:
    registry = Registry()
    for hook, add in (
        (pm.hook.microalign_register_steps, registry.register_step),
        (pm.hook.microalign_register_devices, registry.register_device),
    ):
        for impl in reversed(hook.get_hookimpls()):
            plugin = impl.plugin_name
            impl.function(lambda kind, _p=plugin, _add=add: _add(kind, _p))
    return registry
