"""The frames of a run, kept losslessly with the devices' state: ``RUN_DIR/frames/``.

An observer plugin: every frame a step grabs (``microalign_frame_grabbed``) becomes a PNG
(8 or 16 bits, exactly the camera's pixels) and a line of ``frames.jsonl``; ``devices.json``
describes the devices (kind, limits, position at the start) and ``calibration.yaml`` is a copy
of the recipe's calibration. The folder is a frame set (docs/framesets.md): ``files.*`` devices
read it, and ``microalign replay RUN_DIR --reexecute`` re-runs a recipe on it.

PNG encoding costs tens of milliseconds a frame, so a writer thread does it while the run goes
on; a line is appended to ``frames.jsonl`` (and flushed) only once its PNG is on disk, so a
crash loses at most the frames still queued, never the consistency of the index. A frame that
cannot be written is reported once and no more are kept; when the disk is full the next frame's
hook raises the write's own OSError, and the engine stops the run at the end of the step (a run
that goes on unrecorded is worse than one that stops; its devices are stopped as always).
"""

from __future__ import annotations

import json
import logging
import queue
import shutil
import threading
from collections.abc import Mapping
from typing import Any

from microalign.engine import DEVICES, FRAMES_DIR, FRAMES_INDEX, RunInfo, StepInfo, hookimpl
from microalign.engine.values import GrabbedFrame

__all__ = ["FORMAT"]

log = logging.getLogger("microalign.frames")

FORMAT = "microalign.frames/1"
_QUEUE = 16  # frames waiting for the writer, at most (about 20 MB of 1280x960 frames)
_DONE = None


class _Writer:
    """One run's frames folder and its writer thread."""

    def __init__(self, run: RunInfo) -> None:
        self.folder = run.run_dir / FRAMES_DIR
        self.folder.mkdir(exist_ok=True)
        header = {"format": FORMAT, "run_id": run.run_id, "recipe": run.recipe_name, "devices": run.devices}
        (self.folder / DEVICES).write_text(json.dumps(header, indent=2, default=str) + "\n")
        if run.calibration is not None and run.calibration.is_file():
            shutil.copyfile(run.calibration, self.folder / "calibration.yaml")
        self.index = open(self.folder / FRAMES_INDEX, "a", encoding="utf-8")  # noqa: SIM115
        self.queue: queue.Queue[tuple[StepInfo, GrabbedFrame] | None] = queue.Queue(_QUEUE)
        self.failed = False
        self.error: OSError | None = None  # the write that failed, raised to the engine once
        self.thread = threading.Thread(target=self._work, name=f"frames of {run.run_id}", daemon=True)
        self.thread.start()

    def put(self, step: StepInfo, frame: GrabbedFrame) -> None:
        if self.error is not None:
            error, self.error = self.error, None
            raise error
        if not self.failed:
            self.queue.put((step, frame))

    def close(self) -> None:
        """Write what is queued; then raise the write that failed, if one did since the last frame."""
        self.queue.put(_DONE)
        self.thread.join()
        self.index.close()
        if self.error is not None:
            raise self.error

    def _work(self) -> None:
        import cv2
        import numpy as np

        # Huffman-only deflate at level 1: on camera frames (noise in every pixel) as small as
        # zlib's default and about a quarter faster to write, which is what matters here
        png = [
            cv2.IMWRITE_PNG_COMPRESSION,
            1,
            cv2.IMWRITE_PNG_STRATEGY,
            cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
        ]
        while (item := self.queue.get()) is not _DONE:
            step, frame = item
            if self.failed:
                continue
            name = f"{frame.seq:06d}-{frame.camera}.png"
            try:
                image = np.ascontiguousarray(frame.image)
                if image.dtype not in (np.uint8, np.uint16):
                    raise ValueError(f"a {image.dtype} frame cannot be kept as PNG")
                ok, encoded = cv2.imencode(".png", image, png)
                if not ok:
                    raise ValueError(f"OpenCV could not encode frame {frame.seq} as PNG")
                path = self.folder / name
                try:  # written by Python, not OpenCV: a failure says why (errno), and no half file stays
                    path.write_bytes(encoded.tobytes())
                except OSError as exc:
                    path.unlink(missing_ok=True)
                    raise OSError(exc.errno, exc.strerror, str(path)) from None
                line = {
                    "seq": frame.seq,
                    "camera": frame.camera,
                    "file": name,
                    "t_s": frame.timestamp_s,
                    "step": step.id,
                    "iteration": list(step.iteration),
                    "state": frame.state,
                    "meta": _plain(frame.meta),
                }
                self.index.write(json.dumps(line, default=str) + "\n")
                self.index.flush()
            except (OSError, ValueError) as exc:
                self.failed = True
                if isinstance(exc, OSError):
                    self.error = exc
                log.warning(
                    "frames: could not keep frame %d of %s: %s; no more frames are kept",
                    frame.seq,
                    frame.camera,
                    exc,
                )


def _plain(meta: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in meta.items():
        try:
            json.dumps(value)
            out[str(key)] = value
        except (TypeError, ValueError):
            out[str(key)] = repr(value)
    return out


_RUNS: dict[str, _Writer] = {}
_RUNS_LOCK = threading.Lock()


@hookimpl
def microalign_run_started(run: RunInfo) -> None:
    """Open the run's frames folder and start its writer (unless frames are off)."""
    if run.record.frames and not run.scratch:
        writer = _Writer(run)
        with _RUNS_LOCK:
            _RUNS[run.run_id] = writer


@hookimpl
def microalign_frame_grabbed(run: RunInfo, step: StepInfo, frame: GrabbedFrame) -> None:
    """Queue the frame for the writer (waits when the writer is 16 frames behind)."""
    with _RUNS_LOCK:
        writer = _RUNS.get(run.run_id)
    if writer is not None:
        writer.put(step, frame)


@hookimpl
def microalign_run_finished(run: RunInfo) -> None:
    """Write what is queued and close the index (a frame that could not be written raises)."""
    with _RUNS_LOCK:
        writer = _RUNS.pop(run.run_id, None)
    if writer is not None:
        writer.close()
