"""The Rerun recorder: an observer plugin writing every recorded run to ``<run_dir>/run.rrd``.

The only module importing rerun, and only when a recorded run starts (``import rerun`` takes
0.6 s, which ``microalign --help`` must not pay). Image points are ``(u, v)`` px (u right,
v down, origin top-left); 3-D is the manipulator frame M (z up). Entities:

- ``/cams/<camera>/image``: lossless ``Image``, or JPEG ``EncodedImage`` when ``image_codec`` is
  ``"jpeg"``; component ``meta``: the frame's meta as JSON. Overlays at ``.../image/<label>``:
  ``Points2D``; circles as ``Ellipses2D``; ellipses as a closed ``LineStrips2D`` polygon (0.41's
  ``Ellipses2D`` cannot rotate; one archetype per label keeps stale shapes away); lines.
- ``/world`` (``RIGHT_HAND_Z_UP``): vectors as ``Arrows3D`` at ``/world/<name>``, camera frusta
  at ``/world/cams/<camera>`` (:func:`_camera_frame`).
- ``/angles/<name>`` (unit ``deg``), ``/scalars/<name>``: ``Scalars``. ``/log``: ``TextLog``
  lines: run and step start and end (status, duration in s, outputs as JSON), step texts.

Timelines: ``step`` (``StepInfo.seq``) and ``wall_time`` (the machine's clock at the event; the
engine's may be fake; Rerun's ``log_time`` is off). Flushed after every step (a SIGKILL loses no
finished step), closed at ``run_finished``. Live viewers are extra sinks: skipped when out of
reach, ignored when they go away, with a warning in ``/log``. A value that cannot be drawn
becomes a warning in ``/log``. The one failure a hook raises is the file's own
(:class:`RecordingUnfinished`, an OSError naming ``run.rrd``): a flush of the file that fails or
times out, or a close that does not finish within ``CLOSE_TIMEOUT_S`` (Rerun joins its file
writer, which never returns while a write is stuck). The recording stops there, the process
still ends, and the engine stops a run whose disk is full.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import socket
import sys
import threading
import time
import urllib.parse
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from microalign.engine import RECORDING
from microalign.engine import values as v
from microalign.engine.hookspecs import hookimpl
from microalign.plugins.recorder.options import RecorderOptions

if TYPE_CHECKING:
    from types import ModuleType

    import numpy as np
    import rerun as rr
    from numpy.typing import NDArray
    from rerun import RecordingStream

    from microalign.engine import ControlEvent, RepairedFile, RunInfo, StepInfo, StepResult

RRD_NAME = RECORDING
JPEG_QUALITY = 80  # 4-12x smaller than lossless on microscope frames (measured)
FRUSTUM_SIZE = 1.5  # scene units; the 3-D view is scaled for unit vectors (see _camera_frame)
VIEWER_PORT = 9876  # Rerun's default: a viewer already listening there is reused
FLUSH_TIMEOUT_S = 10.0
CLOSE_TIMEOUT_S = 10.0
"""How long the end of a run waits for Rerun to write what is queued and the footer
(milliseconds on a disk that is well)."""
FAILED_CLOSE_TIMEOUT_S = 1.0
"""How long closing waits once the file's flush failed: a writer that is stuck does not close
either, and one that stopped closes at once."""
PROBE_TIMEOUT_S = 0.5
FULL_BELOW_BYTES = 16 << 20
"""A file system with less room than this when Rerun's file writer fails is taken to be full:
Rerun's error says only that its writer stopped (the write's own errno goes to its log), and
the writes around the failure (frames, events) take or free a few frames' worth."""
QUIET_RUST_LOG = (
    "warn,re_log_encoding::rrd::file_sink=off,re_log_encoding::rrd::encoder=off,re_sdk::recording_stream=off"
)
"""Rerun's own logger, unless the user sets RUST_LOG: the Python SDK's default (``warn``) but for
its coloured lines about a file it cannot write, which say what :class:`RecordingUnfinished`
says, once, with the file's name."""

_LEVELS = {"debug": "DEBUG", "info": "INFO", "warning": "WARN", "error": "ERROR"}
_STATUS_LEVELS = {"ok": "INFO", "skipped": "INFO", "succeeded": "INFO", "aborted": "WARN"}

_log = logging.getLogger(__name__)


class RecordingUnfinished(OSError):
    """The recording could not be finished: an OSError naming the file, ENOSPC when its disk is
    full (:data:`FULL_BELOW_BYTES`), so that the engine counts it with the record's other files
    that found no room. ``why``: what Rerun said."""

    def __init__(self, path: Path, why: str) -> None:
        try:
            disk = os.statvfs(path.parent)
            full = disk.f_bavail * disk.f_frsize < FULL_BELOW_BYTES
        except OSError:
            full = False
        code = errno.ENOSPC if full else errno.EIO
        super().__init__(code, os.strerror(code) if full else why, str(path))
        self.why = why

    def __str__(self) -> str:
        full = "; the disk is full: free some space" if self.errno == errno.ENOSPC else ""
        return (
            f"the recording {self.filename} could not be finished ({self.why}{full}); "
            "the rest of the record does not depend on it"
        )


@dataclass
class _Recording:
    """One run's stream and what the recorder remembers of the run."""

    rr: ModuleType
    rec: RecordingStream | None
    codec: str
    path: Path
    live: bool = False
    """Whether it streams to a viewer too (else a failed flush is the file's)."""
    seq: int = 0
    flush_failures: int = 0

    def at(self, seq: int) -> RecordingStream:
        """The stream, this thread's time set (Rerun's time is per thread, hooks may not be)."""
        if self.rec is None:
            raise RuntimeError("the recording is closed")
        self.rec.set_time("step", sequence=seq)
        self.rec.set_time("wall_time", timestamp=time.time())
        return self.rec

    def text(self, seq: int, text: str, level: str = "INFO") -> None:
        self.at(seq).log("log", self.rr.TextLog(text, level=level), strict=True)


_RUNS: dict[str, _Recording] = {}  # run_id -> stream; reads rely on dict.get being atomic
_RUNS_LOCK = threading.Lock()


@hookimpl
def microalign_run_started(run: RunInfo) -> None:
    """Open ``run.rrd`` (and any live viewer) when the run's recording is enabled."""
    if run.scratch or not RecorderOptions.of(run).rrd:
        return
    try:
        state = _open(run)
    except Exception as exc:
        _log.warning(
            "Rerun recorder: the recording %s could not be started (%s); the run goes on without it",
            run.run_dir / _rrd_name(run),
            exc,
        )
        return
    with _RUNS_LOCK:
        _RUNS[run.run_id] = state


@hookimpl
def microalign_step_started(run: RunInfo, step: StepInfo) -> None:
    """Note the step's start (and its ``repeat`` iterations) in ``/log``."""
    loop = f", iteration {'.'.join(map(str, step.iteration))}" if step.iteration else ""
    if (state := _RUNS.get(run.run_id)) is not None:
        state.seq = step.seq
        _guard(state, step.seq, lambda: state.text(step.seq, f"step {step.id} ({step.use}{loop})"))


@hookimpl
def microalign_value_logged(run: RunInfo, step: StepInfo, value: v.LoggedValue) -> None:
    """Draw a value a step logged; one that cannot be drawn becomes a warning in ``/log``."""
    if (state := _RUNS.get(run.run_id)) is not None:
        where = f" {type(value).__name__} from step {step.id}"
        _guard(state, step.seq, lambda: _draw(state, step, value), where)


@hookimpl
def microalign_step_finished(run: RunInfo, step: StepInfo, result: StepResult) -> None:
    """Write the step's status, duration (s) and outputs to ``/log``, then flush the file."""
    if (state := _RUNS.get(run.run_id)) is None:
        return
    line = f"step {step.id}: {result.status} in {result.duration_s:.3f} s"
    line += f": {result.error}" if result.error else ""
    line += f"\noutputs: {_json(result.outputs)}" if result.outputs else ""
    level = _STATUS_LEVELS.get(result.status, "ERROR")
    _guard(state, step.seq, lambda: state.text(step.seq, line, level))
    _flush(run, state, step.seq)


@hookimpl
def microalign_control_event(run: RunInfo, event: ControlEvent) -> None:
    """A pause, retry, suspension or answer: a line in ``/log`` (WARN for the ones that hold or
    repeat work), flushed so that a live viewer shows it while the run waits."""
    if (state := _RUNS.get(run.run_id)) is None:
        return
    seq = event.step.seq if event.step is not None else state.seq
    level = "WARN" if event.level == "warning" else "INFO"
    _guard(state, seq, lambda: state.text(seq, f"{event.event}: {event.message}", level))
    _flush(run, state, seq)


@hookimpl
def microalign_repair_record(run_dir: Path) -> RepairedFile | None:
    """``microalign repair``: a killed run's ``run.rrd`` made whole (:func:`.viewer.repair_recording`)."""
    from microalign.plugins.recorder.viewer import repair_recording

    return repair_recording(run_dir / RRD_NAME)


@hookimpl
def microalign_run_finished(run: RunInfo, summary: Mapping[str, Any]) -> None:
    """Write the run's final status to ``/log`` and close the file (footer written), or raise
    :class:`RecordingUnfinished` if that cannot be done in ``CLOSE_TIMEOUT_S``."""
    with _RUNS_LOCK:
        state = _RUNS.pop(run.run_id, None)
    if state is None:
        return
    status = str(summary.get("status", "unknown"))
    line = f"run {run.run_id} {status}" + (f": {summary['error']}" if summary.get("error") else "")
    level = _STATUS_LEVELS.get(status, "ERROR")
    _guard(state, state.seq, lambda: state.text(state.seq, line, level))
    if (why := _close(state)) is not None:
        raise RecordingUnfinished(state.path, why)
    if run.part:
        _merge(run)


def _flush(run: RunInfo, state: _Recording, seq: int) -> None:
    """Flush every sink, at most ``FLUSH_TIMEOUT_S``. A live viewer gone makes every flush raise
    (in 1 ms) and the file goes on; with the file the only sink, the failure is the file's: the
    recording stops here (logging on into a writer that is stuck only queues, then blocks) and
    :class:`RecordingUnfinished` says so."""
    try:
        state.at(seq).flush(timeout_sec=FLUSH_TIMEOUT_S)
    except RuntimeError as exc:
        if not state.live:
            with _RUNS_LOCK:
                _RUNS.pop(run.run_id, None)
            _close(state, failed=True)
            raise RecordingUnfinished(state.path, f"Rerun's file writer failed: {exc}") from None
        state.flush_failures += 1
        if state.flush_failures == 1:
            note = f"recorder: live stream failed, the file goes on: {exc}"
            _log.warning("Rerun recorder: flush failed: %s", exc)
            _guard(state, seq, lambda: state.text(seq, note, "WARN"))


def _rrd_name(run: RunInfo) -> str:
    """``run.rrd``; a resumed part records into ``run.resume-N.rrd`` (merged at its end)."""
    return RRD_NAME if not run.part else f"run.resume-{run.part}.rrd"


def _merge(run: RunInfo) -> None:
    """Merge a resumed part's recording into ``run.rrd`` with Rerun's own ``rerun rrd merge``
    (one recording id: the viewer shows one run); on failure both files stay as they are."""
    import subprocess

    whole, part = run.run_dir / RRD_NAME, run.run_dir / _rrd_name(run)
    if not part.is_file():
        return
    if not whole.is_file():
        part.replace(whole)
        return
    rerun = Path(sys.executable).parent / "rerun"
    merged = run.run_dir / "run.rrd.merging"
    done = subprocess.run(  # noqa: S603 (the rerun executable of this environment)
        [str(rerun), "rrd", "merge", str(whole), str(part), "-o", str(merged)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if done.returncode != 0:
        merged.unlink(missing_ok=True)
        _log.warning("Rerun recorder: could not merge %s into %s: %s", part, whole, done.stderr.strip()[:300])
        return
    merged.replace(whole)
    part.unlink()


def _open(run: RunInfo) -> _Recording:
    rr = _import_rerun()
    run.run_dir.mkdir(parents=True, exist_ok=True)
    path = run.run_dir / _rrd_name(run)
    state = _Recording(
        rr,
        rr.RecordingStream("microalign", recording_id=run.run_id),
        RecorderOptions.of(run).image_codec,
        path,
    )
    try:
        rec = state.at(0)
        rec.set_log_time_enabled(False)
        notes: list[str] = []
        urls = _live_urls(run, rr, notes)
        state.live = bool(urls)
        blueprint = _Blueprint(run)
        try:
            sinks = [rr.FileSink(path), *(rr.GrpcSink(url) for url in urls)]
            rec.set_sinks(*sinks, default_blueprint=blueprint)  # type: ignore[arg-type]  # see _Blueprint
        finally:
            blueprint.release()
        rec.send_recording_name(f"{run.recipe_name} {run.run_id}")
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True, strict=True)
        dry = " (dry run)" if run.dry_run else ""
        state.text(0, f"run {run.run_id} of recipe {run.recipe_name!r} started{dry}")
        for note in notes:
            _log.warning("Rerun recorder: %s", note)
            state.text(0, f"recorder: {note}", "WARN")
    except BaseException:
        rec = None  # no reference may outlive the stream, or its threads stay
        _close(state)
        raise
    return state


def _import_rerun() -> ModuleType:
    """``import rerun``, its logger set up (once, at import) with :data:`QUIET_RUST_LOG` unless
    the user has set RUST_LOG; the environment is left as it was."""
    if "rerun_bindings" not in sys.modules and "RUST_LOG" not in os.environ:
        os.environ["RUST_LOG"] = QUIET_RUST_LOG
        try:
            import rerun
        finally:
            del os.environ["RUST_LOG"]
    import rerun

    return rerun


def _close(state: _Recording, failed: bool = False) -> str | None:
    """Flush (the file's first, to hear of its failure, unless it ``failed`` already), write the
    footer and free the stream's native threads (a soak runs hundreds); why the file could not be
    finished, or None. Done on a daemon thread waited for at most ``CLOSE_TIMEOUT_S``
    (``FAILED_CLOSE_TIMEOUT_S``): Rerun joins its file writer, which never returns while a write
    is stuck, and nothing may keep the process from ending."""
    if state.rec is None:
        return None
    problems: list[str] = []
    closer = threading.Thread(
        target=_finish,
        args=(state.rr, [state.rec], not (failed or state.live), problems),
        name=f"closing {state.path.name}",
        daemon=True,
    )
    state.rec = None  # the closer's list holds the last reference
    closer.start()
    wait_s = FAILED_CLOSE_TIMEOUT_S if failed else CLOSE_TIMEOUT_S
    closer.join(wait_s)
    if closer.is_alive():
        state.rr.unregister_shutdown()  # Rerun's exit handler would wait on the same writer
        return f"Rerun's file writer did not finish within {wait_s:g} s"
    return problems[0] if problems else None


def _finish(rr: ModuleType, streams: list[RecordingStream], check: bool, problems: list[str]) -> None:
    rec = streams.pop()
    try:
        if check:  # a file that failed says so here; disconnect() only logs it
            rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
    except Exception as exc:
        problems.append(f"Rerun's file writer failed: {exc}")
    # Always, and explicitly: it lets go of the GIL while it waits for the writer; the stream's
    # __del__, which would do it otherwise, was seen to hold it (the whole process stuck).
    try:
        rec.disconnect()  # flushes what is queued, then writes the file's footer
    except Exception as exc:
        problems.append(f"Rerun could not close it: {exc}")
    del rec
    # Without this every dropped stream keeps two native threads and about 2.5 MB.
    rr.bindings.flush_and_cleanup_orphaned_recordings()


def _live_urls(run: RunInfo, rr: ModuleType, notes: list[str]) -> list[str]:
    """gRPC URLs to stream to besides the file; problems are added to ``notes``."""
    urls: list[str] = []
    if RecorderOptions.of(run).viewer:
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # Without a display, spawning gives up after ~11 s and every flush then fails.
            notes.append("no display for a live viewer; see the run with `microalign replay --web`")
        else:
            try:
                from microalign.plugins.recorder.viewer import rerun_executable

                rr.spawn(port=VIEWER_PORT, connect=False, executable_path=str(rerun_executable()))
                urls.append(f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy")
            except Exception as exc:
                notes.append(f"could not spawn a viewer: {exc}")
    url = RecorderOptions.of(run).connect
    if url and url not in urls:
        # Probed first: a sink whose server is down blocks set_sinks 5 s, then each flush 1 s.
        parts = urllib.parse.urlsplit(url)
        try:
            if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or parts.path != "/proxy":
                raise ValueError("expected a URL like rerun+http://127.0.0.1:9876/proxy")
            port = parts.port or (80 if parts.scheme == "rerun+http" else 443)
            socket.create_connection((parts.hostname or "", port), PROBE_TIMEOUT_S).close()
            urls.append(url)
        except (OSError, ValueError) as exc:
            notes.append(f"not streaming to {url}: {exc}")
    return urls


class _Blueprint:
    """The default layout: cameras side by side on top; the 3-D view, plots and log below.

    Rerun 0.41 converts a blueprint through a stream of its own whose memory sink and storage
    hold each other: it and its two native threads are never freed. Given this object instead of
    an ``rrb.Blueprint``, rerun shows us that stream, and :meth:`release` breaks the cycle."""

    def __init__(self, run: RunInfo) -> None:
        import rerun.blueprint as rrb
        from rerun import new_entity_path

        cams = [rrb.Spatial2DView(origin=new_entity_path(["cams", c]), name=c) for c in run.cameras]
        if not cams:  # camera names unknown: one view of all of /cams
            cams = [rrb.Spatial2DView(origin="/cams", name="cameras")]
        angles = rrb.TimeSeriesView(origin="/angles", name="angles (deg)")
        plots = rrb.Vertical(angles, rrb.TimeSeriesView(origin="/scalars", name="scalars"))
        world = rrb.Spatial3DView(origin="/world", name="manipulator frame")
        below = rrb.Horizontal(world, plots, rrb.TextLogView(origin="/log"), column_shares=[2, 2, 3])
        self.blueprint = rrb.Blueprint(rrb.Vertical(rrb.Horizontal(*cams), below, row_shares=[3, 2]))
        self.stream: rr.RecordingStream | None = None

    def to_blueprint(self) -> _Blueprint:  # what rerun asks of a BlueprintLike
        return self

    def _log_to_stream(self, stream: rr.RecordingStream) -> None:
        self.stream = stream
        self.blueprint._log_to_stream(stream)

    def release(self) -> None:
        stream, self.stream = self.stream, None
        if stream is not None:
            stream.disconnect()


def _guard(state: _Recording, seq: int, fn: Callable[[], object], where: str = "") -> None:
    """Run ``fn``; a failure becomes a warning in ``/log`` (or the logger) instead of raising."""
    try:
        fn()
    except Exception as exc:
        msg = f"recorder: could not record{where}: {exc}"
        try:
            state.text(seq, msg, "WARN")
        except Exception:
            _log.warning("Rerun recorder: %s", msg, exc_info=True)


def _draw(state: _Recording, step: StepInfo, value: v.LoggedValue) -> None:
    rr, rec = state.rr, state.at(step.seq)
    if isinstance(value, v.Points2D | v.Circle2D | v.Ellipse2D | v.Line2D):
        overlay: list[object] = ["cams", value.camera, "image", value.label]  # rerun escapes parts
    match value:
        case v.Image():
            meta = rr.AnyValues(meta=_json(value.meta))
            image: Any = _image(state, value)
            rec.log(["cams", value.camera, "image"], image, meta, strict=True)
        case v.Points2D():
            points = rr.Points2D(_uv(value.points_uv, 0), radii=_positive(value.radius_px))
            rec.log(overlay, points, strict=True)
        case v.Circle2D():
            r = _positive(value.radius_px)
            circle = rr.Ellipses2D(
                centers=[_finite(value.center_uv)], half_sizes=[(r, r)], labels=[value.label]
            )
            rec.log(overlay, circle, strict=True)
        case v.Ellipse2D() | v.Line2D():
            strip = _ellipse(value) if isinstance(value, v.Ellipse2D) else _uv(value.points_uv, 2)
            rec.log(overlay, rr.LineStrips2D([strip], labels=[value.label]), strict=True)
        case v.Vector3D():
            arrows = rr.Arrows3D(
                vectors=[_finite(value.vector)], origins=[_finite(value.origin)], labels=[value.name]
            )
            rec.log(["world", value.name], arrows, strict=True)
        case v.CameraFrame():
            rec.log(["world", "cams", value.camera], *_camera_frame(rr, value), strict=True)
        case v.Scalar():
            root = "angles" if value.unit == "deg" else "scalars"  # other units are in names
            rec.log([root, value.name], rr.Scalars(float(value.value)), strict=True)
        case v.Text():
            state.text(step.seq, f"[{step.id}] {value.text}", _LEVELS.get(value.level, "INFO"))
        case _:
            raise ValueError(f"unknown value type {type(value).__name__}")


def _image(state: _Recording, value: v.Image) -> object:
    """A lossless ``Image``, or in jpeg mode an ``EncodedImage``: Rerun encodes only uint8, so
    ``uint16`` loses the bits below ``meta["bit_depth"]`` (else below the smallest depth holding
    the maximum: a 12-bit camera must not look black). RGBA and floats stay lossless."""
    import numpy as np

    arr = np.asarray(value.image)
    arr = arr[:, :, 0] if arr.ndim == 3 and arr.shape[2] == 1 else arr
    channels = 1 if arr.ndim == 2 else arr.shape[2] if arr.ndim == 3 else 0
    if arr.size == 0 or channels not in (1, 3, 4) or arr.dtype.kind not in "uif":
        raise ValueError(f"image {arr.shape} {arr.dtype}: expected (height, width) uint8/16")
    if state.codec != "jpeg" or channels == 4 or arr.dtype not in (np.uint8, np.uint16):
        return state.rr.Image(arr)
    if arr.dtype == np.uint16:
        bits = value.meta.get("bit_depth")
        bits = bits if isinstance(bits, int) else int(arr.max()).bit_length()
        arr = np.minimum(arr >> (min(max(bits, 8), 16) - 8), 255).astype(np.uint8)
    return state.rr.Image(arr).compress(jpeg_quality=JPEG_QUALITY)


def _camera_frame(rr: ModuleType, value: v.CameraFrame) -> list[Any]:
    """A camera as ``Transform3D`` + ``Pinhole``. ``[n o a]`` (columns u right, v down, optical
    axis, in M) is Rerun's RDF camera convention: the transform's matrix as it is. Imaging is
    orthographic and a CameraFrame has no position, so the frustum is a visual aid on the scale
    of unit vectors: the camera at ``-FRUSTUM_SIZE * a``, its image plane through the origin,
    the longer side ``FRUSTUM_SIZE``, the aspect the field of view's (``w * kx`` by ``h * ky``)."""
    import numpy as np

    rot = np.asarray(value.rotation, dtype=np.float64)
    if rot.shape != (3, 3) or not np.isfinite(rot).all():
        raise ValueError(f"rotation of shape {rot.shape}: expected a finite 3x3 [n o a]")
    norm = float(np.linalg.norm(rot[:, 2]))
    if norm < 1e-9:
        raise ValueError("the camera's optical axis a is zero")
    kx, ky = (_positive(k) for k in value.scale_um_per_px)
    width, height = (int(_positive(n)) for n in value.image_size_px)
    fov_um = max(width * kx, height * ky)
    return [
        rr.Transform3D(translation=-FRUSTUM_SIZE * rot[:, 2] / norm, mat3x3=rot),
        rr.Pinhole(
            resolution=[width, height],
            focal_length=[fov_um / kx, fov_um / ky],
            image_plane_distance=FRUSTUM_SIZE,
            camera_xyz=rr.ViewCoordinates.RDF,
        ),
    ]


def _ellipse(value: v.Ellipse2D) -> NDArray[np.float64]:
    """A closed 72-gon ``(73, 2)``, ``(u, v)`` px; ``angle_deg`` turns the first half axis from u
    towards v."""
    import numpy as np

    cu, cv = _finite(value.center_uv)
    a, b = (_positive(h) for h in value.half_axes_px)
    phi = math.radians(_finite((value.angle_deg,))[0])
    t = np.linspace(0.0, 2.0 * math.pi, 73)
    x, y = a * np.cos(t), b * np.sin(t)
    c, s = math.cos(phi), math.sin(phi)
    return np.column_stack((cu + c * x - s * y, cv + s * x + c * y))


def _uv(points: Any, min_rows: int) -> NDArray[np.float64]:
    """Points as a finite ``(N, 2)`` float array, ``(u, v)`` px; NaN or inf rows are dropped."""
    import numpy as np

    arr = np.asarray(points, dtype=np.float64)
    if arr.size == 0 or (arr.ndim == 1 and arr.size == 2):
        arr = arr.reshape(-1, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"points of shape {arr.shape}: expected (N, 2) as (u, v) px")
    arr = arr[np.isfinite(arr).all(axis=1)]
    if len(arr) < min_rows:
        raise ValueError(f"{len(arr)} finite points: at least {min_rows} needed")
    return arr


def _finite(values: Any, positive: bool = False) -> tuple[float, ...]:
    out = tuple(float(x) for x in values)
    if not all(math.isfinite(x) and (x > 0 or not positive) for x in out):
        raise ValueError(f"{out} is not {'positive and ' if positive else ''}finite")
    return out


def _positive(value: Any) -> float:
    return _finite((value,), positive=True)[0]


def _json(obj: Any) -> str:  # for /log and image meta: AnyValues would keep only a dict's keys
    return json.dumps(obj, default=str, sort_keys=True)
