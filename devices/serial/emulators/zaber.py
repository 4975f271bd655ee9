"""A Zaber ASCII daisy chain on a pseudo-terminal, backed by simulated stages.

:class:`ZaberEmulator` answers ``/DEV AXIS [ID] command`` lines (terminated by LF, CR or CRLF)
with ``@01 1 [ID] OK IDLE -- data`` CRLF replies for every device added to it. Each axis is
backed by an object satisfying an engine Protocol (a :class:`~microalign.engine.protocols.FocusStage`
or one axis of a :class:`~microalign.engine.protocols.Platform`) through a linear unit mapping
``value = offset + steps * unit_per_step``; a move takes ``distance / speed`` times
``time_scale`` (BUSY until then; an axis without a speed finishes on the next tick) and moves
the backend when it completes. The wire formatting here is written independently of the driver
in ``devices/serial/zaber.py``, so a bug in one is not mirrored in the other.

Behaviour modelled on Zaber's ASCII protocol manual:

- address 0 is a broadcast (every device answers, in address order); a command for an address
  that is not on the chain gets no answer; axis 0 is the whole device (``get pos`` answers every
  axis, ``move``/``home``/``stop`` act on every axis); an axis the device lacks is ``RJ BADAXIS``;
- commands: the empty command (status poll), ``get pos|resolution|limit.min|limit.max|
  limit.cycle.dist``, ``move abs N``, ``move rel N``, ``home``, ``stop``, ``estop``,
  ``warnings``, ``warnings clear``; anything else is ``RJ BADCOMMAND``; a missing or non-integer
  number, or a target outside ``limit.min..limit.max``, is ``RJ BADDATA``;
- the reply's flag is the highest-priority warning (F before W before N); a new move clears the
  NI and FS flags of its axis, ``warnings clear`` clears all but WR/WH, a finished ``home``
  clears WR/WH; ``stop`` mid-move leaves the axis where it was (interpolated) with flag NI;
- a backend that reports warning flags (:class:`~microalign.engine.protocols.Warnings`, e.g. a
  sim stage with a ``fault:`` knob) adds them to its axes' flags while they are set; a move the
  backend refuses while it reports a flag (a simulated stall) leaves the axis where it was with
  that flag (so the driver sees ``FS``), any other refusal sets FE;
- a command carrying a checksum (``:CC``) is verified; one whose checksum is wrong is dropped
  without a reply [?: what a real device does here is not confirmed]. Replies carry checksums
  when the emulator is built with ``checksums=True`` (as a device with ``comm.checksum 1``).

Faults (:class:`~microalign.devices.serial.emulators.pty.Fault`) are matched on the command's
first word (``move``, ``get``, ``home``, ``stop``, ``warnings``; ``poll`` for the empty
command): ``error`` answers ``RJ BADDATA`` without executing; ``interrupt`` and ``stall`` (taken
only by ``move`` and ``home``) end the motion at half the distance with flag NI or FS;
``silent``, ``short``, ``garbled``, ``stale``, ``late`` and ``hangup`` execute the command and
then alter (or drop) the reply, as :meth:`PtyEmulator.reply` does.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from microalign.devices.serial.emulators.pty import Fault, PtyEmulator
from microalign.engine import MicroalignError
from microalign.engine.protocols import FocusStage, Platform, Warnings

__all__ = [
    "BENCH_SPEED_DEG_PER_S",
    "BENCH_SPEED_UM_PER_S",
    "DEFAULT_CYCLE_DIST",
    "DEFAULT_DEG_PER_STEP",
    "DEFAULT_UM_PER_STEP",
    "ZaberEmulator",
    "bench_emulator",
]

log = logging.getLogger("microalign.devices.serial.emulators")

DEFAULT_UM_PER_STEP = 0.047625
"""Microstep size of a Zaber lead-screw stage at resolution 64 (um)."""
DEFAULT_CYCLE_DIST = 1_536_000
"""Microsteps per revolution of a Zaber rotary stage (``limit.cycle.dist``)."""
DEFAULT_DEG_PER_STEP = 360.0 / DEFAULT_CYCLE_DIST
"""Degrees per microstep for :data:`DEFAULT_CYCLE_DIST`."""
BENCH_SPEED_UM_PER_S = 1000.0
"""How fast ``microalign emulate zaber`` moves its focus stages: the driver's default
``speed_um_per_s``, so that a move takes as long as the driver plans for (a real device's speed
is its ``maxspeed`` setting)."""
BENCH_SPEED_DEG_PER_S = 10.0
"""How fast ``microalign emulate zaber`` turns its platform's axes: the driver's default
``speed_deg_per_s``."""
RESOLUTION = 64
FLAG_PRIORITY = ("FS", "FZ", "FD", "FO", "FQ", "FE", "WR", "WH", "WL", "WS", "NI", "NC", "NR")
MOTION_FAULTS = ("interrupt", "stall")
MAX_LINE = 1024


def _checksum(body: str) -> str:
    return f"{-sum(body.encode('ascii')) % 256:02X}"


def _ordered(flags: set[str]) -> list[str]:
    return [f for f in FLAG_PRIORITY if f in flags] + sorted(flags.difference(FLAG_PRIORITY))


def _highest(flags: set[str]) -> str:
    return next(iter(_ordered(flags)), "--")


@dataclass
class _Motion:
    start: int
    target: int
    t0: float
    t1: float
    flag: str | None
    homing: bool

    def at(self, now: float) -> int:
        if now >= self.t1 or self.t1 <= self.t0:
            return self.target
        frac = max(0.0, (now - self.t0) / (self.t1 - self.t0))
        return self.start + round((self.target - self.start) * frac)


@dataclass
class _Axis:
    """One emulated axis: a backend value (um or deg) seen as microsteps."""

    read: Callable[[], float]
    write: Callable[[float], None]
    unit_per_step: float
    offset: float
    limits: tuple[float, float]
    cycle: int | None
    flags: set[str] = field(default_factory=set)
    motion: _Motion | None = None
    backend_flags: Callable[[], tuple[str, ...]] | None = None
    """The backend's own warning flags (a simulated fault), read at every use."""
    speed_steps_per_s: float | None = None
    """How fast the axis moves (None: the chain's speed)."""

    def __post_init__(self) -> None:
        lo, hi = self.limits
        self.lo_steps = math.ceil((lo - self.offset) / self.unit_per_step - 1e-9)
        self.hi_steps = math.floor((hi - self.offset) / self.unit_per_step + 1e-9)

    def steps(self, now: float) -> int:
        if self.motion is not None:
            return self.motion.at(now)
        return round((self.read() - self.offset) / self.unit_per_step)

    def backend(self) -> set[str]:
        """The backend's warning flags now (none if it reports none)."""
        try:
            return set(self.backend_flags()) if self.backend_flags is not None else set()
        except MicroalignError as exc:
            log.warning("zaber emulator: backend warning flags failed: %s", exc)
            return set()

    def all_flags(self) -> set[str]:
        """The axis's own flags and the backend's."""
        return self.flags | self.backend()

    def put(self, steps: int) -> None:
        lo, hi = self.limits
        value = min(max(self.offset + steps * self.unit_per_step, lo), hi)
        try:
            self.write(value)
        except MicroalignError as exc:
            if self.backend():  # a backend fault: its flag shows while it lasts
                log.warning("zaber emulator: backend faulted on %r: %s", value, exc)
            else:  # the backend refused: report it as a limit fault
                log.warning("zaber emulator: backend refused %r: %s", value, exc)
                self.flags.add("FE")


class ZaberEmulator(PtyEmulator):
    """A chain of Zaber ASCII devices served on a pty (see the module docstring).

    ``faults`` are injected per command; ``homed=False`` makes every axis report WR until it
    is homed; ``speed_steps_per_s`` is the speed of every axis added without one of its own
    (None: their moves finish on the next tick, a few ms); ``time_scale`` multiplies every
    move's duration (0: moves finish at once); ``checksums=True`` appends a checksum to every
    reply.
    """

    name = "zaber emulator"

    def __init__(
        self,
        faults: list[Fault] | None = None,
        *,
        homed: bool = True,
        speed_steps_per_s: float | None = None,
        time_scale: float = 1.0,
        checksums: bool = False,
    ) -> None:
        super().__init__(faults)
        if speed_steps_per_s is not None and speed_steps_per_s <= 0:
            raise ValueError(f"speed_steps_per_s must be positive, not {speed_steps_per_s}")
        if not time_scale >= 0:
            raise ValueError(f"time_scale must be 0 or more, not {time_scale}")
        self.homed = homed
        self.speed_steps_per_s = speed_steps_per_s
        self.time_scale = time_scale
        self.checksums = checksums
        self.devices: dict[int, dict[int, _Axis]] = {}
        self._buffer = b""

    # ------------------------------------------------------------------ building the chain
    def add_axis(
        self,
        address: int,
        axis: int,
        read: Callable[[], float],
        write: Callable[[float], None],
        unit_per_step: float,
        offset: float,
        limits: tuple[float, float],
        cycle: int | None = None,
        flags: Callable[[], tuple[str, ...]] | None = None,
        speed: float | None = None,
    ) -> None:
        """Add axis ``axis`` (1-9) to device ``address`` (1-99): ``read``/``write`` get and
        set the backend value, ``value = offset + steps * unit_per_step``; ``limits`` (backend
        units) give ``limit.min``/``limit.max``; ``cycle`` is ``limit.cycle.dist`` (rotary);
        ``flags`` gives the backend's own warning flags (see the module docstring); ``speed``
        (backend units per second) is how fast it moves (None: the chain's
        ``speed_steps_per_s``)."""
        if not 1 <= address <= 99 or not 1 <= axis <= 9:
            raise ValueError(f"address must be 1-99 and axis 1-9, not {address} and {axis}")
        if not unit_per_step > 0:
            raise ValueError(f"the step size must be positive, not {unit_per_step}")
        if speed is not None and not speed > 0:
            raise ValueError(f"the speed must be positive, not {speed}")
        steps_per_s = None if speed is None else speed / unit_per_step
        with self._lock:
            axes = self.devices.setdefault(address, {})
            if axis in axes:
                raise ValueError(f"device {address} already has an axis {axis}")
            own = set() if self.homed else {"WR"}
            axes[axis] = _Axis(
                read,
                write,
                unit_per_step,
                offset,
                limits,
                cycle,
                own,
                backend_flags=flags,
                speed_steps_per_s=steps_per_s,
            )

    def add_focus_stage(
        self,
        address: int,
        stage: FocusStage,
        um_per_step: float = DEFAULT_UM_PER_STEP,
        offset_um: float = 0.0,
        *,
        axis: int = 1,
        speed_um_per_s: float | None = None,
    ) -> None:
        """Serve ``stage`` (an opened focus stage) as axis ``axis`` of device ``address``."""
        self.add_axis(
            address,
            axis,
            stage.position_um,
            stage.move_to,
            um_per_step,
            offset_um,
            stage.limits_um(),
            flags=_flags_of(stage),
            speed=speed_um_per_s,
        )

    def add_platform(
        self,
        address: int,
        platform: Platform,
        deg_per_step: float = DEFAULT_DEG_PER_STEP,
        offset_deg: float = 0.0,
        *,
        x_axis: int = 1,
        y_axis: int = 2,
        y_address: int | None = None,
        y_deg_per_step: float | None = None,
        y_offset_deg: float | None = None,
        speed_deg_per_s: float | None = None,
    ) -> None:
        """Serve ``platform``: theta_x as axis ``x_axis`` and theta_y as axis ``y_axis`` of
        device ``address`` (theta_y on ``y_address`` if given), both rotary with
        ``limit.cycle.dist = round(360 / deg_per_step)``, each turning at ``speed_deg_per_s``."""
        lim_x, lim_y = platform.limits_deg()

        def put_x(value: float) -> None:
            platform.rotate_to((value, platform.angles_deg()[1]))

        def put_y(value: float) -> None:
            platform.rotate_to((platform.angles_deg()[0], value))

        y_step = deg_per_step if y_deg_per_step is None else y_deg_per_step
        y_off = offset_deg if y_offset_deg is None else y_offset_deg
        for addr, ax, read, write, step, off, lim in (
            (address, x_axis, lambda: platform.angles_deg()[0], put_x, deg_per_step, offset_deg, lim_x),
            (
                address if y_address is None else y_address,
                y_axis,
                lambda: platform.angles_deg()[1],
                put_y,
                y_step,
                y_off,
                lim_y,
            ),
        ):
            cycle = round(360.0 / step)
            self.add_axis(addr, ax, read, write, step, off, lim, cycle, _flags_of(platform), speed_deg_per_s)

    def position_steps(self, address: int, axis: int = 1) -> int:
        """Where an axis is, in microsteps (mid-move: where it has got)."""
        with self._lock:
            return self.devices[address][axis].steps(time.monotonic())

    # ------------------------------------------------------------------ bytes in
    def feed(self, data: bytes) -> None:
        """Split what arrived into lines (LF, CR or CRLF) and answer each."""
        self._buffer += data
        while True:
            cut = [i for i in (self._buffer.find(b"\n"), self._buffer.find(b"\r")) if i >= 0]
            if not cut:
                break
            line, self._buffer = self._buffer[: min(cut)], self._buffer[min(cut) + 1 :]
            if line.strip():
                self._handle(line)
        if len(self._buffer) > MAX_LINE:
            log.warning("%s: dropping %d bytes without a line end", self.name, len(self._buffer))
            self._buffer = b""

    def _handle(self, raw: bytes) -> None:
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            log.warning("%s: ignoring a non-ASCII line %r", self.name, raw)
            return
        start = text.rfind("/")  # a '/' starts a new message: what came before is noise
        if start < 0:
            log.warning("%s: ignoring a line without '/': %r", self.name, raw)
            return
        body = text[start + 1 :]
        if ":" in body:
            body, _, cc = body.rpartition(":")
            if cc.strip().upper() != _checksum(body):
                log.warning("%s: dropping %r: bad checksum (expected %s)", self.name, raw, _checksum(body))
                return
        words = body.split()
        nums: list[int] = []
        while words and words[0].isdigit() and len(nums) < 3:
            nums.append(int(words.pop(0)))
        address = nums[0] if nums else 0
        axis = nums[1] if len(nums) > 1 else 0
        mid = nums[2] if len(nums) > 2 else None
        targets = sorted(self.devices) if address == 0 else [address] if address in self.devices else []
        if not targets:
            log.info("%s: no device %d on the chain: no answer to %r", self.name, address, raw)
            return
        name = words[0] if words else "poll"
        fault = self._take(name)
        kind = fault.kind if fault is not None else ""
        now = time.monotonic()
        out = b""
        for addr in targets:
            if kind == "error":
                out += self._line(addr, axis, mid, "RJ", now, "BADDATA")
                continue
            status, data = self._execute(addr, axis, words, now, kind if kind in MOTION_FAULTS else "")
            out += self._line(addr, axis, mid, status, now, data)
        if kind == "error":
            self.send(out)
        else:
            self.reply(name, out, None if kind in MOTION_FAULTS else fault)

    def _take(self, name: str) -> Fault | None:
        motion = name in ("move", "home")
        return self.take_fault(name, lambda fault: motion or fault.kind not in MOTION_FAULTS)

    def _line(self, address: int, axis: int, mid: int | None, status: str, now: float, data: str) -> bytes:
        axes = self._axes(address, axis) or []
        flags: set[str] = set()
        for a in axes:
            flags |= a.all_flags()
        busy = any(a.motion is not None for a in axes)
        flag = _highest(flags)
        body = f"{address:02d} {axis}" + ("" if mid is None else f" {mid:02d}")
        body += f" {status} {'BUSY' if busy else 'IDLE'} {flag} {data}"
        cc = f":{_checksum(body)}" if self.checksums else ""
        return f"@{body}{cc}\r\n".encode("ascii")

    def _axes(self, address: int, axis: int) -> list[_Axis] | None:
        axes = self.devices[address]
        if axis == 0:
            return [axes[k] for k in sorted(axes)]
        return [axes[axis]] if axis in axes else None

    # ------------------------------------------------------------------ commands
    def _execute(self, address: int, axis: int, words: list[str], now: float, fault: str) -> tuple[str, str]:
        axes = self._axes(address, axis)
        if axes is None:
            return "RJ", "BADAXIS"
        cmd, args = (words[0], words[1:]) if words else ("", [])
        if cmd == "" or (cmd in ("stop", "estop", "home") and not args):
            for ax in axes:
                if cmd in ("stop", "estop"):
                    self._stop(ax, now)
                elif cmd == "home":
                    self._start(ax, min(max(0, ax.lo_steps), ax.hi_steps), now, fault, homing=True)
            return "OK", "0"
        if cmd == "get" and len(args) == 1:
            values = [self._setting(ax, args[0], now) for ax in axes]
            if any(v is None for v in values):
                return "RJ", "BADCOMMAND"
            return "OK", " ".join(str(v) for v in values)
        if cmd == "move" and args and args[0] in ("abs", "rel"):
            if len(args) != 2 or not _is_int(args[1]):
                return "RJ", "BADDATA"
            n = int(args[1])
            targets = [n if args[0] == "abs" else ax.steps(now) + n for ax in axes]
            if any(not ax.lo_steps <= t <= ax.hi_steps for ax, t in zip(axes, targets, strict=True)):
                return "RJ", "BADDATA"
            for ax, t in zip(axes, targets, strict=True):
                self._start(ax, t, now, fault)
            return "OK", "0"
        if cmd == "warnings" and args in ([], ["clear"]):
            flags = _ordered(set().union(*(ax.all_flags() for ax in axes)))
            if args:
                for ax in axes:
                    ax.flags &= {"WR", "WH"}
            return "OK", " ".join([f"{len(flags):02d}", *flags])
        return "RJ", "BADCOMMAND"

    def _setting(self, ax: _Axis, name: str, now: float) -> int | None:
        if name == "pos":
            return ax.steps(now)
        if name == "resolution":
            return RESOLUTION
        if name == "limit.min":
            return ax.lo_steps
        if name == "limit.max":
            return ax.hi_steps
        if name == "limit.cycle.dist":
            return ax.cycle
        return None

    def _start(self, ax: _Axis, target: int, now: float, fault: str, homing: bool = False) -> None:
        start = ax.steps(now)
        ax.motion = None
        ax.flags -= {"NI", "FS"}
        flag = None
        if fault:
            target = start + int((target - start) / 2)
            flag = "NI" if fault == "interrupt" else "FS"
        speed = ax.speed_steps_per_s or self.speed_steps_per_s
        duration = abs(target - start) / speed * self.time_scale if speed else 0.0
        ax.motion = _Motion(start, target, now, now + duration, flag, homing)

    def _stop(self, ax: _Axis, now: float) -> None:
        if ax.motion is None:
            return
        ax.put(ax.motion.at(now))
        ax.motion = None
        ax.flags.add("NI")

    def tick(self, now: float) -> None:
        """Finish the moves whose time has come: move the backend, set the end flag."""
        for axes in self.devices.values():
            for ax in axes.values():
                motion = ax.motion
                if motion is None or now < motion.t1:
                    continue
                ax.put(motion.target)
                ax.motion = None
                if motion.flag:
                    ax.flags.add(motion.flag)
                elif motion.homing:
                    ax.flags -= {"WR", "WH"}


def _flags_of(backend: object) -> Callable[[], tuple[str, ...]] | None:
    return backend.warning_flags if isinstance(backend, Warnings) else None


def _is_int(text: str) -> bool:
    digits = text[1:] if text[:1] in "+-" else text
    return digits.isdigit()


def bench_emulator(
    platform: Platform,
    focus_by_address: dict[int, FocusStage],
    *,
    faults: list[Fault] | None = None,
    homed: bool = True,
    speed_steps_per_s: float | None = None,
    speed_um_per_s: float | None = None,
    speed_deg_per_s: float | None = None,
    time_scale: float = 1.0,
    um_per_step: float = DEFAULT_UM_PER_STEP,
    deg_per_step: float = DEFAULT_DEG_PER_STEP,
    checksums: bool = False,
) -> ZaberEmulator:
    """The standard chain: device 1 is the platform (axis 1 theta_x, axis 2 theta_y), each
    entry of ``focus_by_address`` (usually ``{2: focus_L, 3: focus_R}``) a one-axis focus
    stage; offsets are 0, so device position 0 is backend position 0. The focus stages move at
    ``speed_um_per_s``, the platform's axes at ``speed_deg_per_s`` (None: both at
    ``speed_steps_per_s``). Returned not yet started: call ``start()`` (``path`` is then the
    port) or use it in a ``with`` block."""
    emu = ZaberEmulator(
        faults, homed=homed, speed_steps_per_s=speed_steps_per_s, time_scale=time_scale, checksums=checksums
    )
    emu.add_platform(1, platform, deg_per_step, speed_deg_per_s=speed_deg_per_s)
    for address, stage in sorted(focus_by_address.items()):
        emu.add_focus_stage(address, stage, um_per_step, speed_um_per_s=speed_um_per_s)
    return emu
