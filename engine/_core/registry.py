"""Step and device types, and the registry plugins fill through the register hooks.

A step type is a name, a ``Params`` model, an ``Outputs`` model and a run function; a device
type is a name, a ``Params`` model and a class constructed as ``cls(params, ctx)``. Both are
usually declared with the :func:`step` and :func:`device` decorators::

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        camera: Annotated[str, DeviceRef(Camera)] = Field(description="Camera to grab from.")

    @step("grab", params=Params, outputs=Outputs)
    def grab(ctx: StepContext, params: Params) -> Outputs:
        '''Grab one frame.'''
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypeVar

from microalign.engine._core.errors import PluginError

if TYPE_CHECKING:
    from pydantic import BaseModel

    from microalign.engine._core.context import StepContext

__all__ = ["DeviceRef", "DeviceType", "Registry", "StepType", "device", "device_refs", "step"]

T = TypeVar("T")


@dataclass(frozen=True)
class DeviceRef:
    """Marks a ``str`` parameter as the name of a device that must provide ``kind``.

    ``kind`` is a Protocol from :mod:`microalign.engine.protocols` or a concrete device class
    (a simulated camera needing its ``sim.bench``). Use it as ``Annotated[str, DeviceRef(Camera)]``;
    ``validate`` checks that the named device exists and provides ``kind``.
    """

    kind: type


@dataclass(frozen=True)
class StepType:
    """A registered step type."""

    name: str
    params: type[BaseModel]
    outputs: type[BaseModel]
    run: Callable[[StepContext, Any], BaseModel]
    description: str
    plugin: str = ""
    asks_operator: bool = False
    """The step waits for an operator's answer (``confirm``): a real run without a terminal
    and without ``--yes`` is refused before any device opens."""


@dataclass(frozen=True)
class DeviceType:
    """A registered device type; ``cls(params, ctx)`` builds one."""

    name: str
    cls: type
    params: type[BaseModel]
    description: str
    plugin: str = ""
    simulated: bool = False
    """A simulated device: usable by --dry-run as it is (no ``fake:`` needed)."""
    emulator: Callable[[Any, Any, Any], Any] | None = None
    """Under ``run --emulate``: ``emulator(params, fake, ctx)`` serves the device's wire protocol
    backed by ``fake`` (the device's opened fake) and returns the params that point the real
    driver at it; ``ctx`` is an :class:`~microalign.engine._core.context.EmulationContext`."""

    def provides(self, kind: type) -> bool:
        """Whether instances satisfy ``kind`` (a Protocol or a class)."""
        try:
            return issubclass(self.cls, kind)
        except TypeError:  # a Protocol with data members: not used in protocols.py
            return False


def device_refs(model: type[BaseModel]) -> Iterator[tuple[str, DeviceRef]]:
    """The ``(field name, DeviceRef)`` pairs of a Params model; an optional device field may be
    written ``Annotated[str, DeviceRef(X)] | None`` as well as ``Annotated[str | None, ...]``."""
    for fname, info in model.model_fields.items():
        metas = list(info.metadata)
        for arg in getattr(info.annotation, "__args__", ()) or ():  # inside an Optional union
            metas += [m for m in getattr(arg, "__metadata__", ()) if isinstance(m, DeviceRef)]
        for meta in metas:
            if isinstance(meta, DeviceRef):
                yield fname, meta
                break


def _first_line(obj: object) -> str:
    doc = inspect.getdoc(obj) or ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


def step(
    name: str, *, params: type[BaseModel], outputs: type[BaseModel], asks_operator: bool = False
) -> Callable[[Callable[..., Any]], StepType]:
    """Declare a step type; the decorated function's docstring is its description.
    ``asks_operator=True`` marks a step that waits for the operator (see ``StepContext.ask``)."""

    def wrap(fn: Callable[..., Any]) -> StepType:
        return StepType(name, params, outputs, fn, _first_line(fn), fn.__module__, asks_operator)

    return wrap


def device(
    name: str,
    *,
    params: type[BaseModel],
    simulated: bool = False,
    emulator: Callable[[Any, Any, Any], Any] | None = None,
) -> Callable[[type[T]], type[T]]:
    """Declare a device class; it stays a class (``cls(params, ctx)``) and gains ``device_type``.
    ``simulated=True`` marks a device that dry runs may use as it is; ``emulator`` serves the
    device's protocol for ``run --emulate`` (see :attr:`DeviceType.emulator`)."""

    def wrap(cls: type[T]) -> type[T]:
        kind = DeviceType(name, cls, params, _first_line(cls), cls.__module__, simulated, emulator)
        cls.device_type = kind  # type: ignore[attr-defined]
        return cls

    return wrap


@dataclass
class Registry:
    """Every step and device type known to a plugin manager."""

    steps: dict[str, StepType] = field(default_factory=dict)
    devices: dict[str, DeviceType] = field(default_factory=dict)

    def register_step(self, kind: StepType, plugin: str = "") -> None:
        """Add a step type; a name registered twice is a :class:`PluginError`."""
        if not isinstance(kind, StepType):
            raise PluginError(
                f"plugin {plugin!r} registered {kind!r} as a step: expected a StepType "
                "(decorate the run function with @step(...))"
            )
        _add(self.steps, kind, plugin, "step")

    def register_device(self, kind: DeviceType | type, plugin: str = "") -> None:
        """Add a device type (a :class:`DeviceType` or a class decorated with @device)."""
        resolved = getattr(kind, "device_type", kind)
        if not isinstance(resolved, DeviceType):
            raise PluginError(
                f"plugin {plugin!r} registered {kind!r} as a device: expected a class decorated "
                "with @device(...) or a DeviceType"
            )
        _add(self.devices, resolved, plugin, "device")


K = TypeVar("K", StepType, DeviceType)


def _add(table: dict[str, K], kind: K, plugin: str, what: str) -> None:
    old = table.get(kind.name)
    if old is not None:
        raise PluginError(
            f"{what} type {kind.name!r} is registered twice: by {old.plugin!r} and {kind.plugin or plugin!r}"
        )
    table[kind.name] = kind
