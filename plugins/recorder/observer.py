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
reach, ignored when they go away, with a warning in ``/log``. No hook raises: a value that
cannot be drawn becomes a warning in ``/log``, other failures go to the logger.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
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
PROBE_TIMEOUT_S = 0.5

_LEVELS = {"debug": "DEBUG", "info": "INFO", "warning": "WARN", "error": "ERROR"}
_STATUS_LEVELS = {"ok": "INFO", "skipped": "INFO", "succeeded": "INFO", "aborted": "WARN"}

_log = logging.getLogger(__name__)


@dataclass
class _Recording:
    """One run's stream and what the recorder remembers of the run."""

    rr: ModuleType
    rec: RecordingStream | None
    codec: str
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

    def flush(self, seq: int) -> None:
        try:
            self.at(seq).flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as exc:
            # A viewer gone makes every flush raise (in 1 ms); the file is flushed all the same.
            self.flush_failures += 1
            if self.flush_failures == 1:
                _log.warning("Rerun recorder: flush failed: %s", exc)
                self.text(seq, f"recorder: live stream failed, the file goes on: {exc}", "WARN")


_RUNS: dict[str, _Recording] = {}  # run_id -> stream; reads rely on dict.get being atomic
_RUNS_LOCK = threading.Lock()


@hookimpl
def microalign_run_started(run: RunInfo) -> None:
    """Open ``run.rrd`` (and any live viewer) when the run's recording is enabled."""
    if not run.recording.enabled:
        return
    try:
        state = _open(run)
    except Exception:
        _log.exception("Rerun recorder: cannot record run %s in %s", run.run_id, run.run_dir)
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
    _guard(state, step.seq, lambda: state.flush(step.seq))


@hookimpl
def microalign_control_event(run: RunInfo, event: ControlEvent) -> None:
    """A pause, retry, suspension or answer: a line in ``/log`` (WARN for the ones that hold or
    repeat work), flushed so that a live viewer shows it while the run waits."""
    if (state := _RUNS.get(run.run_id)) is None:
        return
    seq = event.step.seq if event.step is not None else state.seq
    level = "WARN" if event.level == "warning" else "INFO"
    _guard(state, seq, lambda: state.text(seq, f"{event.event}: {event.message}", level))
    _guard(state, seq, lambda: state.flush(seq))


@hookimpl
def microalign_repair_record(run_dir: Path) -> RepairedFile | None:
    """``microalign repair``: a killed run's ``run.rrd`` made whole (:func:`.viewer.repair_recording`)."""
    from microalign.plugins.recorder.viewer import repair_recording

    return repair_recording(run_dir / RRD_NAME)


@hookimpl
def microalign_run_finished(run: RunInfo, summary: Mapping[str, Any]) -> None:
    """Write the run's final status to ``/log`` and close the file (footer written)."""
    with _RUNS_LOCK:
        state = _RUNS.pop(run.run_id, None)
    if state is None:
        return
    status = str(summary.get("status", "unknown"))
    line = f"run {run.run_id} {status}" + (f": {summary['error']}" if summary.get("error") else "")
    level = _STATUS_LEVELS.get(status, "ERROR")
    _guard(state, state.seq, lambda: state.text(state.seq, line, level))
    _close(state)
    if run.part:
        _merge(run)


def _rrd_name(run: RunInfo) -> str:
    """``run.rrd``; a resumed part records into ``run.resume-N.rrd`` (merged at its end)."""
    return RRD_NAME if not run.part else f"run.resume-{run.part}.rrd"


def _merge(run: RunInfo) -> None:
    """Merge a resumed part's recording into ``run.rrd`` with Rerun's own ``rerun rrd merge``
    (one recording id: the viewer shows one run); on failure both files stay as they are."""
    import subprocess
    import sys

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
    import rerun as rr

    run.run_dir.mkdir(parents=True, exist_ok=True)
    state = _Recording(
        rr, rr.RecordingStream("microalign", recording_id=run.run_id), run.recording.image_codec
    )
    try:
        rec = state.at(0)
        rec.set_log_time_enabled(False)
        notes: list[str] = []
        sinks: list[Any] = [rr.FileSink(run.run_dir / _rrd_name(run))]
        sinks += [rr.GrpcSink(url) for url in _live_urls(run, rr, notes)]
        blueprint = _Blueprint(run)
        try:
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


def _close(state: _Recording) -> None:
    """Flush, write the footer, and free the stream's native threads (a soak runs hundreds)."""
    if state.rec is None:
        return
    rec, state.rec = state.rec, None
    try:
        rec.disconnect()  # flushes what is queued, then writes the file's footer
    except Exception:
        _log.exception("Rerun recorder: closing the recording failed")
    del rec
    # Without this every dropped stream keeps two native threads and about 2.5 MB.
    state.rr.bindings.flush_and_cleanup_orphaned_recordings()


def _live_urls(run: RunInfo, rr: ModuleType, notes: list[str]) -> list[str]:
    """gRPC URLs to stream to besides the file; problems are added to ``notes``."""
    urls: list[str] = []
    if run.recording.viewer:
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
    url = run.recording.connect_url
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
