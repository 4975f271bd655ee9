"""The control socket of a run (``engine/_core/ctl.py``): real Unix sockets in tmp_path, no mocks.

Covers the round trip, the owner-only file, paths too long for ``sockaddr_un``, every message
``request()`` gives when the run cannot answer, malformed and hostile clients (the server answers
them and serves on), concurrency, closing, and stale or doubly served sockets.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import stat
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from microalign.engine._core.ctl import SOCKET_NAME, ControlServer, request
from microalign.engine._core.errors import MicroalignError

Handler = Callable[[dict[str, Any]], dict[str, Any]]
NOBODY = 65534


def echo(req: dict[str, Any]) -> dict[str, Any]:
    if req["command"] == "fail":
        raise ValueError("boom")
    return {"ok": True, "echo": req}


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    path = tmp_path / "run"
    path.mkdir()
    return path


@pytest.fixture
def serve(run_dir: Path) -> Iterator[Callable[..., ControlServer]]:
    """Start a server (echo by default) on ``run_dir``; every one is closed after the test."""
    servers: list[ControlServer] = []

    def start(handle: Handler = echo, directory: Path = run_dir) -> ControlServer:
        server = ControlServer(directory, handle)
        servers.append(server)
        server.start()
        return server

    yield start
    for server in servers:
        server.close()


def at(run_dir: Path, call: Callable[[str], None]) -> None:
    """``sock.bind`` or ``sock.connect`` to ``run_dir/control.sock`` whatever its length."""
    fd = os.open(run_dir, os.O_RDONLY | os.O_DIRECTORY)
    try:
        call(f"/proc/self/fd/{fd}/{SOCKET_NAME}")
    finally:
        os.close(fd)


def raw_socket(run_dir: Path) -> socket.socket:
    """A client socket connected to ``run_dir/control.sock`` by hand."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(5.0)
    at(run_dir, sock.connect)
    return sock


def listener(run_dir: Path) -> socket.socket:
    """A bare listening socket at ``run_dir/control.sock``: a server that is not ours."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    at(run_dir, sock.bind)
    sock.listen(1)
    return sock


def read_reply(sock: socket.socket) -> dict[str, Any]:
    with sock.makefile("rb") as f:
        reply: dict[str, Any] = json.loads(f.readline())
    return reply


def dead_socket_file(run_dir: Path) -> None:
    """Leave a socket file nobody listens on, as a killed run does."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        at(run_dir, sock.bind)


def failure(run_dir: Path, command: str = "status", **kwargs: Any) -> str:
    with pytest.raises(MicroalignError) as info:
        request(run_dir, command, **kwargs)
    return str(info.value)


def as_nobody(run_dir: Path, raw: bool = False) -> str:
    """``request(".", "status")`` from a forked child running as uid 65534 in ``run_dir``: its
    reply as JSON, or its error message. ``raw``: a bare socket exchange instead (a client that
    does not check whom it talks to), its reply line as it came."""
    read_fd, write_fd = os.pipe()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # 3.12+: fork with threads running
        pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        code = 1
        try:
            os.chdir(run_dir)  # as root: the child needs no access to tmp_path's parents
            os.setgroups([])
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            if raw:
                with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
                    sock.settimeout(10.0)
                    sock.connect("control.sock")
                    # the server may refuse and close before the line is sent: its answer waits
                    with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                        sock.sendall(b'{"command": "status"}\n')
                    out = sock.makefile("rb").readline().decode().strip()
            else:
                try:
                    out = json.dumps(request(Path("."), "status", timeout_s=10.0))
                except MicroalignError as exc:
                    out = str(exc)
            code = 0
        except BaseException as exc:  # said to the parent's assertion, not lost with the child
            out = f"the child failed: {exc!r}"
        finally:
            os.write(write_fd, out.encode())
            os._exit(code)
    os.close(write_fd)
    with os.fdopen(read_fd, "rb") as f:
        out = f.read().decode()
    assert os.waitpid(pid, 0)[1] == 0, out
    return out


def test_round_trip(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    server = serve()
    assert server.path == run_dir / SOCKET_NAME
    reply = request(run_dir, "pause", reason="operator", n=3)
    assert reply == {"ok": True, "echo": {"command": "pause", "reason": "operator", "n": 3}}
    thread = next(t for t in threading.enumerate() if t.name == "microalign-ctl")
    assert thread.daemon


def test_socket_file_is_owner_only(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    old = os.umask(0o002)  # a permissive umask: the file must be owner-only all the same
    try:
        server = serve()
        assert os.umask(0o002) == 0o002  # start() gave the umask back
    finally:
        os.umask(old)
    mode = os.lstat(server.path).st_mode
    assert stat.S_ISSOCK(mode)
    assert stat.S_IMODE(mode) == 0o600


def test_path_too_long_for_sockaddr_un(serve: Callable[..., ControlServer], tmp_path: Path) -> None:
    deep = tmp_path
    while len(str(deep)) < 200:
        deep = deep / ("d" * 40)
    deep.mkdir(parents=True)
    assert len(os.fsencode(deep / SOCKET_NAME)) > 108
    server = serve(directory=deep)
    assert stat.S_IMODE(os.lstat(server.path).st_mode) == 0o600
    assert request(deep, "status")["echo"] == {"command": "status"}
    server.close()
    assert not server.path.exists()
    assert failure(deep).startswith(f"{deep}: no control socket")
    dead_socket_file(deep)  # and a stale file at a long path is taken over
    assert failure(deep).endswith("(its control socket is stale: the process is gone)")
    again = serve(directory=deep)
    assert request(deep, "status")["ok"] is True
    again.close()


def test_finished_run(run_dir: Path) -> None:
    (run_dir / "summary.json").write_text(json.dumps({"status": "succeeded"}))
    assert failure(run_dir) == f"{run_dir}: the run has finished (status succeeded)"


def test_run_never_started_or_killed(run_dir: Path) -> None:
    assert failure(run_dir) == (
        f"{run_dir}: no control socket: the run is not running "
        "(not started, or killed; `microalign repair` salvages a killed run)"
    )


def test_stale_socket(run_dir: Path) -> None:
    dead_socket_file(run_dir)
    assert failure(run_dir) == (
        f"{run_dir}: the run is not running any more (its control socket is stale: the process is gone)"
    )


def test_no_answer_in_time(run_dir: Path) -> None:
    with listener(run_dir):  # listens, never accepts
        started = time.monotonic()
        assert failure(run_dir, timeout_s=0.3) == f"{run_dir}: the run did not answer within 0.3 s"
        assert time.monotonic() - started < 2.0


@pytest.mark.parametrize(
    ("sent", "shown"),
    [
        (b"[1, 2]\n", "got b'[1, 2]'"),
        (b"hello\n", "got b'hello'"),
        (b"", "it closed the connection without answering"),
    ],
    ids=["array", "not-json", "nothing"],
)
def test_reply_not_an_object(run_dir: Path, sent: bytes, shown: str) -> None:
    with listener(run_dir) as fake:
        fake.settimeout(5.0)

        def answer() -> None:
            conn, _ = fake.accept()
            with conn:
                conn.recv(1024)
                conn.sendall(sent)

        thread = threading.Thread(target=answer)
        thread.start()
        try:
            assert failure(run_dir) == f"{run_dir}: the run's reply is not a JSON object ({shown})"
        finally:
            thread.join(5)


def test_not_a_directory(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    assert failure(tmp_path / "file") == f"{tmp_path / 'file'}: not a directory: give the folder of a run"
    assert failure(tmp_path / "gone") == f"{tmp_path / 'gone'}: no such directory: give the folder of a run"


def test_permission_denied(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    server = serve()
    why = "only the user who started the run can control it"
    if os.geteuid() != 0:
        server.path.chmod(0o000)
        expected = f"{run_dir}: permission denied on the control socket {server.path}: {why}"
        assert failure(run_dir) == expected
    else:  # root passes permission bits: ask as another user
        run_dir.chmod(0o711)
        expected = f".: permission denied on the control socket {SOCKET_NAME}: {why}"
        assert as_nobody(run_dir) == expected
    server.path.chmod(0o600)
    assert request(run_dir, "status")["ok"] is True


@pytest.mark.skipif(os.geteuid() != 0, reason="acting as another uid needs root")
def test_other_uid_is_refused(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    server = serve()
    run_dir.chmod(0o711)
    server.path.chmod(0o666)  # let the other user connect: SO_PEERCRED must still stop it
    assert json.loads(as_nobody(run_dir, raw=True)) == {
        "ok": False,
        "error": f"refused: uid {NOBODY} is not the owner of this run (uid 0)",
    }
    assert request(run_dir, "status")["ok"] is True


def test_a_client_talks_only_to_a_server_of_its_own(
    serve: Callable[..., ControlServer], run_dir: Path
) -> None:
    """Another user's socket in a run folder (one others could write to): ``ctl`` refuses to talk
    to it, so a spoofed server can neither take a command nor fake an answer to it."""
    seen: list[dict[str, object]] = []
    server = serve(lambda req: seen.append(req) or {"ok": True})
    run_dir.chmod(0o711)
    server.path.chmod(0o666)
    assert as_nobody(run_dir) == (
        f".: the control socket control.sock is served by uid 0, not by you (uid {NOBODY}): refusing to "
        "talk to it (another user's process?); nothing was sent"
    )
    assert seen == []


@dataclass(frozen=True)
class Malformed:
    id: str
    sent: bytes
    error: str  # the whole message, or its start when ``prefix``
    prefix: bool = False


MALFORMED = [
    Malformed(
        "garbage", b"\x00\x01garbage}{\n", "request is not JSON: Expecting value: line 1 column 1 (char 0)"
    ),
    Malformed(
        "invalid-utf8",
        b'{"command": "\xff\xfe"}\n',
        "request is not valid UTF-8 (invalid start byte at byte 13)",
    ),
    Malformed("array", b'["status"]\n', 'request must be a JSON object, got ["status"]'),
    Malformed("null", b"null\n", "request must be a JSON object, got null"),
    Malformed("no-command", b'{"cmd": "status"}\n', 'request needs a string "command" (it has none)'),
    Malformed("number-command", b'{"command": 3}\n', 'request needs a string "command" (got 3)'),
    Malformed("null-command", b'{"command": null}\n', 'request needs a string "command" (got null)'),
    Malformed(
        "too-long",
        b'{"command": "status", "pad": "' + b"x" * 70 * 1024 + b'"}\n',
        "request line longer than 65536 bytes",
    ),
    Malformed("no-newline", b'{"command": "status"}', "request ended without a newline"),
    Malformed("empty", b"", "empty request"),
    Malformed(
        "deep-nesting", b"[" * 50_000 + b"\n", "request is not JSON: maximum recursion depth", prefix=True
    ),
    Malformed("blank-line", b"\n", "request is not JSON: Expecting value: line 1 column 1 (char 0)"),
]


@pytest.mark.parametrize("case", MALFORMED, ids=[c.id for c in MALFORMED])
def test_malformed_request(serve: Callable[..., ControlServer], run_dir: Path, case: Malformed) -> None:
    serve()
    with raw_socket(run_dir) as sock:
        sock.sendall(case.sent)
        sock.shutdown(socket.SHUT_WR)  # still there to read the answer
        reply = read_reply(sock)
    assert reply["ok"] is False
    assert reply["error"].startswith(case.error) if case.prefix else reply["error"] == case.error
    assert request(run_dir, "status")["ok"] is True  # and the server serves on


def test_silent_client_does_not_block_the_server(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    serve()
    with raw_socket(run_dir) as silent:
        time.sleep(0.05)  # the server is now waiting on the silent client
        started = time.monotonic()
        assert request(run_dir, "status", timeout_s=3.0)["ok"] is True
        assert time.monotonic() - started < 3.0
        assert read_reply(silent) == {"ok": False, "error": "no complete request line within 2 s"}


def test_trickling_client_meets_the_deadline(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    serve()
    with raw_socket(run_dir) as sock:
        started = time.monotonic()
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            for byte in b'{"command": "status"':  # one byte at a time, never the newline
                sock.send(bytes([byte]))
                time.sleep(0.15)
        assert read_reply(sock) == {"ok": False, "error": "no complete request line within 2 s"}
        assert 1.9 < time.monotonic() - started < 2.9
    assert request(run_dir, "status")["ok"] is True


def test_client_leaving_mid_line(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    serve()
    with raw_socket(run_dir) as sock:
        sock.sendall(b'{"command": "sta')
    with raw_socket(run_dir) as sock:  # connects and leaves without a byte, as start()'s probe does
        pass
    assert request(run_dir, "status")["ok"] is True


def test_handler_that_raises(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    serve()
    assert request(run_dir, "fail") == {"ok": False, "error": "ValueError: boom"}
    assert request(run_dir, "status")["ok"] is True


def test_handler_returning_what_json_cannot_hold(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    serve(handle=lambda req: {"ok": True, "value": object()} if req["command"] == "bad" else {"ok": True})
    assert request(run_dir, "bad")["error"] == "TypeError: Object of type object is not JSON serializable"
    assert request(run_dir, "status") == {"ok": True}


def test_concurrent_clients(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    serve()
    with ThreadPoolExecutor(max_workers=20) as pool:
        replies = list(pool.map(lambda i: request(run_dir, "status", client=i), range(20)))
    assert [r["echo"]["client"] for r in replies] == list(range(20))


def test_close(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    server = serve()
    with raw_socket(run_dir):  # a silent client being served does not hold close() up
        time.sleep(0.05)
        started = time.monotonic()
        server.close()
        assert time.monotonic() - started < 1.0
    assert not server.path.exists()
    assert not [t for t in threading.enumerate() if t.name == "microalign-ctl"]
    assert failure(run_dir).startswith(f"{run_dir}: no control socket: the run is not running")
    server.close()  # twice is fine


def test_start_replaces_a_stale_socket(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    dead_socket_file(run_dir)
    server = serve()
    assert stat.S_IMODE(os.lstat(server.path).st_mode) == 0o600
    assert request(run_dir, "status")["ok"] is True


def test_start_while_another_serves(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    first = serve()
    second = ControlServer(run_dir, echo)
    with pytest.raises(MicroalignError) as info:
        second.start()
    assert str(info.value) == f"{run_dir}: the run is already being served by another process"
    second.close()  # closing the one that never started leaves the live socket alone
    assert first.path.exists()
    assert request(run_dir, "status")["ok"] is True


def test_start_refuses_a_file_that_is_not_a_socket(run_dir: Path) -> None:
    (run_dir / SOCKET_NAME).write_text("not a socket")
    with pytest.raises(MicroalignError, match="exists and is not a socket"):
        ControlServer(run_dir, echo).start()
    assert (run_dir / SOCKET_NAME).read_text() == "not a socket"


def test_start_in_a_missing_dir(tmp_path: Path) -> None:
    with pytest.raises(
        MicroalignError, match=r"cannot serve the control socket .*: No such file or directory"
    ):
        ControlServer(tmp_path / "gone", echo).start()


def test_close_from_the_handler(run_dir: Path) -> None:
    def handle(req: dict[str, Any]) -> dict[str, Any]:
        server.close()  # as an "abort" may: the reply still goes out
        return {"ok": True, "closed": True}

    server = ControlServer(run_dir, handle)
    server.start()
    try:
        assert request(run_dir, "abort") == {"ok": True, "closed": True}
        assert not server.path.exists()
        assert failure(run_dir).startswith(f"{run_dir}: no control socket")
    finally:
        server.close()


def test_idle_clients_do_not_hold_up_a_command(serve: Callable[..., ControlServer], run_dir: Path) -> None:
    """50 clients connected and silent (each may take 2 s to send its line): a command answers
    at once, not after 50 x 2 s (``ctl abort`` reported "did not answer" for an abort it delivered)."""
    serve()
    idle = []
    try:
        for _ in range(50):
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            at(run_dir, sock.connect)
            idle.append(sock)
        assert request(run_dir, "status", timeout_s=1.5)["ok"] is True  # under one idle client's 2 s
    finally:
        for sock in idle:
            sock.close()
