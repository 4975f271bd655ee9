"""The runner's devices: opening them (emulated ones too), what the record says of them, their
state read back, moves told to the run and checked against limits, frames handed to the run,
and stopping and closing them whatever happens. Mixed into :class:`~microalign.engine.runner.Runner`.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from typing import Any

from microalign.engine.clock import Clock
from microalign.engine.compiled import Compiled, CompiledDevice
from microalign.engine.context import DeviceContext, EmulationContext
from microalign.engine.errors import DeviceError, LimitError, MicroalignError
from microalign.engine.observe import Observers
from microalign.engine.protocols import (
    Camera,
    FocusStage,
    Frame,
    GroundTruth,
    Manipulator,
    Platform,
    Reports,
)
from microalign.engine.record import RunRecord, jsonable
from microalign.engine.registry import device_refs
from microalign.engine.run import RunInfo, StepInfo
from microalign.engine.values import GrabbedFrame

__all__ = ["RunDevices", "device_order"]


class RunDevices:
    """Device handling of a run (a mixin of the Runner, which sets these attributes)."""

    c: Compiled
    obs: Observers
    record: RunRecord
    info: RunInfo
    clock: Clock
    dry_run: bool
    emulate: bool
    recipe_dir: Any
    devices: dict[str, object]
    backing: dict[str, object]
    emulators: dict[str, Any]
    closers: list[Callable[[], None]]
    plan: list[dict[str, Any]]
    limits: dict[str, Any]
    frames_seen: int

    def open_devices(self, specs: Mapping[str, CompiledDevice]) -> None:
        missing = [n for n, s in self.c.recipe.devices.items() if n not in specs and (self.dry_run or s.use)]
        if missing and self.dry_run:
            raise MicroalignError(
                "cannot dry-run: device(s) "
                + ", ".join(repr(m) for m in missing)
                + " have no 'fake:' and are not simulated"
            )
        for name in device_order(specs):
            spec = specs[name]
            ctx = DeviceContext(name, self.devices, self.clock, self.recipe_dir)
            real = self.c.devices["real"].get(name) if self.emulate else None
            if real is not None and real.kind.emulator is not None:
                self.open_emulated(name, spec, real, ctx)
                continue
            self.devices[name] = self.open_device(name, spec, ctx)
            self.record.event("device_opened", device=name, type=spec.kind.name)

    def open_device(self, name: str, spec: CompiledDevice, ctx: DeviceContext, params: Any = None) -> object:
        """Build and open one device; an unexpected exception becomes a DeviceError naming it."""
        try:
            dev = spec.kind.cls(spec.params if params is None else params, ctx)
        except MicroalignError:
            raise
        except Exception as exc:
            raise DeviceError(name, "open", None, f"{type(exc).__name__}: {exc}") from exc
        self.devices[name] = dev  # stopped and closed at the end even if open() fails
        try:
            dev.open()
        except MicroalignError:
            raise
        except Exception as exc:
            raise DeviceError(name, "open", None, f"{type(exc).__name__}: {exc}") from exc
        return dev

    def open_emulated(
        self, name: str, fake: CompiledDevice, real: CompiledDevice, ctx: DeviceContext
    ) -> None:
        """``--emulate``: open the fake, serve the real driver's protocol backed by it, and open
        the real driver on the emulator's port. Steps and other devices see the real driver."""
        emulator = real.kind.emulator
        if emulator is None:
            raise MicroalignError(f"device {name!r} ({real.kind.name}) has no emulator")
        backing = self.open_device(name, fake, ctx)
        del self.devices[name]
        self.backing[name] = backing
        emulation = EmulationContext(name, self.emulators, self.closers)
        try:
            params = emulator(real.params, backing, emulation)
        except MicroalignError:
            raise
        except Exception as exc:
            raise DeviceError(name, "emulate", None, f"{type(exc).__name__}: {exc}") from exc
        self.open_device(name, real, ctx, params)
        self.record.event(
            "device_opened",
            device=name,
            type=real.kind.name,
            emulated_by=fake.kind.name,
            port=getattr(params, "port", None),
        )

    def describe_devices(self) -> dict[str, dict[str, Any]]:
        """What the run record says of each device a step can use (see ``RunInfo.devices``)."""
        out: dict[str, dict[str, Any]] = {}
        for name, dev in self.devices.items():
            kind = _kind(dev)
            if kind is None:
                continue
            entry: dict[str, Any] = {"kind": kind, "type": type(dev).__name__}
            spec = self.c.devices["fake" if self.dry_run else "real"].get(name)
            if spec is not None:
                entry["type"] = spec.kind.name
            try:
                if isinstance(dev, Camera):
                    entry["size_px"] = list(dev.image_size_px())
                else:
                    entry["limits"] = jsonable(_limits(dev))
                    entry["initial"] = _position(dev)
                    if isinstance(dev, Platform):
                        entry["stacking"] = dev.stacking()
            except MicroalignError as exc:
                entry["error"] = str(exc)
            out[name] = entry
        return out

    def device_state(self) -> dict[str, Any]:
        """Every moving device's position, read back now (a device that fails to answer: null)."""
        state: dict[str, Any] = {}
        for name, dev in self.devices.items():
            if isinstance(dev, (Manipulator, Platform, FocusStage)) and not isinstance(dev, GroundTruth):
                try:
                    state[name] = _position(dev)
                except MicroalignError:
                    state[name] = None
        return state

    def restore(self, state: Mapping[str, Any]) -> None:
        """Resuming: put every moving device back where the record last saw it (a device that is
        there already does not move; one outside its limits is refused before it moves)."""
        for name, value in state.items():
            dev = self.devices.get(name)
            if value is None or dev is None:
                continue
            if isinstance(dev, Manipulator):
                x, y, z = (float(v) for v in value)
                dev.move_to((x, y, z))
            elif isinstance(dev, Platform):
                tx, ty = (float(v) for v in value)
                dev.rotate_to((tx, ty))
            elif isinstance(dev, FocusStage):
                dev.move_to(float(value))
        self.record.event("devices_restored", state=dict(state))

    def moved(self, info: StepInfo, device: str, command: str, target: Any) -> None:
        """A step commands a move: record it, and refuse it if it breaks the limits given."""
        self.plan.append(
            {"step": info.id, "seq": info.seq, "device": device, "command": command, "target": target}
        )
        self.record.event("move", step=info.id, seq=info.seq, device=device, command=command, target=target)
        limits = self.limits.get(device)
        if limits is None:
            return
        values = target if isinstance(target, list) else [target]
        ranges = [limits] if not isinstance(limits[0], list | tuple) else list(limits)
        names = ("theta_x", "theta_y") if len(values) == 2 else ("x", "y", "z") if len(values) == 3 else ("",)
        unit = "deg" if len(values) == 2 else "um"
        for axis, value, (lo, hi) in zip(names, values, ranges, strict=False):
            if not lo <= value <= hi:
                what = f"{axis} = {value:g} {unit}" if axis else f"{value:g} {unit}"
                shown = ", ".join(f"{v:g}" for v in values)
                raise LimitError(
                    device,
                    f"{command}([{shown}])" if isinstance(target, list) else f"{command}({shown})",
                    None,
                    f"{what} is outside the limits [{lo:g}, {hi:g}] {unit} of the real device; nothing moved",
                )

    def frame_grabbed(self, info: StepInfo, camera: str, frame: Frame) -> None:
        grabbed = GrabbedFrame(
            self.frames_seen, camera, frame.image, frame.timestamp_s, dict(frame.meta), self.device_state()
        )
        self.frames_seen += 1
        self.obs.frame_grabbed(self.info, info, grabbed)

    def truth(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, dev in self.devices.items():
            if isinstance(dev, GroundTruth):
                try:
                    out[name] = jsonable(dev.truth())
                except Exception as exc:  # truth is for the record; never fail a run on it
                    out[name] = {"error": f"{type(exc).__name__}: {exc}"}
        return out

    def device_reports(self) -> dict[str, Any]:
        """Each :class:`Reports` device's report, its warnings recorded and printed (a report that
        fails is a warning itself: it is for the record, and never fails a run)."""
        out: dict[str, Any] = {}
        for name, dev in self.devices.items():
            if not isinstance(dev, Reports):
                continue
            try:
                report = jsonable(dict(dev.report()))
            except Exception as exc:  # a report is for the record; never fail a run on it
                report = {"warnings": [f"report(): {type(exc).__name__}: {exc}"]}
            out[name] = report
            lines = report.get("warnings")
            for line in lines if isinstance(lines, list) else ():
                message = f"device {name!r}: {line}"
                self.record.event("warning", device=name, message=message)
                print(f"warning: {message}", file=sys.stderr, flush=True)
        return out

    def stop_devices(self) -> list[str]:
        problems: list[str] = []
        for group in (self.devices, self.backing):
            for name, dev in reversed(list(group.items())):
                for action in ("stop", "close"):
                    try:
                        getattr(dev, action)()
                    except Exception as exc:  # every device must get stop() and close()
                        problems.append(f"{name}.{action}(): {type(exc).__name__}: {exc}")
                try:  # nor may any device's stop depend on the record being writable
                    self.record.event(
                        "device_closed", device=name, **({"backing": True} if group is self.backing else {})
                    )
                except Exception as exc:
                    problems.append(f"recording that {name} closed: {type(exc).__name__}: {exc}")
        for close in reversed(self.closers):
            try:
                close()
            except Exception as exc:  # an emulator that will not close must not lose the record
                problems.append(f"closing an emulator: {type(exc).__name__}: {exc}")
        self.closers.clear()
        return problems


def _kind(dev: object) -> str | None:
    """The capability a recorded device has (a manipulator before a focus stage: both have
    ``position_um``, only a manipulator ``move_by``)."""
    if isinstance(dev, GroundTruth):
        return None
    for protocol, kind in (
        (Camera, "camera"),
        (Manipulator, "manipulator"),
        (Platform, "platform"),
        (FocusStage, "focus_stage"),
    ):
        if isinstance(dev, protocol):
            return kind
    return None


def _position(dev: object) -> Any:
    if isinstance(dev, Manipulator):
        return list(dev.position_um())
    if isinstance(dev, Platform):
        return list(dev.angles_deg())
    if isinstance(dev, FocusStage):
        return dev.position_um()
    return None


def _limits(dev: object) -> Any:
    if isinstance(dev, Platform):
        return dev.limits_deg()
    if isinstance(dev, (Manipulator, FocusStage)):
        return dev.limits_um()
    return None


def device_order(specs: Mapping[str, CompiledDevice]) -> list[str]:
    """Recipe order, except that a device comes after the devices its params name."""
    order: list[str] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if name in order or name not in specs:
            return
        if name in visiting:
            raise MicroalignError(f"devices refer to each other in a cycle through {name!r}")
        visiting.add(name)
        for fname, _ in device_refs(specs[name].kind.params):
            visit(getattr(specs[name].params, fname))
        visiting.discard(name)
        order.append(name)

    for name in specs:
        visit(name)
    return order
