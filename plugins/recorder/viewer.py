"""Opening a run's recording (``run.rrd``) in a Rerun viewer, and repairing a killed run's,
without importing rerun.

``import rerun`` costs about 0.6 s, so the CLI's ``replay`` command drives the ``rerun``
executable of the same environment as a subprocess instead:

- :func:`open_viewer` runs the native viewer on the file and waits for it to close; it needs a
  display.
- :func:`repair_recording` (``microalign repair``) checks a killed run's recording with
  ``rerun rrd verify`` and, if it is cut short, rewrites it with ``rerun rrd optimize`` (the
  footer added, the same data), keeping the original as ``run.rrd.killed``.
- :func:`serve_web` serves the web viewer on 127.0.0.1 for a browser. Rerun's own
  ``rerun --web-viewer FILE.rrd`` keeps a core at 100 % while idle, so the viewer is started
  with no file and the ``.rrd`` is served by a small static HTTP server in this process, which
  the viewer loads through its ``?url=`` parameter (hence the CORS header).

Analytics: the first run of the ``rerun`` CLI for a user prints Rerun's analytics notice. That
notice is the user's to see and answer, so this module never disables analytics on their
behalf; the web viewer's output goes to a private log (shown only when it fails to start), and
the tests run ``rerun`` under a temporary ``HOME`` in which ``rerun analytics disable`` was run.
"""

from __future__ import annotations

import contextlib
import ctypes
import http
import http.client
import http.server
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import IO, Self

from microalign.engine import MicroalignError, RepairedFile

__all__ = ["WebServer", "open_viewer", "repair_recording", "rerun_executable", "serve_web"]

_HOST = "127.0.0.1"  # never the viewer's default 0.0.0.0: a recording is not for the network
_STOP_GRACE_S = 3.0


def rerun_executable() -> Path:
    """The ``rerun`` executable of this environment: beside ``sys.executable`` (the venv's
    ``bin/``, found even when the venv is not activated), else the first on ``PATH``."""
    beside = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if beside.is_file():
        return beside
    found = shutil.which("rerun")
    if found is None:
        raise MicroalignError(
            f"the rerun executable was found neither beside {sys.executable} nor on PATH; "
            "install the project's dependencies (rerun-sdk) in this environment"
        )
    return Path(found)


def repair_recording(rrd: Path) -> RepairedFile | None:
    """A killed run's recording made whole if it can be (the module's docstring); None if the
    run has none."""
    if not rrd.is_file():
        return None
    rerun = str(rerun_executable())

    def verify(path: Path) -> bool:
        done = subprocess.run(
            [rerun, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=600
        )
        return done.returncode == 0

    if verify(rrd):
        return RepairedFile("recording", "complete")
    fixed = rrd.with_name(rrd.name + ".repairing")
    done = subprocess.run(
        [rerun, "rrd", "optimize", str(rrd), "-o", str(fixed)], capture_output=True, text=True, timeout=600
    )
    if done.returncode != 0 or not verify(fixed):
        fixed.unlink(missing_ok=True)
        why = (done.stderr or done.stdout).strip()[:300]
        return RepairedFile("recording", "unrepairable", (f"{rrd.name} could not be repaired: {why}",))
    kept = rrd.with_name(rrd.stem + ".rrd.killed")
    os.replace(rrd, kept)
    os.replace(fixed, rrd)
    return RepairedFile(
        "recording",
        "repaired",
        (f"{rrd.name} repaired by `rerun rrd optimize` (the original kept as {kept.name})",),
    )


def _check_rrd(rrd: Path) -> Path:
    if not rrd.is_file():
        raise MicroalignError(f"{rrd}: no such recording (a run writes run.rrd in its folder)")
    return rrd.resolve()


def open_viewer(rrd: Path) -> int:
    """Open ``rrd`` in Rerun's native viewer and wait until it is closed; return its exit code.

    Raises :class:`MicroalignError` when there is no display (neither ``DISPLAY`` nor
    ``WAYLAND_DISPLAY`` is set): the native viewer cannot start there, use ``--web``.
    """
    rrd = _check_rrd(rrd)
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise MicroalignError(
            "no display for the native viewer (DISPLAY and WAYLAND_DISPLAY are unset); "
            "use `microalign replay RUN_DIR --web` and open the printed URL in a browser"
        )
    proc = subprocess.Popen([str(rerun_executable()), str(rrd)])
    try:
        return proc.wait()
    except KeyboardInterrupt:
        # Ctrl-C reaches the viewer too (same process group); give it a moment to close.
        try:
            return proc.wait(timeout=_STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()


def _answers_http(port: int) -> bool:
    """Whether ``GET /`` on 127.0.0.1:port answers 200 (connection closed in every case: a
    failed ``urlopen`` leaves its socket to the garbage collector and a ResourceWarning)."""
    conn = http.client.HTTPConnection(_HOST, port, timeout=1.0)
    try:
        conn.request("GET", "/")
        return conn.getresponse().status == http.HTTPStatus.OK
    except (OSError, http.client.HTTPException):
        return False
    finally:
        conn.close()


def _die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` asking Linux to send the child SIGINT when its parent dies.

    The viewer has its own session, so a microalign killed without ``stop()`` (SIGTERM, SIGKILL,
    a closed terminal) would leave it running; on SIGINT the shim kills and reaps the binary.
    Linux sends the signal when the *thread* that started the child ends: call
    :func:`serve_web` from a thread that outlives the server (the CLI's main thread).
    """
    if not sys.platform.startswith("linux"):
        return None
    try:  # loaded here, not in the child, where between fork and exec little is safe
        libc = ctypes.CDLL(None, use_errno=True)
        prctl, set_handler = libc.prctl, libc.signal
    except (OSError, AttributeError):
        return None
    set_handler.argtypes, set_handler.restype = [ctypes.c_int, ctypes.c_void_p], ctypes.c_void_p
    pr_set_pdeathsig = 1

    def preexec() -> None:
        # An ignored SIGINT is inherited through exec (microalign started with nohup, or as a
        # background job of a script): the shim would ignore the signal meant to stop it.
        set_handler(int(signal.SIGINT), None)  # SIG_DFL
        prctl(pr_set_pdeathsig, int(signal.SIGINT), 0, 0, 0)

    return preexec


def _free_port() -> int:
    # The port can in principle be taken between here and its use; a viewer that fails to bind
    # exits at once, which wait_ready() reports with the viewer's own message.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((_HOST, 0))
        return int(s.getsockname()[1])


class _OneFileHandler(http.server.BaseHTTPRequestHandler):
    """Serves exactly one file at ``/<name>``, to the viewer's page: a browser is told it may read
    it only from the viewer's own origin (``Access-Control-Allow-Origin`` is that origin, never
    ``*``, so another web page the user has open cannot fetch the recording from localhost)."""

    server: _OneFileServer

    def _allow_origin(self) -> None:
        origin = self.headers.get("Origin")
        if origin is not None and origin in self.server.origins:
            self.send_header("Access-Control-Allow-Origin", origin)
            self.send_header("Vary", "Origin")

    def _headers(self, code: int, length: int, ctype: str) -> None:
        self.send_response(code)
        self._allow_origin()
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(length))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()

    def _serve(self, body: bool) -> None:
        if urllib.parse.urlsplit(self.path).path != self.server.url_path:
            msg = b"not found\n"
            self._headers(404, len(msg), "text/plain")
            if body:
                self.wfile.write(msg)
            return
        with self.server.file.open("rb") as f:
            size = os.fstat(f.fileno()).st_size
            self._headers(200, size, "application/octet-stream")
            left = size if body else 0  # no more than announced, should the file grow
            with contextlib.suppress(ConnectionError):  # the browser may cancel a load
                while left > 0 and (chunk := f.read(min(left, 1 << 20))):
                    self.wfile.write(chunk)
                    left -= len(chunk)

    def do_GET(self) -> None:
        self._serve(body=True)

    def do_HEAD(self) -> None:
        self._serve(body=False)

    def do_OPTIONS(self) -> None:
        self.send_response(204)
        self._allow_origin()
        self.send_header("Access-Control-Allow-Methods", "GET, HEAD, OPTIONS")
        self.send_header("Access-Control-Allow-Headers", "*")
        self.end_headers()

    def log_message(self, format: str, *args: object) -> None:
        pass  # one line per request would drown the URL the user needs


class _OneFileServer(http.server.ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, port: int, file: Path) -> None:
        self.file = file
        self.url_path = "/" + urllib.parse.quote(file.name)
        self.origins: frozenset[str] = frozenset()  # the web viewer's, once its port is known
        super().__init__((_HOST, port), _OneFileHandler)


class WebServer:
    """A running web viewer (``rerun`` subprocess) plus the HTTP server of one ``.rrd``.

    ``url`` is what a browser opens. Use as a context manager, or call :meth:`stop`.
    """

    def __init__(
        self, proc: subprocess.Popen[bytes], log: IO[bytes], files: _OneFileServer, web_port: int
    ) -> None:
        self._proc = proc
        self._log = log
        self._http = files
        self._thread = threading.Thread(target=files.serve_forever, name="microalign-rrd-http", daemon=True)
        self._thread.start()
        self.web_port = web_port
        """Port of the viewer's page on 127.0.0.1."""
        self.data_port = int(files.server_address[1])
        """Port of the HTTP server of the ``.rrd`` on 127.0.0.1."""
        self.data_url = f"http://{_HOST}:{self.data_port}{files.url_path}"
        """Where the ``.rrd`` is served (any origin may read it)."""
        self.url = f"http://{_HOST}:{web_port}/?url={urllib.parse.quote(self.data_url, safe='')}"
        """The page to open: the viewer, told to load :attr:`data_url`."""
        self.pid = proc.pid
        """Process id (and process group id) of the launched ``rerun``."""

    def wait_ready(self, timeout_s: float = 15.0) -> None:
        """Return once the viewer's page answers HTTP 200 (polling every 0.1 s).

        Raises :class:`MicroalignError` if the viewer exits first (a port taken, say) or does
        not answer within ``timeout_s`` seconds.
        """
        page = f"http://{_HOST}:{self.web_port}/"
        deadline = time.monotonic() + timeout_s
        while True:
            code = self._proc.poll()
            if code is not None:
                raise MicroalignError(
                    f"the rerun web viewer exited with code {code} before serving {page}:\n"
                    + self._log_tail()
                )
            if _answers_http(self.web_port):
                return
            if time.monotonic() > deadline:
                raise MicroalignError(
                    f"the rerun web viewer did not answer at {page} within {timeout_s} s:\n"
                    + self._log_tail()
                )
            time.sleep(0.1)

    def _log_tail(self, max_bytes: int = 4000) -> str:
        # pread: the child writes through the same open file, so its offset must not move.
        with contextlib.suppress(OSError, ValueError):
            fd = self._log.fileno()
            size = os.fstat(fd).st_size
            tail = os.pread(fd, max_bytes, max(0, size - max_bytes))
            return tail.decode("utf-8", "replace").strip() or "(no output)"
        return "(no output)"

    def stop(self) -> None:
        """Stop the viewer and every process it started, and the HTTP server. Idempotent."""
        if self._proc.returncode is None:
            # SIGINT first: the venv's `rerun` is a Python shim whose child is the real binary;
            # on SIGINT the shim kills and reaps that child before exiting, where SIGTERM would
            # kill the shim at once and leave the binary to whoever adopts it.
            for sig in (signal.SIGINT, signal.SIGKILL):
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(self._proc.pid, sig)
                try:
                    self._proc.wait(timeout=_STOP_GRACE_S)
                    break
                except subprocess.TimeoutExpired:
                    continue
        # Anything of the group still alive (a binary that ignored SIGINT) goes too.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self._proc.pid, signal.SIGKILL)
        if self._thread.is_alive():
            self._http.shutdown()
            self._thread.join()
        self._http.server_close()
        with contextlib.suppress(OSError):
            self._log.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


def serve_web(rrd: Path, web_port: int | None = None, data_port: int | None = None) -> WebServer:
    """Serve ``rrd`` to a browser: the Rerun web viewer on ``127.0.0.1:web_port`` and the file
    on ``127.0.0.1:data_port`` (free ports when ``None``). Returns at once; call
    :meth:`WebServer.wait_ready` before printing :attr:`WebServer.url`.

    Raises :class:`MicroalignError` when the file is missing, ``rerun`` is not installed or the
    data port cannot be bound. Call it from a thread that outlives the server (on Linux the
    viewer is told to quit when that thread ends, so a killed caller leaves no viewer behind).
    """
    rrd = _check_rrd(rrd)
    exe = rerun_executable()
    try:
        files = _OneFileServer(data_port or 0, rrd)
    except OSError as exc:
        raise MicroalignError(f"cannot serve {rrd} on {_HOST}:{data_port}: {exc}") from exc
    port = web_port or _free_port()
    files.origins = frozenset({f"http://{_HOST}:{port}", f"http://localhost:{port}"})
    # The viewer also hosts a gRPC proxy, by default on 9876: a second replay, or a live
    # viewer, would make it exit with "address in use", so it gets a free port of its own.
    # --serve-web, not --web-viewer: the latter also opens the system's browser on the proxy.
    cmd = [
        str(exe),
        "--serve-web",
        "--bind",
        _HOST,
        "--web-viewer-port",
        str(port),
        "--port",
        str(_free_port()),
    ]
    log = tempfile.TemporaryFile(prefix="microalign-rerun-web-")  # noqa: SIM115 (owned by WebServer)
    try:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: stop() ends the shim and binary
            preexec_fn=_die_with_parent(),
        )
    except OSError as exc:
        files.server_close()
        log.close()
        raise MicroalignError(f"cannot start {exe}: {exc}") from exc
    return WebServer(proc, log, files, port)
