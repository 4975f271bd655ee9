"""The devices of a run, as one set: opening them (emulated ones too), what the record says of
them, their state read back and restored, every commanded move recorded and checked against
limits, the frames steps grab numbered and stamped with that state, the simulator's truth and
the devices' reports, motion stopped for a suspension, and every device stopped and closed
however the run ends.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from microalign.engine._core.clock import Clock
from microalign.engine._core.context import DeviceContext, EmulationContext
from microalign.engine._core.errors import DeviceError, LimitError, MicroalignError
from microalign.engine._core.events import StepInfo
from microalign.engine._core.kinds import MovingKind, kind_of, moving_kind_of
from microalign.engine._core.registry import device_refs
from microalign.engine._recipe.compiled import Compiled, CompiledDevice
from microalign.engine._record.writer import RunRecord, jsonable
from microalign.engine.protocols import Camera, Device, Frame, GroundTruth, Platform, Reports
from microalign.engine.values import GrabbedFrame

__all__ = ["DeviceSet", "device_order"]


class DeviceSet:
    """One run's devices. Made before any opens, so that however far :meth:`open` gets, the run
    can :meth:`close` what it opened."""

    def __init__(
        self,
        compiled: Compiled,
        record: RunRecord,
        clock: Clock,
        recipe_dir: Path,
        *,
        dry_run: bool,
        emulate: bool,
        limits: Mapping[str, Any],
        plan: list[dict[str, Any]],
        frames_kept: int,
    ) -> None:
        self.compiled = compiled
        self.specs = compiled.devices["fake" if dry_run else "real"]
        """What this run opens: the fakes of a dry run, else the real devices."""
        self.record = record
        self.clock = clock
        self.recipe_dir = recipe_dir
        self.dry_run = dry_run
        self.emulate = emulate
        """Serial devices use their real drivers on emulators backed by the fakes (``--emulate``)."""
        self.limits = limits
        """Limits to check every commanded move against before the device moves (the pre-flight
        of a real run checks the real devices' limits on the simulated bench)."""
        self.plan = plan
        """Every move the steps commanded, appended as they command it: step, device, command,
        absolute target (the caller's list: it outlives the run)."""
        self.by_name: dict[str, object] = {}
        """The open devices, as steps and other devices see them (an emulated one: its real driver)."""
        self.backing: dict[str, object] = {}
        """The fakes that emulators move (``--emulate``), by device name."""
        self.emulators: dict[str, Any] = {}
        """Emulators that several devices share (one per port), by the emulators' own keys."""
        self.closers: list[Callable[[], None]] = []
        """What the emulators asked to do once every device is closed."""
        self.frames = frames_kept
        """Frames handed on so far (a resumed run's count on from the earlier parts'): the next
        frame's number."""

    def open(self) -> None:
        """Open every device, in :func:`device_order`; a device that fails to open is kept, to be
        stopped and closed with the others."""
        missing = [
            n
            for n, s in self.compiled.recipe.devices.items()
            if n not in self.specs and (self.dry_run or s.use)
        ]
        if missing and self.dry_run:
            raise MicroalignError(
                "cannot dry-run: device(s) "
                + ", ".join(repr(m) for m in missing)
                + " have no 'fake:' and are not simulated"
            )
        for name in device_order(self.specs):
            spec = self.specs[name]
            ctx = DeviceContext(name, self.by_name, self.clock, self.recipe_dir)
            real = self.compiled.devices["real"].get(name) if self.emulate else None
            if real is not None and real.kind.emulator is not None:
                self.open_emulated(name, spec, real, ctx)
                continue
            self.open_device(name, spec, ctx)
            self.record.event("device_opened", device=name, type=spec.kind.name)

    def open_device(
        self, name: str, spec: CompiledDevice, ctx: DeviceContext, params: BaseModel | None = None
    ) -> object:
        """Build and open one device (with ``params`` instead of its own: an emulated device's
        real driver, pointed at the emulator); an unexpected exception becomes a DeviceError
        naming it."""
        try:
            dev = spec.kind.cls(spec.params if params is None else params, ctx)
        except MicroalignError:
            raise
        except Exception as exc:
            raise DeviceError(name, "open", None, f"{type(exc).__name__}: {exc}") from exc
        self.by_name[name] = dev  # stopped and closed at the end even if open() fails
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
        del self.by_name[name]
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

    def describe(self) -> dict[str, dict[str, Any]]:
        """What the run record says of each device a step can use (see ``RunInfo.devices``)."""
        out: dict[str, dict[str, Any]] = {}
        for name, dev in self.by_name.items():
            kind = kind_of(dev)
            if kind is None:
                continue
            entry: dict[str, Any] = {"kind": kind.name, "type": type(dev).__name__}
            spec = self.specs.get(name)
            if spec is not None:
                entry["type"] = spec.kind.name
            try:
                if isinstance(kind, MovingKind):
                    entry["limits"] = jsonable(kind.limits(dev))
                    entry["initial"] = kind.recorded(kind.position(dev))
                    if isinstance(dev, Platform):
                        entry["stacking"] = dev.stacking()
                elif isinstance(dev, Camera):
                    entry["size_px"] = list(dev.image_size_px())
            except MicroalignError as exc:
                entry["error"] = str(exc)
            out[name] = entry
        return out

    def state(self) -> dict[str, Any]:
        """Every moving device's position, read back now (a device that fails to answer: null)."""
        state: dict[str, Any] = {}
        for name, dev in self.by_name.items():
            kind = moving_kind_of(dev)
            if kind is not None:
                try:
                    state[name] = kind.recorded(kind.position(dev))
                except MicroalignError:
                    state[name] = None
        return state

    def restore(self, state: Mapping[str, Any]) -> None:
        """Resuming: put every moving device back where the record last saw it (a device that is
        there already does not move; one outside its limits is refused before it moves)."""
        for name, value in state.items():
            dev = self.by_name.get(name)
            kind = moving_kind_of(dev)
            if value is not None and kind is not None:
                kind.move_to(dev, kind.from_record(value))
        self.record.event("devices_restored", state=dict(state))

    def moved(self, info: StepInfo, device: str, command: str, target: Any) -> None:
        """A step commands a move: record it, and refuse it if it breaks the limits given."""
        self.plan.append(
            {"step": info.id, "seq": info.seq, "device": device, "command": command, "target": target}
        )
        self.record.event("move", step=info.id, seq=info.seq, device=device, command=command, target=target)
        limits = self.limits.get(device)
        kind = moving_kind_of(self.by_name.get(device))
        if limits is None or kind is None:
            return
        values = target if isinstance(target, list) else [target]
        out = kind.outside(values, kind.ranges(limits))
        if out is None:
            return
        unit = kind.unit
        # a one-axis device's value needs no axis name
        what = f"{out.axis} = {out.value:g} {unit}" if len(kind.axes) > 1 else f"{out.value:g} {unit}"
        shown = ", ".join(f"{v:g}" for v in values)
        raise LimitError(
            device,
            f"{command}([{shown}])" if isinstance(target, list) else f"{command}({shown})",
            None,
            f"{what} is outside the limits [{out.low:g}, {out.high:g}] {unit} of the real device; nothing moved",
        )

    def grabbed(self, camera: str, frame: Frame) -> GrabbedFrame:
        """A frame a step grabbed, as the observers keep it: numbered in the run, with every
        moving device's state when it came."""
        grabbed = GrabbedFrame(
            self.frames, camera, frame.image, frame.timestamp_s, dict(frame.meta), self.state()
        )
        self.frames += 1
        return grabbed

    def truth(self) -> dict[str, Any]:
        """What the simulated devices know to be true (:class:`GroundTruth`), for the record."""
        out: dict[str, Any] = {}
        for name, dev in self.by_name.items():
            if isinstance(dev, GroundTruth):
                try:
                    out[name] = jsonable(dev.truth())
                except Exception as exc:  # truth is for the record; never fail a run on it
                    out[name] = {"error": f"{type(exc).__name__}: {exc}"}
        return out

    def reports(self) -> dict[str, Any]:
        """Each :class:`Reports` device's report, its warnings recorded and printed (a report that
        fails is a warning itself: it is for the record, and never fails a run)."""
        out: dict[str, Any] = {}
        for name, dev in self.by_name.items():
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

    def stop_motion(self) -> list[str]:
        """``stop()`` every moving device (a suspension); the names of those that stopped. A
        device that fails to is a warning: the suspension goes on to wait."""
        stopped: list[str] = []
        for name, dev in self.by_name.items():
            if isinstance(dev, Device) and moving_kind_of(dev) is not None:
                try:
                    dev.stop()
                    stopped.append(name)
                except Exception as exc:  # a suspension must go on to wait, not fail on this
                    self.record.event("warning", message=f"{name}.stop(): {type(exc).__name__}: {exc}")
        return stopped

    def close(self) -> list[str]:
        """``stop()`` then ``close()`` every device, the last opened first, then the backing fakes,
        then the emulators; what failed, one line each. Nothing that fails (a device, the record)
        keeps the next device from being stopped."""
        problems: list[str] = []
        for group in (self.by_name, self.backing):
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
