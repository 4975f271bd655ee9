"""The viewer launcher, for real: the rerun web viewer subprocess and the .rrd HTTP server.

``rerun`` runs under a temporary HOME where ``rerun analytics disable`` was run once, so the
first-run analytics notice never prints and the user's config is untouched. The native viewer
needs a display, so only its refusal without one is tested; the browser screenshot test is a
later issue's.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import psutil
import pytest
from support import eventually

from microalign.engine._core.errors import MicroalignError
from microalign.plugins.recorder.viewer import WebServer, open_viewer, serve_web


@pytest.fixture
def quiet_home(rerun_home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOME", str(rerun_home))


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real recording, written by the recorder (in a subprocess: this module stays rerun-free)."""
    run_dir = tmp_path_factory.mktemp("run")
    code = f"""
import time
from pathlib import Path
import numpy as np
from microalign.engine import values as v
from microalign.engine._core.events import RunInfo, StepInfo, StepResult
from microalign.plugins.recorder import observer as recorder
run = RunInfo("web-1", "t", Path({str(run_dir)!r}), False, time.time(), cameras=("L",))
recorder.microalign_run_started(run)
step = StepInfo("grab", "grab", 0)
recorder.microalign_value_logged(run, step, v.Image("L", np.arange(64 * 48, dtype=np.uint16)))
recorder.microalign_step_finished(run, step, StepResult("ok", 0.1))
recorder.microalign_run_finished(run, {{"status": "succeeded"}})
"""
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    return run_dir / "run.rrd"


def get(url: str, origin: str | None = None) -> tuple[int, dict[str, str], bytes]:
    assert url.startswith("http://127.0.0.1:")
    request = urllib.request.Request(url, headers={"Origin": origin} if origin else {})  # noqa: S310
    with urllib.request.urlopen(request, timeout=10) as resp:  # noqa: S310 (checked above)
        return resp.status, dict(resp.headers), resp.read()


def family(server: WebServer) -> list[psutil.Process]:
    root = psutil.Process(server.pid)
    return [root, *root.children(recursive=True)]


def assert_gone(procs: list[psutil.Process]) -> None:
    alive = [p for p in procs if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    assert not alive, alive


def refused(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


def test_serves_the_viewer_and_the_recording_then_stops_everything(rrd: Path, quiet_home: None) -> None:
    with serve_web(rrd) as server:
        server.wait_ready(30)
        procs = family(server)
        binaries = [p for p in procs if Path(p.exe()).name == "rerun" and "rerun_cli" in p.exe()]
        assert binaries, [p.exe() for p in procs]  # the real binary, not only the Python shim
        status, headers, page = get(f"http://127.0.0.1:{server.web_port}/")
        assert status == 200
        assert headers["Content-Type"].startswith("text/html")
        assert b"<html" in page.lower()
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(server.url).query)
        assert query["url"] == [server.data_url]
        assert server.data_url == f"http://127.0.0.1:{server.data_port}/run.rrd"
        assert get(server.url)[0] == 200
        viewer = f"http://127.0.0.1:{server.web_port}"
        status, headers, body = get(server.data_url, origin=viewer)
        assert status == 200
        assert headers["Access-Control-Allow-Origin"] == viewer  # the viewer's page may read it
        assert body == rrd.read_bytes()
        # another page the user has open may not: no header, and the browser keeps the data from it
        _, headers, _ = get(server.data_url, origin="http://evil.example")
        assert "Access-Control-Allow-Origin" not in headers
        with pytest.raises(urllib.error.HTTPError) as missing:
            get(f"http://127.0.0.1:{server.data_port}/../../etc/passwd")
        assert missing.value.code == 404
        missing.value.close()  # an HTTPError holds the response's socket
        # A viewer with no file idles (serving the file from the CLI keeps a core at 100 %).
        assert sum(p.cpu_percent(1.0) for p in binaries) < 80
    assert_gone(procs)
    assert refused(server.web_port)
    assert refused(server.data_port)
    server.stop()  # idempotent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_two_viewers_at_once_on_the_ports_asked_for(rrd: Path, quiet_home: None) -> None:
    web, data = free_port(), free_port()
    with serve_web(rrd, web, data) as first, serve_web(rrd) as second:
        first.wait_ready(30)
        second.wait_ready(30)  # each has its own gRPC port: 9876 is nobody's to take
        assert (first.web_port, first.data_port) == (web, data)
        assert first.url.startswith(f"http://127.0.0.1:{web}/?url=http%3A%2F%2F127.0.0.1%3A{data}")
        assert get(second.data_url)[2] == get(first.data_url)[2]
        procs = family(first) + family(second)
    assert_gone(procs)


def test_a_taken_port_is_reported_with_the_viewers_reason(rrd: Path, quiet_home: None) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with serve_web(rrd, web_port=port) as server:
            with pytest.raises(MicroalignError, match="exited with code") as err:
                server.wait_ready(30)
            assert "in use" in str(err.value)
        assert not psutil.pid_exists(server.pid)  # exited and reaped
        with pytest.raises(MicroalignError, match=f"cannot serve .* on 127.0.0.1:{port}"):
            serve_web(rrd, data_port=port)


def test_missing_recording_and_missing_display_are_user_errors(
    tmp_path: Path, rrd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(MicroalignError, match="no such recording"):
        serve_web(tmp_path / "run.rrd")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    start = time.monotonic()
    with pytest.raises(MicroalignError, match="--web"):
        open_viewer(rrd)
    assert time.monotonic() - start < 1.0


def test_the_launcher_imports_no_rerun() -> None:
    code = "import sys, microalign.plugins.recorder.viewer; print('rerun' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr


@pytest.mark.parametrize("sigint", ["default", "ignored"])
def test_a_killed_caller_leaves_no_viewer_behind(rrd: Path, quiet_home: None, sigint: str) -> None:
    """Killed without stop(), the caller takes the viewer with it, also when it was started with
    SIGINT ignored (nohup, a script's background job): that is inherited through exec, and the
    viewer's shim would ignore the signal meant to stop it."""
    code = f"""
import os, signal
from pathlib import Path
import psutil
from microalign.plugins.recorder.viewer import serve_web
if {sigint == "ignored"}:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
server = serve_web(Path({str(rrd)!r}))
server.wait_ready(30)
shim = psutil.Process(server.pid)
print(*[p.pid for p in [shim, *shim.children(recursive=True)]], flush=True)
os.kill(os.getpid(), signal.SIGKILL)  # no stop(), no atexit
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == -9, out.stderr
    pids = [int(pid) for pid in out.stdout.split()]
    assert len(pids) >= 2  # the shim and the real binary

    def running(pid: int) -> bool:
        try:
            return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    eventually(  # a loaded machine takes its time; what matters is that they go
        lambda: not any(map(running, pids)),
        timeout_s=30,
        what=lambda: f"the viewer's processes to end (still running: {[p for p in pids if running(p)]})",
    )
