"""Fuzzing frame sets and the files microalign reads: a located error or a correct read.

A small valid frame set is drawn (one or two cameras, a few tiny 8- or 16-bit PNGs each,
written with OpenCV at test time, a ``frames.jsonl``, often a ``devices.json``) and then
mutated once: a frame of another size, bit depth or channel count, in another lossless format,
truncated, replaced by garbage or by a PNG header announcing an enormous image, or missing; a
``frames.jsonl`` line torn, given fields of the wrong type, huge numbers, deep nesting, odd
characters or other line ends; a ``devices.json`` with bad ``size_px``, ``limits``, ``kind``,
``initial`` or ``stacking``, nested values, huge integers, or not JSON at all.

Each set is read in process the way ``microalign replay --reexecute`` reads it
(:func:`replay_devices`, then every ``files.*`` device it names, each camera grabbing each of
its frames at the positions they were recorded at). The property: the read either serves every
frame exactly as it was written (colour turned to grey), or raises a :class:`MicroalignError`
whose message names the file at fault (and its ``frames.jsonl`` line where one applies), within
a few seconds. Any other exception, a frame served silently wrong, an unlocated message or a
hang is a bug.

Then every path the tool reads (a recipe, its ``calibration:``, a set's ``frames.jsonl``,
``devices.json`` and frames) is replaced by each special file (a FIFO, ``/dev/zero``,
``/dev/urandom``, ``/dev/null``, a directory, a socket, a symlink loop, an unreadable file, a
file over the size limit), directly or through a symbolic link: each is refused at once, the
message naming the path and what it is.

Inputs tried are counted as in test_fuzz_recipes.py (``$MICROALIGN_FUZZ_COUNTS``).
"""

from __future__ import annotations

import copy
import errno
import itertools
import json
import math
import os
import re
import shutil
import signal
import socket
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import run_cli
from test_fuzz_recipes import EXAMPLES, Tally, sample, tally_fixture

from microalign.devices import files
from microalign.devices.files import (
    FilesCamera,
    FilesFocusStage,
    FilesManipulator,
    FilesPlatform,
    FrameSet,
    replay_devices,
)
from microalign.engine._core.clock import FakeClock
from microalign.engine._core.context import DeviceContext
from microalign.engine._core.errors import MicroalignError, RecipeError
from microalign.engine._recipe.load import load_recipe
from microalign.plugins.calibration import load_calibration

TALLY = Tally("tests/test_fuzz_framesets.py")
_write_counts = tally_fixture(TALLY)

INDEX = "frames.jsonl"
HEADER = "devices.json"
TIMEOUT_S = 5.0
"""Every read answers within this (a FIFO waited on, a bomb decoded, would not)."""


class Hung(BaseException):
    """A read that did not answer within its time (a BaseException: no ``except Exception`` of
    the code under test may swallow it)."""


@contextmanager
def within(seconds: float) -> Iterator[None]:
    """Raise :class:`Hung` in the block if it runs longer than ``seconds`` (SIGALRM interrupts a
    blocking open or read)."""

    def hang(signum: int, frame: Any) -> None:
        raise Hung(f"no answer within {seconds:g} s")

    old = signal.signal(signal.SIGALRM, hang)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ---------------------------------------------------------------------- the cases
@dataclass(frozen=True)
class Where:
    """Where an error must point: a file of the set and, for ``frames.jsonl`` or a frame, the
    line (a frame's own line in ``frames.jsonl``); ``line=None`` asks only for the file."""

    file: str
    line: int | None = None

    def named_in(self, message: str, folder: Path) -> bool:
        path = str(folder / self.file)
        if self.line is None:
            return path in message
        if self.file == INDEX:
            return f"{path}:{self.line}:" in message
        return f"{path} ({INDEX} line {self.line})" in message


@dataclass(eq=False)
class Shot:
    """A frame a correct read serves: its camera, file and pixels."""

    camera: str
    file: str
    image: np.ndarray


@dataclass(eq=False)
class FrameSetCase:
    """A frame set to write: ``frames.jsonl``'s lines, the frames' bytes, ``devices.json``; and
    what reading it must give: ``expect`` is ``read`` (every frame of ``shots``, by line, served
    as it is there), ``fail`` (an error naming one of ``where``) or ``either``; ``refusal``, a
    message that is a right answer though it names no file (a move outside the set's limits, frames
    picked by a device no files.* device holds)."""

    ops: list[str]
    entries: list[Any]
    rows: list[bytes]
    frames: dict[str, bytes]
    header: dict[str, Any] | None
    shots: dict[int, Shot]
    devices_raw: bytes | None = None
    expect: str = "read"
    where: tuple[Where, ...] = ()
    refusal: str | None = None
    line_end: bytes = b"\n"
    last_end: bool = True
    """Whether the last line ends in a line end too (a torn last line may not)."""

    def __repr__(self) -> str:
        devices = self.devices_bytes()
        return (
            f"FrameSetCase(ops={self.ops!r}, expect={self.expect!r}, where={list(self.where)!r},\n"
            f"  index={self.index_bytes()[:2000]!r},\n  devices={devices if devices is None else devices[:600]!r},\n"
            f"  frame bytes={ {k: len(v) for k, v in self.frames.items()}!r})"
        )

    def _repr_pretty_(self, printer: Any, cycle: bool) -> None:  # what hypothesis prints of a falsifying case
        printer.text(repr(self))

    def index_bytes(self) -> bytes:
        text = self.line_end.join(self.rows)
        return text + self.line_end if self.last_end and self.rows else text

    def devices_bytes(self) -> bytes | None:
        if self.devices_raw is not None:
            return self.devices_raw
        return None if self.header is None else json.dumps(self.header, indent=2).encode()

    def write(self, folder: Path) -> None:
        folder.mkdir(parents=True)
        (folder / INDEX).write_bytes(self.index_bytes())
        header = self.devices_bytes()
        if header is not None:
            (folder / HEADER).write_bytes(header)
        for name, data in self.frames.items():
            (folder / name).write_bytes(data)

    def shot_lines(self, camera: str | None = None) -> list[int]:
        return sorted(n for n, s in self.shots.items() if camera is None or s.camera == camera)

    def dump(self, i: int, *, ascii_only: bool = True) -> None:
        """Write entry ``i`` again as its row."""
        self.rows[i] = json.dumps(self.entries[i], ensure_ascii=ascii_only).encode()


CAMERAS = ["cam_L", "cam_R", "microscope"]
FORMAT = "microalign.frames/1"


def _pixels(rng: np.random.Generator, size: tuple[int, int], dtype: str, channels: int = 1) -> np.ndarray:
    w, h = size
    top = 256 if dtype == "uint8" else 65536
    shape = (h, w) if channels == 1 else (h, w, channels)
    return rng.integers(0, top, shape).astype(dtype)


def encode(image: np.ndarray, ext: str = ".png") -> bytes:
    ok, data = cv2.imencode(ext, image)
    assert ok, ext
    return data.tobytes()


@st.composite
def valid_sets(draw: st.DrawFn) -> FrameSetCase:
    """One or two cameras, each with 2-4 frames of its own size and depth at distinct positions
    of its focus stage, maybe a platform and a manipulator held still; maybe a devices.json."""
    cameras = draw(st.lists(st.sampled_from(CAMERAS), min_size=1, max_size=2, unique=True))
    platform = draw(st.sampled_from([None, [0.5, -1.0]]))
    manipulator = draw(st.sampled_from([None, [10.0, 20.0, -5.0]]))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    ops = [f"cameras {cameras}"]
    blocks: list[list[tuple[str, dict[str, Any], np.ndarray]]] = []
    sizes: dict[str, tuple[int, int]] = {}
    stages: dict[str, list[float]] = {}
    for camera in cameras:
        size = (draw(st.integers(4, 24)), draw(st.integers(3, 18)))
        dtype = draw(st.sampled_from(["uint8", "uint16"]))
        z0, dz = draw(st.integers(-40, 40)), draw(st.sampled_from([0.5, 1.0, 2.5]))
        n = draw(st.integers(2, 4))
        sizes[camera] = size
        stage = f"focus_{camera}"
        stages[stage] = [z0 + i * dz for i in range(n)]
        block = []
        for z in stages[stage]:
            state: dict[str, Any] = {stage: z}
            if platform is not None:
                state["platform"] = list(platform)
            if manipulator is not None:
                state["manipulator"] = list(manipulator)
            block.append((camera, state, _pixels(rng, size, dtype)))
        blocks.append(block)
        ops.append(f"{camera}: {n} frames of {size[0]} x {size[1]} {dtype}")
    ordered = [shot for block in blocks for shot in block]
    if len(blocks) == 2 and draw(st.booleans()):  # the cameras' frames interleaved
        ordered = [s for pair in itertools.zip_longest(*blocks) for s in pair if s is not None]
        ops.append("interleaved")
    entries, rows, frames, shots = [], [], {}, {}
    for seq, (camera, state, image) in enumerate(ordered):
        name = f"{seq:06d}-{camera}.png"
        entry = {"seq": seq, "camera": camera, "file": name, "t_s": 1000.0 + seq, "state": state}
        entry["meta"] = {"camera": camera, "bit_depth": 8 if image.dtype == np.uint8 else 16}
        entries.append(entry)
        rows.append(json.dumps(entry).encode())
        frames[name] = encode(image)
        shots[seq + 1] = Shot(camera, name, image)
    header = None
    if draw(st.booleans()):
        devices: dict[str, Any] = {}
        for camera in cameras:
            devices[camera] = {"kind": "camera", "type": "sim.camera"}
            if draw(st.booleans()):
                devices[camera]["size_px"] = list(sizes[camera])
        for stage, zs in stages.items():
            devices[stage] = {
                "kind": "focus_stage",
                "limits": [zs[0] - 100.0, zs[-1] + 100.0],
                "initial": zs[0],
            }
        if platform is not None:
            devices["platform"] = {
                "kind": "platform",
                "limits": [[-30.0, 30.0], [-30.0, 30.0]],
                "initial": [0.0, 0.0],
                "stacking": "Rx.Ry",
            }
        if manipulator is not None:
            devices["manipulator"] = {
                "kind": "manipulator",
                "limits": [[-1e4, 1e4]] * 3,
                "initial": [0.0] * 3,
            }
        header = {"format": FORMAT, "run_id": "fuzz", "recipe": "fuzz", "devices": devices}
        ops.append("devices.json")
    return FrameSetCase(ops, entries, rows, frames, header, shots)


# ---------------------------------------------------------------------- mutations
_index = st.integers(0, 10**6)  # taken modulo the number of choices
BIG = "1" + "0" * 400  # a float overflows; Python's json still reads it
HUGE = "9" * 5000  # Python's json refuses it (int max str digits)


def _deep(n: int) -> str:
    return "[" * n + "]" * n


def _shot(draw: st.DrawFn, case: FrameSetCase) -> tuple[int, Shot]:
    lines = case.shot_lines()
    n = lines[draw(_index) % len(lines)]
    return n, case.shots[n]


def _fail_at(case: FrameSetCase, *where: Where) -> None:
    case.expect, case.where = "fail", where


def _frame_other(draw: st.DrawFn, case: FrameSetCase, what: str) -> None:
    n, shot = _shot(draw, case)
    h, w = shot.image.shape[:2]
    rng = np.random.default_rng(n)
    dtype = str(shot.image.dtype)
    if what == "size":
        size = draw(st.sampled_from([(w + 1, h), (w, h + 1), (h, w) if h != w else (w + 2, h), (1, 1)]))
        image = _pixels(rng, size, dtype)
        case.ops.append(f"{shot.file}: {size[0]} x {size[1]}")
    else:
        image = _pixels(rng, (w, h), "uint16" if dtype == "uint8" else "uint8")
        case.ops.append(f"{shot.file}: {image.dtype}")
    case.frames[shot.file] = encode(image)
    _fail_at(case, Where(shot.file, n))


def _frame_colour(draw: st.DrawFn, case: FrameSetCase) -> None:
    n, shot = _shot(draw, case)
    h, w = shot.image.shape[:2]
    channels = draw(st.sampled_from([3, 4]))
    colour = _pixels(np.random.default_rng(n), (w, h), str(shot.image.dtype), channels)
    case.frames[shot.file] = encode(colour)
    grey = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY if channels == 3 else cv2.COLOR_BGRA2GRAY)
    case.shots[n] = Shot(shot.camera, shot.file, grey)
    case.ops.append(f"{shot.file}: {channels} channels")


def _frame_format(draw: st.DrawFn, case: FrameSetCase) -> None:
    """The same pixels in another format OpenCV reads losslessly (the name keeps its .png), or
    as numbers no camera counts in (a float or signed TIFF, which OpenCV reads as such)."""
    n, shot = _shot(draw, case)
    if draw(st.integers(0, 3)):
        exts = [".tiff", ".pgm"] + ([".bmp"] if shot.image.dtype == np.uint8 else [])
        ext = draw(st.sampled_from(exts))
        case.frames[shot.file] = encode(shot.image, ext)
        case.ops.append(f"{shot.file}: as {ext}")
    else:
        dtype = draw(st.sampled_from(["float32", "float64", "int16", "int8", "int32"]))
        case.frames[shot.file] = encode(shot.image.astype(dtype), ".tiff")
        _fail_at(case, Where(shot.file, n))
        case.ops.append(f"{shot.file}: a TIFF of {dtype}")


def _frame_truncated(draw: st.DrawFn, case: FrameSetCase) -> None:
    n, shot = _shot(draw, case)
    data = case.frames[shot.file]
    cut = draw(
        st.sampled_from([0, 7, 8, 23, 24, 33, len(data) - 12, len(data) - 1]) | st.integers(0, len(data) - 1)
    )
    case.frames[shot.file] = data[:cut]
    case.expect, case.where = "either", (Where(shot.file, n),)
    case.ops.append(f"{shot.file}: truncated to {cut} of {len(data)} bytes")


GARBAGE = [
    b"",
    b"\n",
    b"hello, this is not an image\n",
    b"\x89PNG\r\n\x1a\n",
    b"\x89PNG\r\n\x1a\n" + b"\0" * 40,
    b"GIF89a\x01\x00\x01\x00",
    b"P5\n4 4\n255\n",
    b"P5\n30000 30000\n255\n" + b"\0" * 100,
    b"II*\x00" + b"\0" * 40,
    b"BM" + b"\xff" * 60,
    b'{"camera": "cam_L"}\n',
]


def _frame_garbage(draw: st.DrawFn, case: FrameSetCase) -> None:
    n, shot = _shot(draw, case)
    data = draw(st.sampled_from(GARBAGE) | st.binary(min_size=1, max_size=64))
    case.frames[shot.file] = data
    _fail_at(case, Where(shot.file, n))
    case.ops.append(f"{shot.file} := {data[:40]!r}")


def png_header(width: int, height: int, depth: int = 8, colour: int = 0) -> bytes:
    """A PNG that announces ``width x height`` pixels (its data: one short compressed row)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([depth, colour, 0, 0, 0])
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def _frame_bomb(draw: st.DrawFn, case: FrameSetCase) -> None:
    n, shot = _shot(draw, case)
    w, h = draw(
        st.sampled_from(
            [
                (20000, 20000),
                (2**31 - 1, 2**31 - 1),
                (2**32 - 1, 1),
                (64_000_001, 1),
                (8000, 8000),
                (0, 0),
                (1 << 20, 61),
            ]
        )
    )
    depth, colour = draw(st.sampled_from([(8, 0), (16, 0), (8, 2), (16, 6), (1, 0), (8, 3)]))
    case.frames[shot.file] = png_header(w, h, depth, colour)
    _fail_at(case, Where(shot.file, n))
    case.ops.append(
        f"{shot.file}: a PNG header announcing {w} x {h} pixels, depth {depth}, colour type {colour}"
    )


def _frame_missing(draw: st.DrawFn, case: FrameSetCase) -> None:
    n, shot = _shot(draw, case)
    del case.frames[shot.file]
    _fail_at(case, Where(shot.file, n))
    case.ops.append(f"{shot.file}: missing")


def _index_torn(draw: st.DrawFn, case: FrameSetCase) -> None:
    i = draw(_index) % len(case.rows)
    row = case.rows[i]
    cut = 1 + draw(_index) % (len(row) - 1)
    case.rows[i] = row[:cut]
    case.ops.append(f"{INDEX} line {i + 1} torn at byte {cut}")
    if i == len(case.rows) - 1 and draw(st.booleans()):  # a killed writer's: the set ends before it
        case.last_end = False
        del case.shots[i + 1]
        if not case.shots:
            _fail_at(case, Where(INDEX))
    else:  # a line end after it: not torn by a writer, broken
        _fail_at(case, Where(INDEX, i + 1))


NAN = math.nan
BAD_FIELDS: dict[str, list[Any]] = {
    "camera": [None, 1, "", [], {}, True, ["cam_L"]],
    "file": [
        None,
        "",
        "/etc/passwd",
        "../x.png",
        "sub/../../x.png",
        5,
        [],
        {"a": 1},
        "a\x00b.png",
        ".",
        "nope.png",
    ],
    "state": [
        "x",
        [],
        5,
        None,
        {"s": "high"},
        {"s": True},
        {"s": NAN},
        {"s": math.inf},
        {"s": []},
        {"s": [1, "a"]},
        {"s": {}},
    ],
    "seq": [1.5, "1", True, None, [], NAN],
    "t_s": ["0", True, None, [], {}, NAN, math.inf],
    "meta": [[], "x", 1, None, True],
}
ODD_FIELDS: dict[str, list[Any]] = {
    "seq": [10**200, -1, 0, 2**63],
    "t_s": [1e308, -5, 0, 10**20],
    "meta": [{}, {"bit_depth": 12}, {"x": json.loads(_deep(200))}, {"note": "\u202e\x1b[2J"}],
    "note": ["an extra key", None, [1, 2]],
}


def _index_field(draw: st.DrawFn, case: FrameSetCase) -> None:
    i = draw(_index) % len(case.entries)
    entry = case.entries[i]
    if draw(st.integers(0, 3)):
        key = draw(st.sampled_from(sorted(BAD_FIELDS)))
        value = copy.deepcopy(draw(st.sampled_from(BAD_FIELDS[key])))
        if key == "state" and isinstance(value, dict):
            value = {next(iter(entry["state"])): value["s"]} if "s" in value else value
        if value == "nope.png":
            _fail_at(case, Where(value, i + 1))
        else:
            _fail_at(case, Where(INDEX, i + 1))
    else:
        key = draw(st.sampled_from(sorted(ODD_FIELDS)))
        value = copy.deepcopy(draw(st.sampled_from(ODD_FIELDS[key])))
    entry[key] = value
    case.dump(i)
    case.ops.append(f"{INDEX} line {i + 1}: {key} := {value!r:.80}")


def _index_raw(draw: st.DrawFn, case: FrameSetCase) -> None:
    """A line's JSON text itself: numbers no float holds, nesting, control bytes, extra text."""
    i = draw(_index) % len(case.entries)
    entry = case.entries[i]
    kind = draw(st.sampled_from(["number", "deep", "bytes", "extra"]))
    if kind == "number":
        key = draw(st.sampled_from(["seq", "t_s", "state", "meta"]))
        digits = draw(st.sampled_from([BIG, HUGE, "-" + BIG, BIG + ".5", "1e400"]))
        if key == "state":
            entry["state"][next(iter(entry["state"]))] = "@@"
        elif key == "meta":
            entry["meta"]["n"] = "@@"
        else:
            entry[key] = "@@"
        case.rows[i] = json.dumps(entry).encode().replace(b'"@@"', digits.encode())
        fine = (key == "meta" and digits != HUGE) or (key == "seq" and digits in (BIG, "-" + BIG))
        if fine:
            case.expect = "read"
        else:
            _fail_at(case, Where(INDEX, i + 1))
        case.ops.append(f"{INDEX} line {i + 1}: {key} := a number of {len(digits)} characters")
    elif kind == "deep":
        key = draw(st.sampled_from(["meta", "state", "camera", "note"]))
        depth = draw(st.sampled_from([50, 900, 5000, 100_000]))
        entry[key] = "@@"
        case.rows[i] = json.dumps(entry).encode().replace(b'"@@"', _deep(depth).encode())
        if key == "note" and depth <= 50:
            case.expect = "read"
        elif key in ("meta", "note"):
            case.expect, case.where = "either", (Where(INDEX, i + 1),)
        else:
            _fail_at(case, Where(INDEX, i + 1))
        case.ops.append(f"{INDEX} line {i + 1}: {key} := nested {depth} deep")
    elif kind == "bytes":
        raw = draw(st.sampled_from([b"\x00", b"\xff", b"\xc3", b"\t", b"\x1b", b"\x7f"]))
        row = case.rows[i]
        at = row.index(b'"camera": "') + len(b'"camera": "')
        case.rows[i] = row[:at] + raw + row[at:]
        case.expect, case.where = "either", (Where(INDEX, i + 1),)
        case.ops.append(f"{INDEX} line {i + 1}: {raw!r} in the camera's name")
    else:
        tail = draw(st.sampled_from([b" x", b"{}", b',"a":1}', b"]", b"\x00"]))
        case.rows[i] = case.rows[i] + tail
        _fail_at(case, Where(INDEX, i + 1))
        case.ops.append(f"{INDEX} line {i + 1}: {tail!r} after the object")


ODD_NAMES = [
    "cam\u2028L",
    "cam\u0085L",
    "cam\u2029L",
    "cam\x7fL",
    "cam é",
    "\ufeffcam",
    "c" * 300,
    "1",
    "a b/c",
]


def _index_layout(draw: st.DrawFn, case: FrameSetCase) -> None:
    """Valid sets written otherwise: other line ends, blank lines, a camera's name JSON may
    hold raw (a line separator inside a string does not end the line)."""
    kind = draw(st.sampled_from(["line-ends", "blank", "name", "bom"]))
    if kind == "line-ends":
        case.line_end = draw(st.sampled_from([b"\r\n", b"\r"]))
        case.ops.append(f"lines end in {case.line_end!r}")
    elif kind == "blank":
        at = draw(_index) % (len(case.rows) + 1)
        blank = draw(st.sampled_from([b"", b"   ", b"\t"]))
        case.rows.insert(at, blank)
        case.entries.insert(at, None)
        case.shots = {n + (n > at): s for n, s in case.shots.items()}
        case.ops.append(f"a blank line {blank!r} before line {at + 1}")
    elif kind == "name":
        old = case.shots[case.shot_lines()[0]].camera
        new = draw(st.sampled_from(ODD_NAMES))
        if new in {s.camera for s in case.shots.values()}:
            return
        for i, entry in enumerate(case.entries):
            if entry is not None and entry["camera"] == old:
                entry["camera"] = new
                case.dump(i, ascii_only=False)
        case.shots = {
            n: Shot(new if s.camera == old else s.camera, s.file, s.image) for n, s in case.shots.items()
        }
        if case.header is not None and old in case.header["devices"]:
            case.header["devices"][new] = case.header["devices"].pop(old)
        case.ops.append(f"camera {old!r} named {new!r}, written raw")
    else:
        case.rows[0] = "\ufeff".encode() + case.rows[0]
        case.ops.append(f"{INDEX} starts with a byte order mark")


RAW_HEADERS: list[tuple[bytes, str]] = [
    (b"", "fail"),
    (b"{", "fail"),
    (b"not json", "fail"),
    (b"[]", "fail"),
    (b"5", "fail"),
    (b'"devices"', "fail"),
    (b"null", "fail"),
    (b"{}", "read"),
    (b'{"devices": {}}', "read"),
    (b'{"format": "other/9"}', "read"),
    (b'{"devices": []}', "fail"),
    (b'{"devices": null}', "fail"),
    (b'{"devices": "cam"}', "fail"),
    (_deep(100_000).encode(), "fail"),
    (b'{"devices": {"d": ' + _deep(5000).encode() + b"}}", "fail"),
    (b'{"devices": {"d": {"initial": ' + HUGE.encode() + b"}}}", "fail"),
    (b'{"devices": {"d": {"x": 1}}}\n{"devices": {}}', "fail"),
    ("\ufeff{}".encode(), "read"),
    ('{"devices": {}}'.encode("utf-16"), "fail"),
    (b'{"devices": {"d": {"kind": "focus_stage", "initial": NaN, "limits": [-Infinity, Infinity]}}}', "fail"),
]


def _devices_raw(draw: st.DrawFn, case: FrameSetCase) -> None:
    data, expect = draw(st.sampled_from(RAW_HEADERS))
    case.devices_raw = data
    case.expect, case.where = expect, (Where(HEADER),)
    case.ops.append(f"{HEADER} := {data[:60]!r}")


BAD_DESCRIPTIONS: dict[str, list[Any]] = {
    "size_px": [
        "big",
        [-5, 3.5],
        [0, 1],
        [1, 2, 3],
        [],
        [True, 1],
        [10**30, 1],
        [1.0, 2.0],
        {"w": 1},
        [[1, 2]],
        [100_001, 1],
    ],
    "limits": [
        "abc",
        [[[1]]],
        [10, -10],
        [1, 1],
        [NAN, 1],
        ["a", "b"],
        [],
        [[]],
        {},
        [1],
        [1, 2, 3],
        [None, 1],
        [-math.inf, 0],
    ],
    "stacking": ["Rz", 5, [], {"a": 1}, "rx.ry"],
    "kind": [[1], {"a": 1}, 5, True, ["camera"]],
}


def _devices_field(draw: st.DrawFn, case: FrameSetCase) -> None:
    if case.header is None:
        _devices_raw(draw, case)
        return
    devices = case.header["devices"]
    names = sorted(devices)
    name = names[draw(_index) % len(names)]
    entry = devices[name]
    kind = draw(
        st.sampled_from(
            ["bad", "bad", "bad", "entry", "big", "shape", "kind", "size", "initial", "extra", "narrow"]
        )
    )
    header = Where(HEADER)
    if kind == "bad":
        key = draw(st.sampled_from(sorted(BAD_DESCRIPTIONS)))
        value = copy.deepcopy(draw(st.sampled_from(BAD_DESCRIPTIONS[key])))
        entry[key] = value
        _fail_at(case, header)
        case.ops.append(f"{HEADER}: {name}.{key} := {value!r}")
    elif kind == "entry":
        devices[name] = value = draw(st.sampled_from([5, [], "x", None, True, [1, 2]]))
        _fail_at(case, header)
        case.ops.append(f"{HEADER}: {name} := {value!r}")
    elif kind == "big":
        key = draw(st.sampled_from(["limits", "size_px", "initial"]))
        entry[key] = "@@"
        digits = draw(st.sampled_from([BIG, "-" + BIG, "1e400"]))
        text = json.dumps(case.header).replace(
            '"@@"', f"[{digits}, {digits}]" if key != "initial" else digits
        )
        case.devices_raw = text.encode()
        case.expect, case.where = ("either" if key == "initial" else "fail"), (header,)
        case.ops.append(f"{HEADER}: {name}.{key} holds a number of {len(digits)} characters")
    elif kind == "shape":  # limits of another device kind's shape
        value = draw(st.sampled_from([[-1e4, 1e4], [[-1e4, 1e4]] * 2, [[-1e4, 1e4]] * 3, [[-1e4, 1e4]] * 4]))
        entry["limits"] = value
        moving = {"focus_stage": 1, "platform": 2, "manipulator": 3}.get(entry.get("kind"))
        fits = moving is not None and (value == [-1e4, 1e4] if moving == 1 else len(value) == moving)
        if not fits and moving is not None:
            _fail_at(case, header)
        case.ops.append(f"{HEADER}: {name}.limits := {value!r}")
    elif kind == "kind":
        _devices_kind(draw, case)
    elif kind == "size" and entry.get("kind") == "camera":
        camera_lines = case.shot_lines(name)
        w, h = case.shots[camera_lines[0]].image.shape[1::-1]
        entry["size_px"] = value = draw(
            st.sampled_from([[w + 1, h], [w, h + 1], [h, w] if h != w else [1, 1]])
        )
        _fail_at(case, Where(case.shots[camera_lines[0]].file, camera_lines[0]))
        case.ops.append(f"{HEADER}: {name}.size_px := {value!r}")
    elif kind == "initial":
        entry["initial"] = value = draw(
            st.sampled_from(["x", [1, 2], NAN, [[1]], None, 10**30, [1, 2, 3], {}])
        )
        case.expect, case.where = "either", (header,)
        case.ops.append(f"{HEADER}: {name}.initial := {value!r}")
    elif kind == "extra":
        key, value = draw(st.sampled_from([("colour", "red"), ("x", json.loads(_deep(200))), ("note", None)]))
        entry[key] = value
        case.ops.append(f"{HEADER}: {name}.{key} := {value!r:.40}")
    elif kind == "narrow" and entry.get("kind") == "focus_stage":
        entry["limits"] = [1e6, 1e6 + 1]  # no frame was recorded there
        case.expect, case.where, case.refusal = "either", (header,), r"is outside \[1e\+06, 1e\+06\]"
        case.ops.append(f"{HEADER}: {name}.limits := [1e6, 1e6 + 1]")


def _devices_kind(draw: st.DrawFn, case: FrameSetCase) -> None:
    """A device's ``kind`` another: the frames contradict it (a camera's frames, a stage's
    numbers), or it is one no files.* device plays (ignored)."""
    if case.header is None:
        case.header = {"format": FORMAT, "devices": {}}
    names = sorted(
        {s.camera for s in case.shots.values()} | {k for e in case.entries if e for k in e["state"]}
    )
    name = names[draw(_index) % len(names)]
    entry = case.header["devices"].setdefault(name, {})
    value = draw(st.sampled_from(["camera", "focus_stage", "platform", "manipulator", "light", "", "bench"]))
    if value == entry.get("kind"):
        return
    entry["kind"] = value
    cameras = {s.camera for s in case.shots.values()}
    states = {k: v for e in case.entries if e for k, v in e["state"].items()}
    shape = {"focus_stage": 0, "platform": 2, "manipulator": 3}
    if (name in cameras and value in shape) or (name in states and value == "camera"):
        _fail_at(case, Where(HEADER))
    elif (
        name in states
        and value in shape
        and shape[value] != (len(states[name]) if isinstance(states[name], list) else 0)
    ):
        _fail_at(case, Where(HEADER))
    case.ops.append(f"{HEADER}: {name}.kind := {value!r}")


def _state_shape(draw: st.DrawFn, case: FrameSetCase) -> None:
    """A device read as a number in one frame and a list in another, or of a shape no files.*
    device has (four numbers: held by none, so the frames are not picked by it)."""
    i = draw(_index) % len(case.entries)
    entry = case.entries[i]
    kind = draw(st.sampled_from(["shape", "four", "four-varying"]))
    if kind == "shape":
        key = sorted(entry["state"])[draw(_index) % len(entry["state"])]
        old = entry["state"][key]
        entry["state"][key] = value = [old, old] if not isinstance(old, list) else old[0]
        case.dump(i)
        _fail_at(case, Where(INDEX))  # whichever line comes second
        case.ops.append(f"{INDEX} line {i + 1}: state.{key} := {value!r}")
    else:
        for j, e in enumerate(case.entries):
            if e is not None and e["camera"] == entry["camera"]:
                e["state"]["odd"] = [1.0, 2.0, 3.0, float(j if kind == "four-varying" else 4)]
                case.dump(j)
        if kind == "four-varying" and len(case.shot_lines(entry["camera"])) > 1:
            case.expect, case.refusal = (
                "either",
                "were recorded at varying positions of odd, which no files.. device",
            )
        case.ops.append(
            f"{entry['camera']}'s frames: state.odd := four numbers{', varying' if kind == 'four-varying' else ''}"
        )


MUTATIONS: list[Callable[[st.DrawFn, FrameSetCase], None]] = [
    lambda draw, case: _frame_other(draw, case, "size"),
    lambda draw, case: _frame_other(draw, case, "depth"),
    _frame_colour,
    _frame_format,
    _frame_truncated,
    _frame_garbage,
    _frame_bomb,
    _frame_missing,
    _index_torn,
    _index_field,
    _index_field,
    _index_raw,
    _index_raw,
    _index_layout,
    _state_shape,
    _devices_raw,
    _devices_kind,
    _devices_field,
    _devices_field,
    _devices_field,
]


@st.composite
def mutated_sets(draw: st.DrawFn) -> FrameSetCase:
    case = draw(valid_sets())
    if draw(st.integers(0, 9)):  # one in ten stays valid
        draw(st.sampled_from(MUTATIONS))(draw, case)
    return case


# ---------------------------------------------------------------------- reading a set
KINDS = {
    "files.frames": FrameSet,
    "files.camera": FilesCamera,
    "files.focus_stage": FilesFocusStage,
    "files.platform": FilesPlatform,
    "files.manipulator": FilesManipulator,
}


def _move(device: object, value: Any) -> None:
    """Hold a device where a frame's state says it was (a shape that does not fit: left)."""
    if isinstance(device, FilesFocusStage) and isinstance(value, int | float):
        device.move_to(float(value))
    elif isinstance(device, FilesPlatform) and isinstance(value, list) and len(value) == 2:
        device.rotate_to((float(value[0]), float(value[1])))
    elif isinstance(device, FilesManipulator) and isinstance(value, list) and len(value) == 3:
        device.move_to((float(value[0]), float(value[1]), float(value[2])))


def replay(folder: Path) -> dict[int, tuple[str, np.ndarray]]:
    """What ``replay --reexecute`` does with a set, in process: the devices it names, each
    camera's frames grabbed in order with every device held where that frame was recorded;
    what was served, by ``frames.jsonl`` line."""
    described = replay_devices(folder)
    devices: dict[str, object] = {}
    clock = FakeClock()
    for name, spec in described.items():
        cls: Any = KINDS[spec["use"]]
        devices[name] = cls(
            cls.device_type.params(**spec.get("with", {})), DeviceContext(name, devices, clock, folder)
        )
    frame_set = devices["replay_frames"]
    assert isinstance(frame_set, FrameSet)
    served: dict[int, tuple[str, np.ndarray]] = {}
    for camera in devices.values():
        if not isinstance(camera, FilesCamera):
            continue
        camera.image_size_px()
        for entry in [e for e in frame_set.entries if e.camera == camera.camera]:
            for key, value in entry.state.items():
                _move(devices.get(key), value)
            frame = camera.grab()
            served[entry.line] = (str(frame.meta["frame_file"]), frame.image)
    frame_set.report()
    return served


@pytest.fixture(scope="module")
def sets_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz-framesets")


_folders = itertools.count()


def check_case(test: str, case: FrameSetCase, workdir: Path) -> str:
    """Write ``case``, read it, hold the property; count the outcome."""
    folder = workdir / f"set{next(_folders)}"
    case.write(folder)
    try:
        with within(TIMEOUT_S):
            served = replay(folder)
    except MicroalignError as exc:
        message = str(exc)
        if case.refusal is not None and re.search(case.refusal, message):
            kind = "refused as it should"
        else:
            named = any(w.named_in(message, folder) for w in case.where)
            if case.expect == "read" or not named or "Traceback" in message:
                TALLY.record(test, "BUG unlocated" if case.expect != "read" else "BUG refused a valid set")
                raise AssertionError(
                    f"{type(exc).__name__}: {message}\n(expected {case.expect}, naming one of {case.where})"
                ) from exc
            kind = "located error"
    except BaseException as exc:
        TALLY.record(test, f"BUG {type(exc).__name__}")
        raise
    else:
        try:
            assert case.expect != "fail", f"read, but expected an error naming one of {case.where}"
            assert sorted(served) == case.shot_lines(), (
                f"served lines {sorted(served)}, not {case.shot_lines()}"
            )
            for n, (name, image) in served.items():
                shot = case.shots[n]
                assert name == shot.file, f"line {n}: served {name}, not {shot.file}"
                assert image.dtype == shot.image.dtype and np.array_equal(image, shot.image), (
                    f"line {n}: {shot.file} served {image.dtype} {image.shape}, not as written "
                    f"({shot.image.dtype} {shot.image.shape})"
                )
        except AssertionError:
            TALLY.record(test, "BUG served wrongly")
            raise
        kind = "read"
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    TALLY.record(test, kind)
    return kind


@settings(max_examples=3 * EXAMPLES)
@given(case=mutated_sets())
def test_mutated_frame_sets_read_or_fail_located(case: FrameSetCase, sets_dir: Path) -> None:
    check_case("test_mutated_frame_sets_read_or_fail_located", case, sets_dir)


# ---------------------------------------------------------------------- the CLI on a few
RECIPE_ON_A_SET = "name: on_a_set\nsteps:\n{steps}"


def test_replay_cli_on_mutated_sets(tmp_path: Path) -> None:
    """``microalign replay SET --reexecute`` on two mutants, one process each: a bad line of
    ``frames.jsonl`` (refused as the set opens, as a bad ``devices.json`` is) and a bad first
    frame of a camera (refused at its grab: the recipe grabs once from each camera). No
    traceback, no internal error; the message names the file."""
    cases = [c for c in sample(mutated_sets(), 200) if c.expect == "fail"]

    def first_frame(case: FrameSetCase) -> bool:  # bad alone, not only beside the others
        lines = {min(case.shot_lines(camera)) for camera in {s.camera for s in case.shots.values()}}
        alone = not re.search(r": (\d+ x \d+|uint\d+)$", case.ops[-1])
        return alone and any(w.file.endswith(".png") and w.line in lines for w in case.where)

    chosen = [
        next(c for c in cases if any(w.file == INDEX for w in c.where)),
        next(c for c in cases if first_frame(c)),
    ]
    for i, case in enumerate(chosen):
        folder = tmp_path / f"set{i}"
        case.write(folder)
        cameras = sorted({s.camera for s in case.shots.values()})
        steps = "".join(
            f"  - {{id: g{j}, use: grab, with: {{camera: {json.dumps(c)}}}}}\n" for j, c in enumerate(cameras)
        )
        recipe = tmp_path / f"r{i}.yaml"
        recipe.write_text(RECIPE_ON_A_SET.format(steps=steps))
        out = run_cli(
            "replay",
            str(folder),
            "--reexecute",
            "--recipe",
            str(recipe),
            "--logs",
            str(tmp_path / "logs"),
            "--json",
            timeout=60,
        )
        TALLY.record("test_replay_cli_on_mutated_sets", "inputs given to replay --reexecute")
        shown = out.stdout + out.stderr
        assert "Traceback" not in shown and "internal error" not in shown, f"{case!r}\n{shown}"
        assert out.returncode in (1, 2), f"{case!r}\n{shown}"
        assert any(str(folder / w.file) in shown for w in case.where), f"{case!r}\n{shown}"


# ---------------------------------------------------------------------- special files
SPECIALS = [
    "fifo",
    "dev-zero",
    "dev-urandom",
    "dev-null",
    "directory",
    "socket",
    "symlink-loop",
    "unreadable",
    "over-cap",
]
READERS = ["recipe", "calibration", INDEX, HEADER, "frame"]
SAYS = {
    "fifo": r"is a FIFO \(named pipe\), not a regular file",
    "dev-zero": r"is a character device, not a regular file",
    "dev-urandom": r"is a character device, not a regular file",
    "dev-null": r"is a character device, not a regular file",
    "directory": r"[Ii]s a directory",
    "socket": r"is a socket, not a regular file",
    "symlink-loop": r"Too many levels of symbolic links",
    "unreadable": r"Permission denied",
    "over-cap": r"file is \d+\+? bytes, over the \d+ byte limit",
}
"""What the refusal of each special file says."""
CHECKED = r"is not a regular file \(a directory, a FIFO or a device\)"
"""What the recipe's check says of a ``calibration:`` that is not a regular file."""
SPARSE = 1 << 40
"""An over-cap file's size: sparse, a terabyte that takes no space; read whole, it never ends."""


@contextmanager
def special_file(kind: str, path: Path) -> Iterator[None]:
    """Put a special file of ``kind`` at ``path`` for the block (the unreadable one is made
    unreadable for root too: opening it raises EACCES)."""
    with pytest.MonkeyPatch.context() as mp:
        if kind == "fifo":
            os.mkfifo(path)
        elif kind.startswith("dev-"):
            path.symlink_to("/dev/" + kind.removeprefix("dev-"))
        elif kind == "directory":
            path.mkdir()
        elif kind == "socket":
            mp.chdir(path.parent)  # a socket's path is at most 108 bytes: bind the name alone
            with socket.socket(socket.AF_UNIX) as sock:
                sock.bind(path.name)
            mp.undo()
        elif kind == "symlink-loop":
            path.symlink_to(path.name + ".loop")
            path.with_name(path.name + ".loop").symlink_to(path.name)
        elif kind == "unreadable":
            path.write_text("format: secret\n")
            path.chmod(0)
            real_open, target = os.open, os.path.realpath(path)

            def refusing_open(file: Any, flags: int, *args: Any, **kwargs: Any) -> int:
                if os.path.realpath(file) == target:
                    raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fspath(file))
                return real_open(file, flags, *args, **kwargs)

            mp.setattr(os, "open", refusing_open)
        elif kind == "over-cap":
            with open(path, "wb") as f:
                f.truncate(SPARSE)
        else:
            raise ValueError(kind)
        yield


CALIBRATED = (
    "name: calibrated\ncalibration: ./cal.yaml\nsteps:\n  - {id: hi, use: message, with: {text: hi}}\n"
)


def _base_set(folder: Path) -> None:
    folder.mkdir()
    lines = []
    for i in range(2):
        cv2.imwrite(str(folder / f"f{i}.png"), np.full((6, 8), 40 * i, np.uint8))
        lines.append(json.dumps({"camera": "cam", "file": f"f{i}.png", "state": {"stage": float(i)}}))
    (folder / INDEX).write_text("\n".join(lines) + "\n")
    (folder / HEADER).write_text(json.dumps({"devices": {"stage": {"kind": "focus_stage", "initial": 0.0}}}))


def _read_through(reader: str, tmp_path: Path, plugins: Any) -> tuple[Path, Callable[[], object], list[str]]:
    """The path ``reader`` reads in a fresh setting, the call that reads it, and what its
    refusal may say instead of the kind's own words (then naming the recipe's line)."""
    if reader == "recipe":
        path = tmp_path / "recipe.yaml"
        return path, lambda: load_recipe(path, plugins.registry), []
    if reader == "calibration":
        (tmp_path / "recipe.yaml").write_text(CALIBRATED)
        path = tmp_path / "cal.yaml"

        def validate() -> object:  # what `validate` and `run` do: check the recipe, then its file
            compiled = load_recipe(tmp_path / "recipe.yaml", plugins.registry)
            assert compiled.calibration is not None
            plugins.pm.hook.microalign_check_calibration(path=compiled.calibration)
            return compiled

        return path, validate, [CHECKED]
    folder = tmp_path / "set"
    _base_set(folder)
    path = folder / ("f1.png" if reader == "frame" else reader)
    path.unlink()
    return path, lambda: replay(folder), []


def _via(path: Path, via: str) -> Path:
    """Where the special file is put: ``path`` itself, or a file ``path`` links to."""
    if via == "direct":
        return path
    target = path.with_name("elsewhere-" + path.name)
    path.symlink_to(target.name)
    return target


@pytest.mark.parametrize("via", ["direct", "symlink"])
@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("kind", SPECIALS)
def test_a_special_file_wherever_a_file_is_read_is_refused_at_once(
    kind: str, reader: str, via: str, tmp_path: Path, plugins: Any, request: pytest.FixtureRequest
) -> None:
    test = "test_a_special_file_wherever_a_file_is_read_is_refused_at_once"
    path, read, also = _read_through(reader, tmp_path, plugins)
    target = _via(path, via)
    names = [path, target]  # the path given, or the file it leads to
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(files, "MAX_FRAME_BYTES", 1 << 20)  # the frames' 256 MiB cap, small: read faster
        with special_file(kind, target), within(TIMEOUT_S):
            if reader == "calibration":  # read alone too, as `analyze --calibration` and the steps do
                _refused(test, lambda: load_calibration(path), names, kind, [])
                names.append(tmp_path / "recipe.yaml")  # the recipe's check names its `calibration:`
            _refused(test, read, names, kind, also)


def _refused(test: str, read: Callable[[], object], names: list[Path], kind: str, also: list[str]) -> None:
    try:
        read()
    except MicroalignError as exc:
        message = str(exc)
        says = [SAYS[kind], *also]
        if not any(str(p) in message for p in names) or not any(re.search(s, message) for s in says):
            TALLY.record(test, "BUG unlocated")
            raise AssertionError(
                f"{type(exc).__name__}: {message!r}: names none of {names} or says none of {says}"
            ) from exc
        if isinstance(exc, RecipeError):
            assert all(p.line >= 1 and p.col >= 1 for p in exc.problems)
    except BaseException as exc:
        TALLY.record(test, f"BUG {type(exc).__name__}")
        raise
    else:
        TALLY.record(test, "BUG read")
        raise AssertionError(f"read {names[-1]}, a special file ({kind})")
    TALLY.record(test, "refused")


# ---------------------------------------------------------------------- what fuzzing found
@dataclass(frozen=True)
class Found:
    """A case, minimised, that broke the property when fuzzing found it: built on a fixed valid
    set and checked the same way on every run."""

    id: str
    mutate: Callable[[FrameSetCase], None]
    was: str


def _fixed_set() -> FrameSetCase:
    """One camera, three 8 x 6 uint8 frames at stage 0, 1, 2; a devices.json."""
    rng = np.random.default_rng(0)
    entries, rows, frames, shots = [], [], {}, {}
    for i in range(3):
        image = _pixels(rng, (8, 6), "uint8")
        name = f"{i:06d}-cam.png"
        entry = {"seq": i, "camera": "cam", "file": name, "t_s": float(i), "state": {"stage": float(i)}}
        entries.append(entry)
        rows.append(json.dumps(entry).encode())
        frames[name] = encode(image)
        shots[i + 1] = Shot("cam", name, image)
    header = {
        "format": FORMAT,
        "devices": {"cam": {"kind": "camera"}, "stage": {"kind": "focus_stage", "limits": [-10.0, 10.0]}},
    }
    return FrameSetCase(["fixed"], entries, rows, frames, header, shots)


def _set(case: FrameSetCase, i: int, key: str, raw: str) -> None:
    case.entries[i][key] = "@@"
    case.rows[i] = json.dumps(case.entries[i]).encode().replace(b'"@@"', raw.encode())


def _found_frame(data: bytes) -> Callable[[FrameSetCase], None]:
    def mutate(case: FrameSetCase) -> None:
        case.frames["000001-cam.png"] = data
        _fail_at(case, Where("000001-cam.png", 2))

    return mutate


def _found_index(i: int, key: str, raw: str) -> Callable[[FrameSetCase], None]:
    def mutate(case: FrameSetCase) -> None:
        _set(case, i, key, raw)
        _fail_at(case, Where(INDEX, i + 1))

    return mutate


def _found_header(device: str, key: str, raw: str, expect: str = "fail") -> Callable[[FrameSetCase], None]:
    def mutate(case: FrameSetCase) -> None:
        assert case.header is not None
        case.header["devices"].setdefault(device, {})[key] = "@@"
        case.devices_raw = json.dumps(case.header).replace('"@@"', raw).encode()
        case.expect, case.where = expect, (Where(HEADER),)

    return mutate


def _found_name(case: FrameSetCase) -> None:
    for i in range(len(case.entries)):
        case.entries[i]["camera"] = "cam\u2028L"
        case.dump(i, ascii_only=False)
    case.shots = {n: Shot("cam\u2028L", s.file, s.image) for n, s in case.shots.items()}
    assert case.header is not None
    case.header["devices"]["cam\u2028L"] = case.header["devices"].pop("cam")


def _found(
    mutate: Callable[[FrameSetCase], None], expect: str, *where: Where
) -> Callable[[FrameSetCase], None]:
    def apply(case: FrameSetCase) -> None:
        mutate(case)
        case.expect, case.where = expect, where

    return apply


def _header_set(device: str, key: str, value: Any) -> Callable[[FrameSetCase], None]:
    def mutate(case: FrameSetCase) -> None:
        assert case.header is not None
        case.header["devices"].setdefault(device, {})[key] = value

    return mutate


def _state_raw(case: FrameSetCase) -> None:
    case.entries[1]["state"]["stage"] = "@@"
    case.rows[1] = json.dumps(case.entries[1]).encode().replace(b'"@@"', BIG.encode())


def _row(i: int, key: str, value: Any) -> Callable[[FrameSetCase], None]:
    def mutate(case: FrameSetCase) -> None:
        case.entries[i][key] = value
        case.dump(i)

    return mutate


def _other_size(case: FrameSetCase) -> None:
    case.frames["000000-cam.png"] = encode(np.zeros((6, 9), np.uint8))


def _shape_change(case: FrameSetCase) -> None:
    case.entries[1]["state"]["stage"] = [1.0, 1.0]
    case.dump(1)


def _float_frames(case: FrameSetCase) -> None:
    for shot in case.shots.values():
        case.frames[shot.file] = encode(shot.image.astype("float32"), ".tiff")


def _deep_header(case: FrameSetCase) -> None:
    case.devices_raw = _deep(100_000).encode()


def _text_after(case: FrameSetCase) -> None:
    case.rows[-1] += b" x"


LINE_2, LINE_3, IN_HEADER = Where(INDEX, 2), Where(INDEX, 3), Where(HEADER)
FOUND = [
    Found(
        "empty-frame",
        _found_frame(b""),
        "cv2.error (OpenCV asserts on an empty buffer) from FilesCamera._read",
    ),
    Found(
        "t_s-of-401-digits", _found_index(1, "t_s", BIG), "OverflowError from float(t_s) in read_frame_set"
    ),
    Found(
        "state-of-401-digits",
        _found(_state_raw, "fail", LINE_2),
        "OverflowError from math.isfinite in _number_or_vector",
    ),
    Found(
        "seq-of-5000-digits",
        _found_index(1, "seq", HUGE),
        "ValueError (int max str digits) escaped json.loads",
    ),
    Found(
        "meta-nested-100000-deep", _found_index(1, "meta", _deep(100_000)), "RecursionError from json.loads"
    ),
    Found(
        "file-name-with-nul",
        _found(_row(1, "file", "a\x00b.png"), "fail", LINE_2),
        "ValueError (embedded null byte) from read_limited",
    ),
    Found(
        "file-name-dot",
        _found(_row(1, "file", "."), "fail", LINE_2),
        "the set's folder read as its frame: 'cannot be read: is a directory', naming the folder",
    ),
    Found(
        "t_s-infinite",
        _found(_row(1, "t_s", math.inf), "fail", LINE_2),
        "accepted: a frame's time infinite (or NaN), kept as such in the new record's frames.jsonl",
    ),
    Found(
        "initial-of-401-digits",
        _found_header("stage", "initial", BIG, "read"),
        "OverflowError from math.isfinite in FrameSet.initial",
    ),
    Found(
        "limits-of-401-digits",
        _found_header("stage", "limits", f"[-{BIG}, {BIG}]"),
        "OverflowError from math.isfinite in _check_description",
    ),
    Found(
        "devices-json-nested-100000-deep",
        _found(_deep_header, "fail", IN_HEADER),
        "RecursionError from json.loads",
    ),
    Found(
        "kind-a-list",
        _found(_header_set("stage", "kind", ["camera"]), "fail", IN_HEADER),
        "TypeError (unhashable type: 'list') from replay_devices",
    ),
    Found(
        "a-platforms-limits-on-a-focus-stage",
        _found(_header_set("stage", "limits", [[-10.0, 10.0], [-10.0, 10.0]]), "fail", IN_HEADER),
        "TypeError (float() of a list) from FilesFocusStage.limits_um at the first move",
    ),
    Found(
        "kind-contradicting-the-states",
        _found(_header_set("stage", "kind", "platform"), "fail", IN_HEADER),
        "every grab served the camera's first frame: a number's distance to a platform's angles is infinite",
    ),
    Found(
        "a-camera-said-to-be-a-focus-stage",
        _found(_header_set("cam", "kind", "focus_stage"), "fail", IN_HEADER),
        "the camera replayed as a focus stage: no frame of it could be grabbed",
    ),
    Found(
        "a-number-then-a-list",
        _found(_shape_change, "fail", LINE_2),
        "every grab served the camera's first frame: a number's distance to a list is infinite",
    ),
    Found(
        "camera-named-with-a-line-separator",
        _found(_found_name, "read"),
        "a valid set refused ('not JSON'): str.splitlines ends a line at U+2028 inside a JSON string",
    ),
    Found(
        "text-after-the-last-line",
        _found(_text_after, "fail", LINE_3),
        "the last frame dropped without a word, taken for a torn line",
    ),
    Found(
        "frames-of-float32",
        _found(_float_frames, "fail", Where("000000-cam.png", 1)),
        "served as float32 (a camera's frames all TIFFs of floats): no 8 or 16-bit counts",
    ),
    Found(
        "first-frame-of-another-size",
        _found(_other_size, "fail", Where("000000-cam.png", 1)),
        "refused naming only the second frame, which is like every other",
    ),
]


@pytest.mark.parametrize("case", FOUND, ids=[c.id for c in FOUND])
def test_what_fuzzing_found(case: Found, sets_dir: Path) -> None:
    built = _fixed_set()
    built.ops.append(case.was)
    case.mutate(built)
    check_case("test_what_fuzzing_found", built, sets_dir)


def test_the_fixed_set_reads(sets_dir: Path) -> None:
    assert check_case("test_the_fixed_set_reads", _fixed_set(), sets_dir) == "read"
