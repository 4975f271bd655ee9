"""opencv.camera on real captures: videos and image sequences written here with OpenCV, a live
MJPEG stream served from a local HTTP server, and one recipe run through the CLI.

The videos are FFV1 in .avi (lossless, and written and read by the FFmpeg backend of the
opencv-python-headless wheel), so frames are compared exactly; 16-bit frames come from PNG
image sequences read by the images backend (FFmpeg would give them as 8-bit BGR).
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pydantic import ValidationError
from support import run_cli

from microalign.devices.opencv_camera import OpenCVCamera, OpenCVCameraParams, resolve_source, to_gray
from microalign.engine._core.clock import FakeClock
from microalign.engine._core.context import DeviceContext
from microalign.engine._core.errors import DeviceFault, TransportError
from microalign.engine.protocols import Camera

W, H, N = 64, 48, 5
SQUARE = 6


def square_at(i: int) -> tuple[int, int]:
    """``(u, v)`` of frame ``i``'s bright square: its position encodes the frame index."""
    return 4 + 9 * i, 6 + 5 * i


def pattern(i: int, dtype: type = np.uint8) -> np.ndarray:
    """A horizontal gradient (0..126) plus a saturated square at :func:`square_at`."""
    top = 255 if dtype is np.uint8 else 65535
    scale = 1 if dtype is np.uint8 else 257
    image = np.tile((np.arange(W) * 2 * scale).astype(dtype), (H, 1))
    u, v = square_at(i)
    image[v : v + SQUARE, u : u + SQUARE] = top
    return image


def colour(i: int) -> np.ndarray:
    """A BGR frame whose channels differ: the gradient in blue, the square in red, green flat."""
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[:, :, 0] = np.arange(W) * 3
    bgr[:, :, 1] = 40
    u, v = square_at(i)
    bgr[v : v + SQUARE, u : u + SQUARE, 2] = 250
    return bgr


def write_video(path: Path, frames: list[np.ndarray]) -> Path:
    """Write ``frames`` (gray or BGR) as lossless FFV1."""
    is_colour = frames[0].ndim == 3
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (W, H), is_colour)
    assert writer.isOpened(), "this OpenCV cannot write FFV1"
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


@pytest.fixture
def clip(tmp_path: Path) -> Path:
    """``clip.avi`` in ``tmp_path``: :data:`N` gray frames of :func:`pattern`."""
    return write_video(tmp_path / "clip.avi", [pattern(i) for i in range(N)])


@pytest.fixture
def camera(tmp_path: Path) -> Iterator[Callable[..., OpenCVCamera]]:
    """Build (not open) cameras whose recipe folder is ``tmp_path``; all are closed after."""
    made: list[OpenCVCamera] = []

    def make(**params: Any) -> OpenCVCamera:
        cam = OpenCVCamera(
            OpenCVCameraParams.model_validate(params), DeviceContext("cam", {}, FakeClock(), tmp_path)
        )
        made.append(cam)
        return cam

    yield make
    for cam in made:
        cam.close()


def opened(make: Callable[..., OpenCVCamera], **params: Any) -> OpenCVCamera:
    cam = make(**params)
    cam.open()
    return cam


def test_frames_read_back_exactly_gray_and_numbered(camera, clip) -> None:
    cam = opened(camera, source="clip.avi")  # relative: resolved against the recipe's folder
    assert isinstance(cam, Camera)
    assert cam.image_size_px() == (W, H)
    for i in range(N):
        frame = cam.grab()
        assert frame.image.dtype == np.uint8 and frame.image.shape == (H, W)
        np.testing.assert_array_equal(frame.image, pattern(i))
        v, u = np.argwhere(frame.image == 255).min(axis=0)
        assert (u, v) == square_at(i)
        assert frame.meta["sequence"] == i and frame.meta["frame_index"] == i
        assert frame.meta["source"] == str(clip.resolve())
        assert frame.meta["backend"] == "FFMPEG" and frame.meta["bit_depth"] == 8
        assert frame.meta["exposure"] is None and frame.meta["exposure_accepted"] is None


def test_colour_frames_are_converted_to_gray(camera, tmp_path) -> None:
    frames = [colour(i) for i in range(3)]
    write_video(tmp_path / "colour.avi", frames)
    cam = opened(camera, source=str(tmp_path / "colour.avi"))
    for bgr in frames:
        image = cam.grab().image
        assert image.shape == (H, W)
        np.testing.assert_array_equal(image, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))


def test_the_end_of_a_video_is_a_located_error_with_the_frame_count(camera, clip) -> None:
    cam = opened(camera, source="clip.avi")
    for _ in range(N):
        cam.grab()
    with pytest.raises(DeviceFault) as err:
        cam.grab()
    assert str(err.value) == (
        f"device 'cam': grab: the video ended after {N} frames (set loop: true to rewind)"
    )
    assert (err.value.device, err.value.command) == ("cam", "grab")


def test_loop_rewinds_at_the_end(camera, clip) -> None:
    cam = opened(camera, source="clip.avi", loop=True)
    frames = [cam.grab() for _ in range(2 * N + 2)]
    assert [f.meta["frame_index"] for f in frames] == [*range(N), *range(N), 0, 1]
    assert [f.meta["sequence"] for f in frames] == list(range(2 * N + 2))
    np.testing.assert_array_equal(frames[N].image, pattern(0))


def test_flush_frames_drops_frames_before_each_grab(camera, clip) -> None:
    cam = opened(camera, source="clip.avi", flush_frames=1)
    first, second = cam.grab(), cam.grab()
    assert (first.meta["frame_index"], second.meta["frame_index"]) == (1, 3)
    assert (first.meta["sequence"], second.meta["sequence"]) == (0, 1)
    np.testing.assert_array_equal(second.image, pattern(3))
    with pytest.raises(DeviceFault, match=f"ended after {N} frames"):  # frame 4 flushed, then none
        cam.grab()


def test_a_missing_file_names_the_resolved_path(camera, tmp_path) -> None:
    cam = camera(source="takes/missing.avi")
    with pytest.raises(TransportError) as err:
        cam.open()
    message = str(err.value)
    assert message.startswith("device 'cam': open: no such file: ")
    assert str((tmp_path / "takes" / "missing.avi").resolve()) in message
    with pytest.raises(DeviceFault, match="not open"):
        cam.image_size_px()
    with pytest.raises(TransportError, match="for camera 0 write the number unquoted"):
        camera(source="0").open()


def test_a_file_that_will_not_open_names_the_source_and_backend(camera, tmp_path) -> None:
    (tmp_path / "notes.avi").write_text("not a video\n")
    with pytest.raises(TransportError) as err:
        opened(camera, source="notes.avi", api="ffmpeg")
    assert f"{(tmp_path / 'notes.avi').resolve()} did not open with backend 'ffmpeg'" in str(err.value)


@pytest.mark.skipif(cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER), reason="this OpenCV has GStreamer")
def test_a_backend_missing_from_this_opencv_is_named(camera, clip) -> None:
    with pytest.raises(TransportError, match=r"no 'gstreamer' backend \(it has .*FFMPEG"):
        opened(camera, source="clip.avi", api="gstreamer")


def test_a_size_the_backend_does_not_give_fails_open_and_says_what_it_gives(camera, clip) -> None:
    cam = camera(source="clip.avi", width=640, height=480)
    with pytest.raises(DeviceFault) as err:
        cam.open()
    assert "asked for 640 x 480 px" in str(err.value) and f"gives {W} x {H} px" in str(err.value)
    assert err.value.reply == f"{W} x {H}"
    with pytest.raises(DeviceFault, match="closed"):  # the capture was released
        cam.grab()
    assert opened(camera, source="clip.avi", width=W).image_size_px() == (W, H)


def test_exposure_and_gain_a_file_cannot_take_are_reported_not_fatal(camera, clip, caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="microalign.devices.opencv_camera"):
        cam = opened(camera, source="clip.avi", exposure=10.0, gain=2.0)
    assert "did not take exposure=10" in caplog.text and "did not take gain=2" in caplog.text
    meta = cam.grab().meta
    assert meta["exposure_accepted"] is False and meta["exposure"] is None
    assert meta["gain_accepted"] is False and meta["gain"] is None


def test_sixteen_bit_image_sequences_stay_sixteen_bit(camera, tmp_path) -> None:
    folder = tmp_path / "seq"
    folder.mkdir()
    for i in range(3):
        assert cv2.imwrite(str(folder / f"frame_{i:03d}.png"), pattern(i, np.uint16))
    cam = opened(camera, source="seq/frame_%03d.png", api="images")
    assert cam.image_size_px() == (W, H)
    for i in range(3):
        frame = cam.grab()
        assert frame.image.dtype == np.uint16 and frame.meta["bit_depth"] == 16
        np.testing.assert_array_equal(frame.image, pattern(i, np.uint16))
        assert frame.meta["frame_index"] == i and frame.meta["backend"] == "CV_IMAGES"
    with pytest.raises(DeviceFault, match="ended after 3 frames"):
        cam.grab()


def test_lifecycle_stop_never_raises_and_a_closed_camera_refuses_grabs(camera, clip) -> None:
    cam = camera(source="clip.avi")
    cam.stop()
    with pytest.raises(DeviceFault, match=r"image_size_px: the camera is not open"):
        cam.image_size_px()
    with pytest.raises(DeviceFault, match=r"grab: the camera is not open"):
        cam.grab()
    cam.open()
    cam.grab()
    cam.stop()
    cam.close()
    cam.close()
    with pytest.raises(DeviceFault, match="closed"):
        cam.grab()
    cam.open()  # opening again starts the file over
    assert cam.grab().meta["frame_index"] == 0


# ------------------------------------------------------------------ a live stream
@dataclass
class MjpegServer:
    """Serves ``frames`` JPEG frames as an HTTP multipart (MJPEG) stream, then hangs up."""

    url: str
    server: ThreadingHTTPServer
    thread: threading.Thread


@pytest.fixture
def mjpeg() -> Iterator[MjpegServer]:
    frames = [cv2.imencode(".jpg", pattern(i % N))[1].tobytes() for i in range(30)]

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: Any) -> None:
            pass

        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.end_headers()
            try:
                for jpg in frames:
                    head = b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpg)
                    self.wfile.write(head + jpg + b"\r\n")
            except OSError:  # the camera hung up first
                pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, name="mjpeg")
    thread.start()
    try:
        yield MjpegServer(f"http://127.0.0.1:{server.server_address[1]}/video.mjpg", server, thread)
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


def test_a_live_stream_that_stops_is_a_read_failure_not_an_end_of_file(camera, mjpeg) -> None:
    cam = opened(camera, source=mjpeg.url, timeout_s=2)
    assert cam.image_size_px() == (W, H)
    first = cam.grab()
    assert first.image.shape == (H, W) and "frame_index" not in first.meta
    assert np.abs(first.image.astype(int) - pattern(0)).max() < 40  # JPEG: close, not exact
    with pytest.raises(TransportError) as err:
        for _ in range(40):
            cam.grab()
    assert f"device 'cam': grab: {mjpeg.url} gave no frame (backend FFMPEG" in str(err.value)
    cam.close()


# ------------------------------------------------------------------ pure parts
@pytest.mark.parametrize(
    ("source", "api", "kind", "target"),
    [
        (0, "any", "index", 0),
        ("rtsp://10.0.0.5:554/cam", "any", "url", "rtsp://10.0.0.5:554/cam"),
        ("videotestsrc ! appsink", "gstreamer", "pipeline", "videotestsrc ! appsink"),
        ("takes/a.avi", "any", "path", "RECIPE/takes/a.avi"),
        ("/dev/video2", "v4l2", "path", "/dev/video2"),
    ],
    ids=["index", "url", "pipeline", "relative-path", "device-node"],
)
def test_sources_are_classified(tmp_path, source, api, kind, target) -> None:
    got = resolve_source(source, api, tmp_path)
    assert got.kind == kind
    expected = target.replace("RECIPE", str(tmp_path.resolve())) if isinstance(target, str) else target
    assert got.target == expected


def test_to_gray_accepts_gray_bgr_bgra_and_refuses_the_rest() -> None:
    gray = pattern(1)
    np.testing.assert_array_equal(to_gray(gray[:, :, None]), gray)
    bgra = cv2.cvtColor(colour(1), cv2.COLOR_BGR2BGRA)
    np.testing.assert_array_equal(to_gray(bgra), cv2.cvtColor(colour(1), cv2.COLOR_BGR2GRAY))
    with pytest.raises(ValueError, match="float32"):
        to_gray(gray.astype(np.float32))
    with pytest.raises(ValueError, match="shape"):
        to_gray(np.zeros((2, 3, 4, 5), np.uint8))


@pytest.mark.parametrize(
    "params",
    [
        {"source": "a.avi", "fps": 3},
        {"source": ""},
        {"source": 0, "flush_frames": -1},
        {"source": 0, "api": "vfw"},
    ],
    ids=["unknown-field", "empty-source", "negative-flush", "unknown-api"],
)
def test_bad_params_are_refused(params) -> None:
    with pytest.raises(ValidationError):
        OpenCVCameraParams.model_validate(params)


# ------------------------------------------------------------------ the CLI
def test_a_recipe_grabs_from_a_video_through_the_cli(tmp_path, clip, rerun_env) -> None:
    recipe = tmp_path / "replay.yaml"
    recipe.write_text(
        "name: replay\n"
        "devices:\n"
        "  cam: {use: opencv.camera, with: {source: clip.avi, flush_frames: 1}}\n"
        "steps:\n"
        "  - {id: shot, use: grab, with: {camera: cam}}\n"
        "  - {id: again, use: grab, with: {camera: cam}}\n",
        encoding="utf-8",
    )
    res = run_cli("run", str(recipe), "--json", "--logs", str(tmp_path / "logs"), HOME=rerun_env["HOME"])
    assert res.returncode == 0, res.stdout + res.stderr
    run_dir = Path(res.json()["run_dir"])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "succeeded"
    assert summary["steps"]["shot"]["width_px"] == W and summary["steps"]["shot"]["height_px"] == H
    assert summary["steps"]["again"]["mean"] == pytest.approx(float(pattern(3).mean()))
