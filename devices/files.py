"""Frame sets: recipes run on images captured elsewhere, or on a run's own recorded frames.

A frame set is a folder (docs/framesets.md): ``frames.jsonl``, one JSON object per frame
(``camera``, ``file``, ``state``, optional ``seq``, ``t_s``, ``meta``), the image files it names
(PNG, 8 or 16 bits; any format OpenCV reads losslessly), optional ``devices.json`` (the devices'
kinds, limits and positions at the start) and optional ``calibration.yaml``. A run's
``frames/`` folder is one.

``files.frames`` loads the set; ``files.focus_stage``, ``files.platform`` and
``files.manipulator`` hold the position a step commands, and ``files.camera`` serves the
recorded frame of its camera whose state is nearest to the devices' positions now. The
distance to that state, per device (um or deg), is in the frame's ``meta`` (``replay_distance``):
zero when a recipe re-executes exactly as recorded. At the end of the run ``files.frames``
reports, per camera, the largest distance served (``summary.json``'s ``device_reports``), with a
warning when a focus stage's or manipulator's exceeds a quarter of the depth of field::

    devices:
      frames: {use: files.frames, with: {path: captured/}}
      cam_L: {use: files.camera, with: {camera: cam_L}}
      focus_L: {use: files.focus_stage}
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from microalign.engine import (
    DEVICES,
    FRAMES_INDEX,
    DeviceContext,
    DeviceError,
    DeviceFault,
    DeviceRef,
    FileRefused,
    LimitError,
    MicroalignError,
    device,
    read_limited,
)
from microalign.engine.hookspecs import hookimpl
from microalign.engine.protocols import Frame, Stacking

__all__ = ["FrameEntry", "FrameSet", "read_frame_set", "replay_devices"]

Range = tuple[float, float]
_OPEN: Range = (-1e9, 1e9)
_DOF_FRACTION = 0.25
"""A frame served farther than this fraction of the depth of field from the focus asked is
warned of: its sharpness is visibly not that of the plane asked. (On the simulated bench, a
focus stack every 2 um serves frames up to 1 um, 0.28 DOF, away, and the equator's focus search
no longer converges; one every 1 um serves them up to 0.42 um, 0.12 DOF, away, and the hole is
measured as on the bench itself.)"""


class FrameSetError(MicroalignError):
    """A frame set that cannot be read: the message names the file, the line and the field."""


@dataclass(frozen=True)
class FrameEntry:
    """One line of ``frames.jsonl``."""

    line: int
    seq: int
    camera: str
    file: Path
    state: Mapping[str, Any]
    t_s: float
    meta: Mapping[str, Any]


def _number_or_vector(value: Any) -> bool:
    if isinstance(value, list):
        return bool(value) and all(map(_finite, value))
    return _finite(value)


MAX_INDEX_BYTES = 64 << 20
"""``frames.jsonl`` at most (about 200,000 frames)."""
MAX_HEADER_BYTES = 1 << 20
"""``devices.json`` at most."""
MAX_FRAME_BYTES = 256 << 20
"""One frame's file at most."""
MAX_FRAME_PIXELS = 64_000_000
"""One frame's pixels at most (an 8000 x 8000 sensor): a small PNG can ask for gigabytes."""
_PNG = b"\x89PNG\r\n\x1a\n"


def _read_small(path: Path, limit: int) -> bytes:
    """A frame set's file, read whole: FrameSetError for a special file or one over ``limit``."""
    try:
        return read_limited(path, limit)
    except FileRefused as exc:
        raise FrameSetError(f"{path}: {exc}") from None
    except OSError as exc:
        raise FrameSetError(f"{path}: cannot read: {exc.strerror or exc}") from None


def _finite(v: Any) -> bool:
    """A number a float holds: not a bool, NaN, an infinity or an integer past 1e308."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer of over 308 digits: JSON has no bound, a float has
        return False


def _range(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_finite(x) for x in v) and v[0] < v[1]


def _check_description(header: Path, name: str, entry: Any) -> None:
    """FrameSetError naming ``devices.json``, the device and the field, for a description the
    files.* devices cannot use: ``kind`` a name, ``limits`` a ``[low, high]`` pair (or one per
    axis), ``size_px`` two whole numbers of pixels, ``stacking`` a stacking order."""
    where = f"{header}: device {name!r}"
    if not isinstance(entry, dict):
        raise FrameSetError(f"{where}: a device is described by an object, not {json.dumps(entry)[:60]}")
    kind = entry.get("kind")
    if kind is not None and not isinstance(kind, str):
        raise FrameSetError(f"{where}: 'kind' must be a device kind's name, not {json.dumps(kind)[:60]}")
    limits = entry.get("limits")
    if limits is not None and not (
        _range(limits) or (isinstance(limits, list) and limits and all(map(_range, limits)))
    ):
        raise FrameSetError(
            f"{where}: 'limits' must be [low, high] with low < high (or one such pair per axis), "
            f"not {json.dumps(limits)[:60]}"
        )
    size = entry.get("size_px")
    if size is not None and not (
        isinstance(size, list)
        and len(size) == 2
        and all(isinstance(x, int) and not isinstance(x, bool) and 0 < x <= 100_000 for x in size)
    ):
        raise FrameSetError(
            f"{where}: 'size_px' must be [width, height] in whole pixels, not {json.dumps(size)[:60]}"
        )
    stacking = entry.get("stacking")
    if stacking is not None and stacking not in ("Rx.Ry", "Ry.Rx"):
        raise FrameSetError(
            f'{where}: \'stacking\' must be "Rx.Ry" or "Ry.Rx", not {json.dumps(stacking)[:60]}'
        )


def _present(path: Path) -> bool:
    """True if anything is at ``path``: a broken or looping symbolic link too (read, it is
    refused, naming why; taken for absent, it would be ignored)."""
    return path.is_symlink() or path.exists()


def _lines(text: str) -> list[str]:
    """The lines of a JSON Lines file: ended by LF, CRLF or CR only. ``str.splitlines`` also
    ends them at U+2028, U+0085 and others, which a JSON string may hold raw."""
    lines = re.split(r"\r\n|\r|\n", text)
    return lines[:-1] if lines and not lines[-1] else lines


def _json(text: str) -> Any:
    """``json.loads``; a ValueError (a JSONDecodeError, or one that says why) for a number of over
    4,300 digits or nesting deeper than the interpreter recurses, which json raises otherwise."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except ValueError:  # from int(): more digits than the interpreter converts
        raise ValueError(f"a number of over {sys.get_int_max_str_digits()} digits") from None


def _inside(name: str) -> bool:
    """A file name inside the set: relative, naming a file (not the folder), no ``..``, no NUL."""
    path = Path(name)
    return bool(path.parts) and "\0" not in name and not path.is_absolute() and ".." not in path.parts


def read_frame_set(folder: Path) -> tuple[list[FrameEntry], dict[str, Any]]:
    """The entries of ``folder/frames.jsonl`` and the ``devices`` of ``devices.json`` (empty if
    absent); :class:`FrameSetError` names the file, line and field of the first problem."""
    index = folder / FRAMES_INDEX
    if not _present(index):
        raise FrameSetError(f"{folder}: not a frame set (no {FRAMES_INDEX})")
    entries: list[FrameEntry] = []
    decoded = _read_small(index, MAX_INDEX_BYTES).decode("utf-8-sig", errors="replace")
    text = _lines(decoded)
    unended = not decoded.endswith(("\n", "\r"))  # only a last line without a line end can be torn
    for n, raw in enumerate(text, 1):
        if not raw.strip():
            continue
        where = f"{index}:{n}"
        try:
            obj = _json(raw)
        except json.JSONDecodeError as exc:
            if n == len(text) and unended:  # a run killed while writing its last line: the set ends before it
                break
            raise FrameSetError(f"{where}: not JSON ({exc.msg} at column {exc.colno})") from None
        except ValueError as exc:
            raise FrameSetError(f"{where}: not JSON ({exc})") from None
        if not isinstance(obj, dict):
            raise FrameSetError(f"{where}: a line is a JSON object, not {type(obj).__name__}")
        camera, name, state = obj.get("camera"), obj.get("file"), obj.get("state", {})
        if not isinstance(camera, str) or not camera:
            raise FrameSetError(f"{where}: 'camera' must be a camera's name, not {camera!r}")
        if not isinstance(name, str) or not _inside(name):
            raise FrameSetError(f"{where}: 'file' must be a file name inside the set, not {name!r}")
        if not isinstance(state, dict) or not all(_number_or_vector(v) or v is None for v in state.values()):
            raise FrameSetError(
                f"{where}: 'state' maps device names to a number or a list of numbers, not {state!r}"
            )
        seq = obj.get("seq", len(entries))
        t_s = obj.get("t_s", 0.0)
        meta = obj.get("meta", {})
        if not isinstance(seq, int) or isinstance(seq, bool):
            raise FrameSetError(f"{where}: 'seq' must be a whole number, not {seq!r}")
        if not _finite(t_s):
            raise FrameSetError(f"{where}: 't_s' must be a finite number (seconds), not {t_s!r}")
        if not isinstance(meta, dict):
            raise FrameSetError(f"{where}: 'meta' must be an object, not {meta!r}")
        clean = {k: v for k, v in state.items() if v is not None}
        entries.append(FrameEntry(n, seq, camera, folder / name, clean, float(t_s), meta))
    if not entries:
        raise FrameSetError(f"{index}: no frames")
    devices: dict[str, Any] = {}
    header = folder / DEVICES
    if _present(header):
        try:
            loaded = _json(_read_small(header, MAX_HEADER_BYTES).decode("utf-8-sig", errors="replace"))
        except json.JSONDecodeError as exc:
            raise FrameSetError(f"{header}:{exc.lineno}: not JSON ({exc.msg})") from None
        except ValueError as exc:
            raise FrameSetError(f"{header}: not JSON ({exc})") from None
        found = loaded.get("devices", {}) if isinstance(loaded, dict) else None
        if not isinstance(found, dict):
            raise FrameSetError(f"{header}: 'devices' must be an object")
        for name, entry in found.items():
            _check_description(header, name, entry)
        devices = found
    _check_consistent(index, header, entries, devices)
    return entries, devices


_READINGS = {
    "focus_stage": "a number (um)",
    "platform": "[theta_x, theta_y] (deg)",
    "manipulator": "[x, y, z] (um)",
}
_SHAPE_OF_KIND = {"focus_stage": 0, "platform": 2, "manipulator": 3}


def _shape(value: Any) -> int:
    """0 for a number, else the length of a list of numbers."""
    return len(value) if isinstance(value, list) else 0


def _check_consistent(
    index: Path, header: Path, entries: list[FrameEntry], devices: Mapping[str, Any]
) -> None:
    """FrameSetError, naming the line, for a device recorded as a number in one frame and a list
    in another (no distance picks between them: the first frame would be served for every
    position); and, naming ``devices.json`` and the line, for a ``kind`` that the frames
    contradict: a camera with a position in ``state``, a moving device with frames of its own or
    with readings of another kind's shape."""
    first: dict[str, FrameEntry] = {}
    for entry in entries:
        for key, value in entry.state.items():
            seen = first.setdefault(key, entry)
            if _shape(seen.state[key]) != _shape(value):
                raise FrameSetError(
                    f"{index}:{entry.line}: 'state' gives {key} {json.dumps(value)[:60]}, but line {seen.line} "
                    f"gives it {json.dumps(seen.state[key])[:60]}: a device's readings are all numbers or all "
                    "lists of one length"
                )
    cameras = {e.camera: e for e in reversed(entries)}  # each camera's first frame
    for name, described in devices.items():
        kind = described.get("kind")
        if kind == "camera" and name in first:
            raise FrameSetError(
                f"{header}: device {name!r} is a camera, but {index}:{first[name].line} records a position "
                f"of it in 'state'"
            )
        if kind not in _SHAPE_OF_KIND:
            continue
        if name in cameras:
            raise FrameSetError(
                f"{header}: device {name!r} is a {kind}, but {index}:{cameras[name].line} is a frame of a "
                f"camera of that name"
            )
        if name in first and _shape(first[name].state[name]) != _SHAPE_OF_KIND[kind]:
            raise FrameSetError(
                f"{header}: device {name!r} is a {kind}, which reads {_READINGS[kind]}, but "
                f"{index}:{first[name].line} records it as {json.dumps(first[name].state[name])[:60]}"
            )


def _show(position: Any) -> str:
    """A held position, short: ``-34.29``, ``[1.5, 0]``."""
    if isinstance(position, list):
        return "[" + ", ".join(f"{float(v):.4g}" for v in position) + "]"
    return f"{float(position):.4g}"


def _distance(a: Any, b: Any) -> float:
    if isinstance(a, list) or isinstance(b, list):
        av, bv = (list(x) if isinstance(x, list) else [x] for x in (a, b))
        if len(av) != len(bv):
            return math.inf
        return math.dist(av, bv)
    return abs(float(a) - float(b))


class FrameSetParams(BaseModel):
    """Parameters of files.frames."""

    model_config = ConfigDict(extra="forbid")

    path: str = Field(description="The frame set's folder (relative to the recipe's folder).")
    max_distance_um: float | None = Field(
        None,
        gt=0,
        description="Refuse a grab whose nearest recorded frame is farther than this from a focus stage's or "
        "manipulator's position held (um); default: serve it, its distance in the frame's meta.",
    )
    max_distance_deg: float | None = Field(
        None,
        gt=0,
        description="Refuse a grab whose nearest recorded frame is farther than this from a platform's angles "
        "held (deg); default: serve it.",
    )
    max_distance: float | None = Field(
        None,
        gt=0,
        description="The older name: max_distance_um and max_distance_deg both, the same number in um and deg.",
    )
    depth_of_field_um: float = Field(
        3.5,
        gt=0,
        description="The optics' depth of field (um; the simulated bench's is 3.5): the run's end warns of a "
        "camera served a frame more than a quarter of it from a focus stage's or manipulator's position held.",
    )

    @model_validator(mode="after")
    def _one_name(self) -> FrameSetParams:
        """One number for um and deg alike was the only bound before; given with the new names,
        which one holds would be a guess."""
        if self.max_distance is not None and (self.max_distance_um, self.max_distance_deg) != (None, None):
            raise ValueError(
                "give max_distance_um (and max_distance_deg), or the older max_distance, not both"
            )
        return self

    def limit(self, unit: str) -> tuple[str, float] | None:
        """The bound on a device of ``unit`` (um or deg), with the name it was given by."""
        if self.max_distance is not None:
            return "max_distance", self.max_distance
        value = self.max_distance_deg if unit == "deg" else self.max_distance_um
        return None if value is None else (f"max_distance_{unit}", value)


@dataclass
class _Largest:
    """The farthest a camera was served from one device's position: where it was asked, the
    frame served and where that frame was recorded."""

    distance: float
    asked: Any
    recorded: Any
    entry: FrameEntry


@device("files.frames", params=FrameSetParams, simulated=True)
class FrameSet:
    """A folder of recorded frames with the device state of each (a frame set)."""

    def __init__(self, params: FrameSetParams, ctx: DeviceContext) -> None:
        folder = Path(params.path).expanduser()
        self.folder = folder if folder.is_absolute() else ctx.recipe_dir / folder
        self._name = ctx.name
        try:
            self.entries, self.devices = read_frame_set(self.folder)
        except FrameSetError as exc:
            raise DeviceError(ctx.name, "open", None, str(exc)) from None
        self.positions: dict[str, Any] = {}
        """What the files.* moving devices hold now, by their name in the set's states."""
        self.units: dict[str, str] = {}
        """The unit of each held position: um (focus stage, manipulator) or deg (platform)."""
        self.params = params
        self.largest: dict[str, dict[str, _Largest]] = {}
        """Per camera and device, the farthest a frame was served from the position held."""
        self.served: dict[str, int] = {}
        """Frames served, per camera."""
        self._last: dict[str, int] = {}
        self._checked: set[str] = set()

    def open(self) -> None:
        """Nothing to acquire: the index was read when the device was made."""

    def stop(self) -> None:
        """Nothing moves."""

    def close(self) -> None:
        """Nothing to release."""

    def hold(self, key: str, position: Any, unit: str) -> None:
        """A files.* moving device holds ``position`` under ``key``; its ``unit`` (um or deg)
        decides which bound applies and whether the depth of field says how far is too far."""
        self.positions[key] = position
        self.units[key] = unit

    def cameras(self) -> list[str]:
        """The cameras that have frames in the set."""
        return sorted({e.camera for e in self.entries})

    def initial(self, name: str) -> Any:
        """Where device ``name`` was at the start: ``devices.json``, else its first frame."""
        described = self.devices.get(name, {})
        if isinstance(described, dict) and _number_or_vector(described.get("initial")):
            return described["initial"]
        for entry in self.entries:
            if name in entry.state:
                return entry.state[name]
        return None

    def recorded(self, name: str) -> list[Any]:
        """Every position the set has device ``name`` at (its frames' states, its start), each once."""
        found = [self.initial(name), *(e.state.get(name) for e in self.entries)]
        return list({json.dumps(p): p for p in found if p is not None}.values())

    def described(self, name: str, key: str) -> Any:
        """A field of device ``name`` in ``devices.json`` (None if absent)."""
        entry = self.devices.get(name)
        return entry.get(key) if isinstance(entry, dict) else None

    def nearest(self, camera: str) -> tuple[FrameEntry, dict[str, float]]:
        """The frame of ``camera`` whose state is nearest to the positions held now (the sum of
        the per-device distances, um and deg), and those distances. Among equally near frames
        the next one after the last served is taken, so an exact re-execution gets the frames
        in their recorded order."""
        if camera not in self._checked:
            self._check_states(camera)
            self._checked.add(camera)
        best: list[tuple[float, FrameEntry, dict[str, float]]] = []
        for entry in self.entries:
            if entry.camera != camera:
                continue
            parts = {
                k: _distance(v, self.positions[k]) for k, v in entry.state.items() if k in self.positions
            }
            total = sum(parts.values())
            if not best or total < best[0][0] - 1e-12:
                best = [(total, entry, parts)]
            elif abs(total - best[0][0]) <= 1e-12:
                best.append((total, entry, parts))
        if not best:
            known = ", ".join(self.cameras())
            raise DeviceFault(
                self._name, f"frame of {camera!r}", None, f"the set has no frames of it (cameras: {known})"
            )
        last = self._last.get(camera, -1)
        _, entry, parts = next((b for b in best if b[1].seq > last), best[0])
        self._refuse_far(camera, entry, parts)
        largest = self.largest.setdefault(camera, {})
        for key, d in parts.items():
            if key not in largest or d > largest[key].distance:
                largest[key] = _Largest(d, self.positions[key], entry.state[key], entry)
        self.served[camera] = self.served.get(camera, 0) + 1
        self._last[camera] = entry.seq
        return entry, parts

    def _refuse_far(self, camera: str, entry: FrameEntry, parts: Mapping[str, float]) -> None:
        """``max_distance_um``/``_deg``: a frame farther than that from where a device is held
        would be fitted as if it were taken there; refuse it, naming the camera, the position
        asked, the nearest frame's file and where it was recorded."""
        over: list[tuple[float, str, float, str, float]] = []
        for key, d in parts.items():
            bound = self.params.limit(self.units.get(key, "um"))
            if bound is not None and d > bound[1]:
                over.append((d / bound[1], key, d, *bound))
        if not over:
            return
        _, key, d, name, value = max(over)
        raise DeviceFault(
            self._name,
            f"frame of {camera!r}",
            None,
            f"no recorded frame near the positions held: the nearest ({entry.file.name}, {FRAMES_INDEX} "
            f"line {entry.line}) has {key} at {entry.state[key]}, {d:.3g} away from {_show(self.positions[key])} "
            f"({name} {value:g}); the set was not recorded where this recipe looks",
        )

    def report(self) -> dict[str, Any]:
        """For the run record, per camera: the frames served and, per device, the largest
        distance between the position held and the state of the frame served (with where it was
        asked, the frame and where that was recorded); a warning per camera and device in um
        served farther than a quarter of the depth of field."""
        dof = self.params.depth_of_field_um
        cameras: dict[str, Any] = {}
        warnings: list[str] = []
        for camera in sorted(self.served):
            largest: dict[str, Any] = {}
            for key, far in sorted(self.largest.get(camera, {}).items()):
                unit = self.units.get(key, "um")
                largest[key] = {
                    "distance": far.distance,
                    "unit": unit,
                    "asked": far.asked,
                    "recorded": far.recorded,
                    "file": far.entry.file.name,
                    "line": far.entry.line,
                }
                if unit == "um" and far.distance > _DOF_FRACTION * dof:
                    warnings.append(
                        f"camera {camera!r} was served a frame {far.distance:.3g} um from where {key} was held: "
                        f"{far.entry.file.name} ({FRAMES_INDEX} line {far.entry.line}), recorded at "
                        f"{_show(far.recorded)} um for {_show(far.asked)} um, more than a quarter of the depth of field "
                        f"({dof:g} um); results from such frames are no finer than that (record the set more "
                        "densely there, or refuse such frames with max_distance_um)"
                    )
            cameras[camera] = {"frames": self.served[camera], "largest_distance": largest}
        return {
            "folder": str(self.folder),
            "depth_of_field_um": dof,
            "cameras": cameras,
            "warnings": warnings,
        }

    def _check_states(self, camera: str) -> None:
        """A device whose recorded position varies between this camera's frames picks among them:
        if no files.* device of the recipe holds it, the frames would be served in file order,
        whatever the recipe commands. Refuse that, naming the names on both sides."""
        frames = [e for e in self.entries if e.camera == camera]
        varying = sorted(
            {k for e in frames for k in e.state if any(f.state.get(k) != e.state[k] for f in frames)}
        )
        unheld = [k for k in varying if k not in self.positions]
        if not unheld:
            return
        held = ", ".join(sorted(self.positions)) or "none"
        raise DeviceError(
            self._name,
            f"frames of {camera!r}",
            None,
            f"the frames of {camera!r} were recorded at varying positions of {', '.join(unheld)}, which no "
            f"files.* device of the recipe holds (they hold: {held}); name the device that plays it, e.g. "
            f"`{{use: files.focus_stage, with: {{name: {unheld[0]}}}}}`, so the frames are picked by position",
        )


class _Member(BaseModel):
    model_config = ConfigDict(extra="forbid")

    frames: Annotated[str, DeviceRef(FrameSet)] = Field(
        "replay_frames", description="The files.frames device holding the set."
    )
    name: str | None = Field(None, description="This device's name in the set's states (default: its own).")


class _FromSet:
    """Plumbing of the files.* devices: the set, this device's key in its states."""

    def __init__(self, params: _Member, ctx: DeviceContext) -> None:
        self.set: FrameSet = ctx.device(params.frames, FrameSet)
        self._name = ctx.name
        self.key = params.name or ctx.name

    def open(self) -> None:
        """Nothing to acquire."""

    def stop(self) -> None:
        """Nothing moves."""

    def close(self) -> None:
        """Nothing to release."""

    def _limits(self, n: int) -> Any:
        """``devices.json``'s limits of this device of ``n`` axes (open if it gives none): one
        ``[low, high]`` pair, or ``n`` of them; DeviceError naming the file for another shape."""
        limits = self.set.described(self.key, "limits")
        if limits is None:
            return [_OPEN] * n if n > 1 else _OPEN
        if not (
            _range(limits)
            if n == 1
            else isinstance(limits, list) and len(limits) == n and all(map(_range, limits))
        ):
            shape = "[low, high]" if n == 1 else f"{n} [low, high] pairs, one per axis"
            raise DeviceError(
                self._name,
                "limits",
                None,
                f"{self.set.folder / DEVICES}: device {self.key!r}: 'limits' must be {shape} for this device, "
                f"not {json.dumps(limits)[:60]}",
            )
        return limits

    def _check(self, command: str, values: list[float], limits: list[Range]) -> None:
        for i, (v, (lo, hi)) in enumerate(zip(values, limits, strict=True)):
            if not math.isfinite(v) or not lo <= v <= hi:
                axis = f"axis {i}: " if len(values) > 1 else ""
                raise LimitError(self._name, command, None, f"{axis}{v:g} is outside [{lo:g}, {hi:g}]")


class FilesCameraParams(_Member):
    """Parameters of files.camera."""

    camera: str | None = Field(
        None, description="The camera's name in the set (default: this device's name)."
    )


@device("files.camera", params=FilesCameraParams, simulated=True)
class FilesCamera(_FromSet):
    """A camera serving a frame set's frames: the one recorded nearest to the devices' positions."""

    def __init__(self, params: FilesCameraParams, ctx: DeviceContext) -> None:
        super().__init__(params, ctx)
        self.camera = params.camera or ctx.name
        if self.camera not in self.set.cameras():
            known = ", ".join(self.set.cameras())
            raise DeviceError(
                ctx.name, "open", None, f"the frame set has no camera {self.camera!r} (cameras: {known})"
            )
        self._size: tuple[int, int] | None = None
        self._kind: tuple[int, int, str] | None = None  # (width, height, dtype) of the frames served
        self._first = ""  # the first frame served (file and line), which the others must be like

    def image_size_px(self) -> tuple[int, int]:
        """``(width, height)`` of the set's frames of this camera."""
        if self._size is None:
            size = self.set.described(self.camera, "size_px")
            if isinstance(size, list) and len(size) == 2:
                self._size = (int(size[0]), int(size[1]))
            else:
                first = next(e for e in self.set.entries if e.camera == self.camera)
                height, width = self._read(first).shape[:2]
                self._size = (int(width), int(height))
        return self._size

    def grab(self) -> Frame:
        """The recorded frame nearest to the current state, exactly as it was recorded."""
        entry, distance = self.set.nearest(self.camera)
        image = self._read(entry)
        meta = dict(entry.meta)
        meta.update(
            frame_file=entry.file.name,
            replay_of_seq=entry.seq,
            replay_distance=distance,
            replay_max_distance=max(distance.values(), default=0.0),
        )
        return Frame(image, entry.t_s, meta)

    def _read(self, entry: FrameEntry) -> Any:
        """The frame's pixels; DeviceFault naming the file and its line when the file is not an
        image, too large, or not of the size and depth of the set's other frames of this camera."""
        import cv2
        import numpy as np

        where = f"{entry.file} ({FRAMES_INDEX} line {entry.line})"
        try:
            data = read_limited(entry.file, MAX_FRAME_BYTES)
        except FileRefused as exc:
            raise DeviceFault(self._name, "grab", None, f"{where} {exc}") from None
        except FileNotFoundError:
            raise DeviceFault(self._name, "grab", None, f"{where} is missing") from None
        except OSError as exc:
            raise DeviceFault(
                self._name, "grab", None, f"{where} cannot be read: {exc.strerror or exc}"
            ) from None
        if not data:  # OpenCV asserts on an empty buffer (cv2.error)
            raise DeviceFault(self._name, "grab", None, f"{where} is empty, not an image")
        if data[:8] == _PNG and len(data) >= 24:
            width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
            if width * height > MAX_FRAME_PIXELS:
                raise DeviceFault(
                    self._name,
                    "grab",
                    None,
                    f"{where} is a PNG of {width} x {height} pixels, over the {MAX_FRAME_PIXELS:,} "
                    "pixel limit (a decompression bomb?)",
                )
        try:
            image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error:
            image = None
        if image is None:
            raise DeviceFault(self._name, "grab", None, f"{where} is not an image OpenCV can read")
        if image.dtype not in (np.uint8, np.uint16):  # a float or signed TIFF: no camera's counts
            raise DeviceFault(
                self._name, "grab", None, f"{where} is an image of {image.dtype}, not of 8 or 16-bit counts"
            )
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        self._same_as_the_others(image, where)
        return image

    def _same_as_the_others(self, image: Any, where: str) -> None:
        """A frame of another size or depth than the camera's first (or than ``size_px`` in
        ``devices.json``) is refused, naming both: served silently, it moves a focus curve's
        peak; and the odd one may be the first."""
        height, width = image.shape[:2]
        kind = (int(width), int(height), str(image.dtype))
        if self._kind is None:
            described = self.set.described(self.camera, "size_px")
            if isinstance(described, list) and len(described) == 2 and list(described) != [width, height]:
                raise DeviceFault(
                    self._name,
                    "grab",
                    None,
                    f"{where} is {width} x {height} px, but devices.json gives camera {self.camera!r} "
                    f"size_px {described}",
                )
            self._kind, self._first = kind, where
            return
        if kind != self._kind:
            w0, h0, d0 = self._kind
            raise DeviceFault(
                self._name,
                "grab",
                None,
                f"{where} is {width} x {height} px ({image.dtype}), but camera {self.camera!r}'s other "
                f"frames are {w0} x {h0} px ({d0}), like its first, {self._first}",
            )


@device("files.focus_stage", params=_Member, simulated=True)
class FilesFocusStage(_FromSet):
    """A focus stage of a frame set: holds the commanded position, which picks the frames."""

    def __init__(self, params: _Member, ctx: DeviceContext) -> None:
        super().__init__(params, ctx)
        start = self.set.initial(self.key)
        self.set.hold(self.key, float(start) if isinstance(start, int | float) else 0.0, "um")

    def move_to(self, position_um: float) -> None:
        """Hold ``position_um`` (checked against the recorded limits)."""
        lo, hi = self.limits_um()
        self._check(f"move_to({position_um!r})", [float(position_um)], [(lo, hi)])
        self.set.hold(self.key, float(position_um), "um")

    def position_um(self) -> float:
        """The position held."""
        return float(self.set.positions[self.key])

    def limits_um(self) -> Range:
        """The recorded limits (open if the set has none)."""
        lo, hi = self._limits(1)
        return float(lo), float(hi)


@device("files.platform", params=_Member, simulated=True)
class FilesPlatform(_FromSet):
    """A platform of a frame set: holds the commanded angles, which pick the frames."""

    def __init__(self, params: _Member, ctx: DeviceContext) -> None:
        super().__init__(params, ctx)
        start = self.set.initial(self.key)
        self.set.hold(
            self.key, list(start) if isinstance(start, list) and len(start) == 2 else [0.0, 0.0], "deg"
        )

    def rotate_to(self, angles_deg: tuple[float, float]) -> None:
        """Hold ``angles_deg`` (checked against the recorded limits)."""
        values = [float(a) for a in angles_deg]
        self._check(f"rotate_to({tuple(values)!r})", values, list(self.limits_deg()))
        self.set.hold(self.key, values, "deg")

    def angles_deg(self) -> tuple[float, float]:
        """The angles held."""
        x, y = self.set.positions[self.key]
        return float(x), float(y)

    def limits_deg(self) -> tuple[Range, Range]:
        """The recorded limits (open if the set has none)."""
        (a, b), (c, d) = self._limits(2)
        return (float(a), float(b)), (float(c), float(d))

    def stacking(self) -> Stacking:
        """The recorded stacking (Rx.Ry if the set does not say)."""
        return "Ry.Rx" if self.set.described(self.key, "stacking") == "Ry.Rx" else "Rx.Ry"


class FilesManipulatorParams(_Member):
    """Parameters of files.manipulator."""

    snap_um: float = Field(
        0.025,
        ge=0,
        description="A target within this of a position the set has the manipulator at, on every axis (um), "
        "is held at that position: a manipulator rounds its targets to its step (0.04 um on the simulated "
        "bench and an MP-285), so that is where it went. 0: every target held as commanded.",
    )


@device("files.manipulator", params=FilesManipulatorParams, simulated=True)
class FilesManipulator(_FromSet):
    """A manipulator of a frame set: holds the commanded position, which picks the frames, or
    the recorded position it rounds to (snap_um): an unchanged recipe reads back what the
    recorded manipulator did, not what it was told."""

    def __init__(self, params: FilesManipulatorParams, ctx: DeviceContext) -> None:
        super().__init__(params, ctx)
        self._snap = params.snap_um
        self._recorded = [
            [float(v) for v in p] for p in self.set.recorded(self.key) if isinstance(p, list) and len(p) == 3
        ]
        start = self.set.initial(self.key)
        self.set.hold(
            self.key, list(start) if isinstance(start, list) and len(start) == 3 else [0.0] * 3, "um"
        )

    def move_to(self, position_um: tuple[float, float, float]) -> None:
        """Hold ``position_um`` (checked against the recorded limits), or the recorded position
        within ``snap_um`` of it (the nearest)."""
        values = [float(v) for v in position_um]
        self._check(f"move_to({tuple(values)!r})", values, list(self.limits_um()))
        near = [
            p for p in self._recorded if all(abs(a - b) <= self._snap for a, b in zip(p, values, strict=True))
        ]
        self.set.hold(self.key, min(near, key=lambda p: math.dist(p, values)) if near else values, "um")

    def move_by(self, delta_um: tuple[float, float, float]) -> None:
        """Hold the position moved by ``delta_um``."""
        x, y, z = self.position_um()
        dx, dy, dz = (float(d) for d in delta_um)
        self.move_to((x + dx, y + dy, z + dz))

    def position_um(self) -> tuple[float, float, float]:
        """The position held."""
        x, y, z = self.set.positions[self.key]
        return float(x), float(y), float(z)

    def limits_um(self) -> tuple[Range, Range, Range]:
        """The recorded limits (open if the set has none)."""
        (a, b), (c, d), (e, f) = self._limits(3)
        return (float(a), float(b)), (float(c), float(d)), (float(e), float(f))


_TYPES = {
    "camera": "files.camera",
    "focus_stage": "files.focus_stage",
    "platform": "files.platform",
    "manipulator": "files.manipulator",
}


def _kind_of(value: Any) -> str | None:
    """The kind of device a recorded position belongs to, from its shape: a number is a focus
    stage's (um), ``[theta_x, theta_y]`` a platform's (deg), ``[x, y, z]`` a manipulator's (um)."""
    if isinstance(value, int | float):
        return "focus_stage"
    if isinstance(value, list):
        return {2: "platform", 3: "manipulator"}.get(len(value))
    return None


def replay_devices(frames_dir: Path) -> dict[str, dict[str, Any]]:
    """The devices that replay a frame set: each device of its ``devices.json`` as the files.*
    device of its kind, plus the set itself (``replay_frames``). A set made elsewhere may have no
    ``devices.json``: its cameras are those of its frames, and each device of its states is the
    files.* device its position's shape says (a number: a focus stage)."""
    entries, devices = read_frame_set(frames_dir)
    out: dict[str, dict[str, Any]] = {
        "replay_frames": {"use": "files.frames", "with": {"path": str(frames_dir)}}
    }
    for name, described in devices.items():
        kind = described.get("kind") if isinstance(described, dict) else None
        if kind in _TYPES:
            out[name] = {"use": _TYPES[kind]}
    for entry in entries:
        out.setdefault(entry.camera, {"use": _TYPES["camera"]})
        for name, value in entry.state.items():
            kind = _kind_of(value)
            if kind is not None:
                out.setdefault(name, {"use": _TYPES[kind]})
    return out


@hookimpl
def microalign_replay_devices(frames_dir: Path) -> dict[str, dict[str, Any]] | None:
    """Replay a run's frames with the files.* devices."""
    try:
        return replay_devices(frames_dir)
    except FrameSetError as exc:
        raise MicroalignError(str(exc)) from None


@hookimpl
def microalign_register_devices(register: Callable[[Any], None]) -> None:
    """Register the files.* device types."""
    for cls in (FrameSet, FilesCamera, FilesFocusStage, FilesPlatform, FilesManipulator):
        register(cls)


if TYPE_CHECKING:  # mypy proves the devices satisfy their Protocols structurally
    from microalign.engine.protocols import Camera, FocusStage, Manipulator, Platform, Reports

    _camera: type[Camera] = FilesCamera
    _focus: type[FocusStage] = FilesFocusStage
    _manipulator: type[Manipulator] = FilesManipulator
    _platform: type[Platform] = FilesPlatform
    _reports: type[Reports] = FrameSet
