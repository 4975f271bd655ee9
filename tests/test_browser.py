"""The recording in a real browser: ``microalign replay RUN_DIR --web``, opened in Debian's
headless Chromium driven over the DevTools protocol, must show the run's camera frames.

A run of ``recipes/bench_tour.yaml`` grabs one frame from each simulated camera (1280 x 960,
grey, a bright field with the dark rim of the 500 um sphere arcing across it). The screenshot
check finds each camera view as a large 4:3 rectangle of neutral grey pixels (the viewer's own
chrome is white with thin dark text, a loading page is near uniform), then checks what it shows
against the run: its mean grey against the frame's recorded mean, and a circle fitted to its
dark pixels against the simulator's truth for the sphere's outline in that camera. The viewer
with no recording must give no camera view at all, so the check is shown to discriminate.

Chromium renders through SwiftShader (no GPU): a full render takes 10-25 s on two busy cores.
"""

from __future__ import annotations

import base64
import contextlib
import http.client
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import websocket
from support import ROOT, Cli, cli_env, eventually, run_cli

CHROMIUM = shutil.which("chromium")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        CHROMIUM is None,
        reason="Debian's chromium is not installed (`apt-get install chromium`; .ci/run does)",
    ),
]

CAMERAS = ("L", "R")  # the blueprint puts cam_l left of cam_r
DEADLINE_S = 90.0
POLL_S = 1.0
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--remote-allow-origins=*",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1600,1000",
)


# --- what a screenshot shows -------------------------------------------------------------------


@dataclass(frozen=True)
class CameraView:
    """One camera image as drawn in a screenshot, measured in the frame's own pixels."""

    box: tuple[int, int, int, int]  # x, y, width, height in the screenshot
    mean_grey: float
    grey_std: float  # spread of the grey levels: a uniform patch is no camera frame
    dark_fraction: float  # of the view's pixels darker than DARK
    circle_px: tuple[float, float, float]  # centre u, v and radius fitted to the dark pixels


NEUTRAL = 8  # max - min over B, G, R: a grey pixel
BRIGHTEST = 235  # above: the viewer's white and near-white chrome
DARK = 100  # the sphere's rim in the simulated frames is about 40


def grey_mask(bgr: np.ndarray) -> np.ndarray:
    """Pixels that are neutral grey (R ≈ G ≈ B) and not near white: uint8 0/1, shape (h, w)."""
    pixels = bgr.astype(np.int16)
    neutral = pixels.max(axis=2) - pixels.min(axis=2) <= NEUTRAL
    return (neutral & (pixels.mean(axis=2) <= BRIGHTEST)).astype(np.uint8)


def camera_views(bgr: np.ndarray, frame_size_px: tuple[int, int]) -> list[CameraView]:
    """The camera images drawn in a screenshot (BGR, shape (h, w, 3)), left to right.

    A view is a connected region of grey pixels, after an opening that removes text strokes and
    thin lines, that fills its bounding box, covers at least 1 % of the screenshot and has the
    frame's aspect ratio within 5 %. Its dark pixels (the sphere's rim) are mapped to frame
    pixels (u right, v down, centre of the top-left pixel at 0, 0) and fitted with a circle
    (algebraic least squares: u² + v² = a u + b v + c).
    """
    width_px, height_px = frame_size_px
    opened = cv2.morphologyEx(grey_mask(bgr), cv2.MORPH_OPEN, np.ones((7, 7), np.uint8))
    count, _, stats, _ = cv2.connectedComponentsWithStats(opened)
    lum = bgr.astype(np.float64).mean(axis=2)
    views = []
    for x, y, w, h, area in stats[1:count]:
        if area < 0.01 * opened.size or area < 0.9 * w * h:
            continue
        if abs((w / h) / (width_px / height_px) - 1) > 0.05:
            continue
        view = lum[y : y + h, x : x + w]
        rows, cols = np.nonzero(view < DARK)
        circle = (float("nan"),) * 3
        if rows.size >= 20:
            scale = width_px / w
            u, v = (cols + 0.5) * scale - 0.5, (rows + 0.5) * scale - 0.5
            design = np.column_stack([u, v, np.ones_like(u)])
            (a, b, c), *_ = np.linalg.lstsq(design, u**2 + v**2, rcond=None)
            circle = (a / 2, b / 2, float(np.sqrt(c + (a / 2) ** 2 + (b / 2) ** 2)))
        views.append(
            CameraView(
                (int(x), int(y), int(w), int(h)),
                float(view.mean()),
                float(view.std()),
                rows.size / view.size,
                (float(circle[0]), float(circle[1]), float(circle[2])),
            )
        )
    return sorted(views, key=lambda view: view.box[0])


def shows_the_run(views: list[CameraView], run: dict[str, Any]) -> list[str]:
    """What in ``views`` disagrees with the run's record; empty when the screenshot shows it."""
    if len(views) != len(CAMERAS):
        return [f"{len(views)} camera views, expected {len(CAMERAS)}: {views}"]
    problems = []
    for camera, view in zip(CAMERAS, views, strict=True):
        truth = run["truth"]["cameras"][camera]
        width_px = truth["image_size_px"][0]
        recorded = run["steps"][f"shot_{camera.lower()}"]["mean"]
        if view.grey_std < 10:
            problems.append(f"{camera}: grey levels spread by {view.grey_std:.1f} only (std)")
        if abs(view.mean_grey - recorded) > 8:
            problems.append(f"{camera}: mean grey {view.mean_grey:.1f}, the frame's is {recorded:.1f}")
        u, v, r = view.circle_px
        (tu, tv), radii = truth["sphere_centre_px"], truth["sphere_radius_px"]
        tr = sum(radii) / len(radii)
        if not (np.hypot(u - tu, v - tv) <= 0.03 * width_px and abs(r - tr) <= 0.03 * tr):
            problems.append(
                f"{camera}: dark rim fits a circle at ({u:.0f}, {v:.0f}) px, radius {r:.0f} px;"
                f" the sphere's outline is at ({tu:.0f}, {tv:.0f}) px, radius {tr:.0f} px"
            )
    return problems


def nearly_same(a: np.ndarray, b: np.ndarray) -> bool:
    """At most 0.1 % of the pixels differ by more than 8 levels in some channel."""
    if a.shape != b.shape:
        return False
    changed = (np.abs(a.astype(np.int16) - b.astype(np.int16)).max(axis=2) > 8).mean()
    return bool(changed <= 0.001)


# --- Chromium over the DevTools protocol -------------------------------------------------------


class DevTools:
    """Commands to one page target over its websocket; events (Page.enable) are dropped."""

    def __init__(self, ws: websocket.WebSocket) -> None:
        self._ws = ws
        self._last_id = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._last_id += 1
        self._ws.send(json.dumps({"id": self._last_id, "method": method, "params": params}))
        while True:
            reply = json.loads(self._ws.recv())
            if reply.get("id") == self._last_id:
                assert "error" not in reply, f"{method}: {reply['error']}"
                return dict(reply["result"])

    def app_state(self) -> str:
        """``loading``, ``started`` or ``panicked: MESSAGE`` (the page sets ``window._handle``
        once the viewer runs)."""
        expression = (
            "(() => { const h = window._handle; if (!h) return 'loading';"
            " return h.has_panicked() ? 'panicked: ' + h.panic_message() : 'started'; })()"
        )
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return str(result["result"].get("value", "loading"))

    def screenshot(self) -> tuple[bytes, np.ndarray]:
        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert bgr is not None, "Page.captureScreenshot gave no PNG"
        return png, bgr


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def get_json(port: int, path: str) -> Any:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request("GET", path)
        return json.loads(conn.getresponse().read())
    finally:
        conn.close()


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[DevTools]:
    """A fresh headless Chromium (own profile, own process group) and its page's DevTools."""
    assert CHROMIUM is not None
    port = free_port()
    log = (tmp_path / "chromium.log").open("wb")
    proc = subprocess.Popen(
        [
            CHROMIUM,
            *CHROMIUM_FLAGS,
            f"--remote-debugging-port={port}",
            f"--user-data-dir={tmp_path / 'profile'}",
        ],
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # the browser, its renderers and GPU process: one group to end
    )
    ws = None
    try:

        def page_targets() -> list[dict[str, Any]]:
            with contextlib.suppress(OSError, ValueError, http.client.HTTPException):
                return [t for t in get_json(port, "/json") if t.get("type") == "page"]
            return []

        pages = eventually(
            page_targets,
            timeout_s=30,
            what=f"a DevTools page target of chromium (see {log.name})",
            alive=proc,
        )
        ws = websocket.create_connection(pages[0]["webSocketDebuggerUrl"], timeout=60)
        page = DevTools(ws)
        page.call("Page.enable")
        yield page
    finally:
        if ws is not None:
            ws.close()
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, sig)
            try:
                proc.wait(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # renderers that outlived the browser
        log.close()


def settle(page: DevTools, url: str, shot: Path, accept: Callable[[np.ndarray], list[str]]) -> np.ndarray:
    """Open ``url``; poll screenshots until the viewer has started, two in a row are nearly the
    same and ``accept`` finds nothing wrong in the last. Saves each to ``shot``; returns the last."""
    start = time.monotonic()
    navigated = page.call("Page.navigate", url=url)
    assert "errorText" not in navigated, f"cannot open {url}: {navigated['errorText']}"
    previous = None
    while True:
        time.sleep(POLL_S)
        state = page.app_state()
        png, bgr = page.screenshot()
        shot.write_bytes(png)
        assert not state.startswith("panicked"), f"the viewer crashed ({state}); screenshot: {shot}"
        problems = accept(bgr) if state == "started" else [f"viewer {state}"]
        if previous is not None and nearly_same(previous, bgr) and not problems:
            return bgr
        assert time.monotonic() - start < DEADLINE_S, (
            f"after {DEADLINE_S} s: {'; '.join(problems) or 'still changing'}; last screenshot: {shot}"
        )
        previous = bgr


# --- the run and its viewer --------------------------------------------------------------------


@dataclass(frozen=True)
class Served:
    run: dict[str, Any]
    url: str  # as printed by `microalign replay RUN_DIR --web`


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory, rerun_home: Path) -> Iterator[Served]:
    """A bench_tour dry run, served by ``microalign replay RUN_DIR --web`` until the module ends."""
    logs = tmp_path_factory.mktemp("logs")
    out: Cli = run_cli("run", "recipes/bench_tour.yaml", "--dry-run", "--logs", str(logs), "--json")
    assert out.returncode == 0, out.stderr
    run = out.json()
    err_path = logs / "replay.stderr"
    with (
        err_path.open("w") as err,
        subprocess.Popen(
            [sys.executable, "-m", "microalign.engine", "replay", run["run_dir"], "--web"],
            cwd=ROOT,
            env=cli_env(HOME=str(rerun_home)),  # analytics disabled there: no first-run notice
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        ) as proc,
    ):
        try:
            assert proc.stdout is not None
            url = proc.stdout.readline().strip()  # the CLI waits at most 30 s for the viewer
            assert url.startswith("http://127.0.0.1:"), f"replay printed {url!r}: {err_path.read_text()}"
            yield Served(run, url)
        finally:
            proc.send_signal(signal.SIGTERM)  # the CLI stops its viewer and file server
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err_path.read_text()


def webgl(url: str) -> str:
    # SwiftShader does WebGL2; WebGPU, where Chromium offers it headless, crashes the viewer.
    return url + ("&" if "?" in url else "?") + "renderer=webgl"


@pytest.mark.slow
def test_the_recording_shows_its_camera_frames_in_chromium(
    served: Served, browser: DevTools, tmp_path: Path
) -> None:
    width_px, height_px = served.run["truth"]["cameras"]["L"]["image_size_px"]
    frame_size = (width_px, height_px)
    shot = tmp_path / "recording.png"
    bgr = settle(
        browser, webgl(served.url), shot, lambda img: shows_the_run(camera_views(img, frame_size), served.run)
    )
    views = camera_views(bgr, frame_size)
    assert not shows_the_run(views, served.run), shot
    assert all(0.002 < view.dark_fraction < 0.2 for view in views), (views, shot)
    assert grey_mask(bgr).mean() > 0.15, shot  # two frames of about 450 x 340 px in 1600 x 857


def drawn(bgr: np.ndarray) -> list[str]:
    """Whether the viewer has drawn its page: its light background, where the page under the
    viewer's canvas is near black."""
    light = float((bgr.astype(np.float64).mean(axis=2) >= 240).mean())
    return [] if light > 0.5 else [f"page not drawn yet (light pixels {light:.0%})"]


def test_the_viewer_without_the_recording_shows_no_camera_view(
    served: Served, browser: DevTools, tmp_path: Path
) -> None:
    width_px, height_px = served.run["truth"]["cameras"]["L"]["image_size_px"]
    frame_size = (width_px, height_px)
    shot = tmp_path / "no-recording.png"
    # The same viewer, not told to load run.rrd; without its welcome screen, which shows
    # examples fetched from the network (or a toast saying it could not).
    bare = served.url.partition("?")[0] + "?hide_welcome_screen"
    bgr = settle(browser, webgl(bare), shot, drawn)
    assert camera_views(bgr, frame_size) == [], shot
    assert grey_mask(bgr).mean() < 0.05, shot
