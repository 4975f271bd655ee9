"""Building the plugin manager: built-ins first, then entry points, then ``check_pending``.

Built-in plugins are listed by module name and loaded exactly like third-party ones. A
third-party plugin is a module (or object) named by an entry point in the ``microalign`` group::

    [project.entry-points.microalign]
    my_plugin = "my_package.microalign_plugin"

``MICROALIGN_DISABLE_PLUGIN_AUTOLOAD=1`` turns entry-point loading off; ``MICROALIGN_PLUGINS``
(comma-separated module names) or ``microalign -p MODULE`` loads more modules by name.

An installed plugin (an entry point) that fails to import, to validate or to register its types
is disabled on its own, with a warning naming it, its module, its distribution and the error:
the other plugins and every command go on without it (:attr:`Plugins.disabled` says which and
why). A plugin named by ``-p`` or ``MICROALIGN_PLUGINS`` that fails is an error: it was asked
for. A plugin that registers no hooks at all is kept, with a warning (:attr:`Plugins.hookless`).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import logging
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import pluggy

from microalign.engine import hookspecs
from microalign.engine._core.errors import PluginError
from microalign.engine._core.registry import Registry

__all__ = ["BUILTIN_PLUGINS", "DisabledPlugin", "HooklessPlugin", "Plugins", "load_plugins"]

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
    "microalign.plugins.recorder.observer",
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
ENTRY_POINT_GROUP = "microalign"
_HOOK_HINT = "hook names start with microalign_ and must match engine/hookspecs.py"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DisabledPlugin:
    """An installed plugin (an entry point) that failed to load, validate or register, and why."""

    name: str
    """The entry point's name (the plugin's name in the plugin manager)."""
    module: str
    distribution: str
    """The installed distribution declaring the entry point ("" if unknown)."""
    version: str
    error: str
    """What went wrong: ``ExceptionType: message``."""

    @property
    def message(self) -> str:
        dist = f", from distribution {self.distribution} {self.version}".rstrip() if self.distribution else ""
        return f"plugin {self.name!r} (module {self.module}{dist}) disabled: {self.error}"

    def as_json(self) -> dict[str, str]:
        return {
            "name": self.name,
            "module": self.module,
            "distribution": self.distribution,
            "version": self.version,
            "error": self.error,
            "message": self.message,
        }


@dataclass(frozen=True)
class HooklessPlugin:
    """A plugin that registers no hooks: loaded, but it adds nothing."""

    name: str
    module: str
    unmarked: tuple[str, ...] = ()
    """Its functions named like hooks (``microalign_*``) that lack ``@hookimpl``."""

    @property
    def message(self) -> str:
        unmarked = f" ({', '.join(self.unmarked)}: not marked)" if self.unmarked else ""
        return (
            f"plugin {self.name!r} (module {self.module}) registers no hooks: did you forget @hookimpl?"
            f"{unmarked}"
        )

    def as_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "module": self.module,
            "unmarked": list(self.unmarked),
            "message": self.message,
        }


@dataclass
class Plugins:
    """A plugin manager and the step and device types its plugins registered."""

    pm: pluggy.PluginManager
    registry: Registry
    disabled: list[DisabledPlugin] = field(default_factory=list)
    """Installed plugins left out because they failed (each reported with a warning)."""
    hookless: list[HooklessPlugin] = field(default_factory=list)
    """Loaded plugins that register no hooks (each reported with a warning)."""


@dataclass(frozen=True)
class _Origin:
    """Where an entry-point plugin comes from."""

    name: str
    module: str
    distribution: str
    version: str

    def disable(self, error: str) -> DisabledPlugin:
        disabled = DisabledPlugin(self.name, self.module, self.distribution, self.version, error)
        log.warning("%s", disabled.message)
        return disabled


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _import(name: str, why: str) -> object:
    try:
        return importlib.import_module(name)
    except Exception as exc:  # whatever the module raised: the error names it, no traceback
        raise PluginError(f"cannot import plugin module {name!r} ({why}): {_error_text(exc)}") from None


def _entry_points() -> Iterable[importlib.metadata.EntryPoint]:
    """The ``microalign`` entry points of the installed distributions (one per distribution name)."""
    return importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)


def _origin(ep: importlib.metadata.EntryPoint) -> _Origin:
    dist = ep.dist
    name = version = ""
    if dist is not None:
        name = str(dist.name or "")
        version = str(dist.version or "")
    return _Origin(ep.name, ep.module, name, version)


def _load_entry_points(pm: pluggy.PluginManager) -> tuple[dict[str, _Origin], list[DisabledPlugin]]:
    """Load and register each entry point on its own: one that fails to import (or that pluggy
    refuses) is disabled, not the others."""
    loaded: dict[str, _Origin] = {}
    disabled: list[DisabledPlugin] = []
    for ep in _entry_points():
        if pm.has_plugin(ep.name) or pm.is_blocked(ep.name):
            continue
        origin = _origin(ep)
        try:
            plugin = ep.load()
            if pm.is_registered(plugin):  # a module a built-in or another entry point loaded already
                continue
            pm.register(plugin, name=ep.name)
        except Exception as exc:
            disabled.append(origin.disable(_error_text(exc)))
            continue
        loaded[ep.name] = origin
    return loaded, disabled


def load_plugins(extra: Iterable[str] = (), *, builtins: Iterable[str] | None = None) -> Plugins:
    """Build the plugin manager and the registry; raise :class:`PluginError` on a bad built-in
    or named plugin (an installed one that fails is disabled with a warning)."""
    pm = pluggy.PluginManager("microalign")
    pm.add_hookspecs(hookspecs)
    for name in BUILTIN_PLUGINS if builtins is None else builtins:
        pm.register(_import(name, "built-in"), name=name)
    installed: dict[str, _Origin] = {}
    disabled: list[DisabledPlugin] = []
    if os.environ.get(AUTOLOAD_OFF_ENV, "") in ("", "0"):
        installed, disabled = _load_entry_points(pm)
    names = [n.strip() for n in os.environ.get(EXTRA_PLUGINS_ENV, "").split(",") if n.strip()]
    for name in [*names, *extra]:
        if pm.get_plugin(name) is None:
            module = _import(name, f"from {EXTRA_PLUGINS_ENV} or -p")
            if pm.is_registered(module):  # loaded through its entry point: asked for, it must not fail
                installed.pop(pm.get_name(module) or "", None)
            else:
                try:
                    pm.register(module, name=name)
                except pluggy.PluginValidationError as exc:
                    raise PluginError(f"plugin {name!r}: {exc} ({_HOOK_HINT})") from None
    while True:  # each installed plugin that fails validation is left out on its own
        try:
            pm.check_pending()
            break
        except pluggy.PluginValidationError as exc:
            bad = pm.get_name(exc.plugin)
            if bad is None or bad not in installed:
                raise PluginError(f"plugin {bad or exc.plugin!r}: {exc} ({_HOOK_HINT})") from None
            pm.unregister(exc.plugin)
            disabled.append(installed.pop(bad).disable(f"{_error_text(exc)} ({_HOOK_HINT})"))
    registry = _collect(pm, installed, disabled)
    return Plugins(pm, registry, disabled, _hookless(pm))


_Add = Callable[[Registry, Any, str], None]
_HOOKS: tuple[tuple[str, _Add], ...] = (
    ("microalign_register_steps", Registry.register_step),
    ("microalign_register_devices", Registry.register_device),
)


def _collect(
    pm: pluggy.PluginManager, installed: dict[str, _Origin], disabled: list[DisabledPlugin]
) -> Registry:
    """The registry: the built-in and named plugins' types (an error raises), then each installed
    plugin's, all or nothing: one whose hook raises or whose type clashes is disabled."""
    registry = Registry()
    for hook_name, add in _HOOKS:
        for impl in reversed(getattr(pm.hook, hook_name).get_hookimpls()):
            if impl.plugin_name in installed:
                continue
            plugin = impl.plugin_name
            impl.function(lambda kind, _p=plugin, _add=add: _add(registry, kind, _p))
    for name in list(installed):
        trial = Registry(dict(registry.steps), dict(registry.devices))
        try:
            for hook_name, add in _HOOKS:
                for impl in getattr(pm.hook, hook_name).get_hookimpls():
                    if impl.plugin_name == name:
                        impl.function(lambda kind, _add=add, _r=trial, _p=name: _add(_r, kind, _p))
        except Exception as exc:  # a third-party bug must not end every command
            pm.unregister(name=name)
            disabled.append(installed.pop(name).disable(_error_text(exc)))
            continue
        registry = trial
    return registry


def _hookless(pm: pluggy.PluginManager) -> list[HooklessPlugin]:
    """The registered plugins that implement no hook (each logged as a warning)."""
    found = []
    for name, plugin in pm.list_name_plugin():
        if plugin is None or pm.get_hookcallers(plugin):
            continue
        module = getattr(plugin, "__name__", None) or type(plugin).__module__
        unmarked = tuple(
            sorted(
                n for n in dir(plugin) if n.startswith("microalign_") and callable(getattr(plugin, n, None))
            )
        )
        entry = HooklessPlugin(str(name), str(module), unmarked)
        log.warning("%s", entry.message)
        found.append(entry)
    return found
