"""The control socket of a run, ``RUN_DIR/control.sock``: the transport of ``microalign ctl``.

One exchange per connection: the client sends one JSON object on one line (UTF-8, ``\\n``-ended),
``{"command": "<name>", ...fields}``; the server reads each connection on a thread of its own (up
to :data:`MAX_CLIENTS` at once, each with its own deadline: an idle client holds up no other),
calls ``handle(request)`` for one request at a time, sends back what it returns as one JSON
object on one line and closes. A request it cannot use (not UTF-8, not JSON, not an object, no string ``"command"``, a line over
64 KiB, no newline before the client closes or within 2 s) and an exception raised by ``handle``
are answered ``{"ok": false, "error": "<what went wrong>"}``; the server serves on. Only the
run's owner may connect: the file is mode 0600 and the server refuses a peer whose uid
(``SO_PEERCRED``) is not its own, and the client talks only to a server of its own uid. A path too long for ``sockaddr_un`` is reached through
``/proc/self/fd/<fd of the run dir>/control.sock``. Linux only.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from microalign.engine._core.errors import MicroalignError

__all__ = ["MAX_LINE", "READ_DEADLINE_S", "SOCKET_NAME", "ControlServer", "request"]

SOCKET_NAME = "control.sock"
MAX_LINE = 64 * 1024  # bytes in a request line, newline excluded
MAX_CLIENTS = 64  # connections read at once; one more is answered "busy" at once
READ_DEADLINE_S = 2.0  # a client has this long to send its line: a silent one cannot stall the run
_KILLED = "(not started, or killed; `microalign repair` salvages a killed run)"
_TICK_S = 0.2  # how often the server thread looks at its stop flag
_MAX_ADDRESS = 100  # sockaddr_un holds 107 bytes; longer paths go through /proc/self/fd

log = logging.getLogger(__name__)


class _BadRequest(Exception):
    """A request answered with this error, without calling ``handle``."""


def _at(path: Path, call: Callable[[str], None]) -> None:
    """``call(address)`` (a bind or a connect) for ``path``, or a short address via its dir's fd."""
    if len(os.fsencode(path)) < _MAX_ADDRESS:
        return call(str(path))
    fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        return call(f"/proc/self/fd/{fd}/{path.name}")
    finally:
        os.close(fd)


def _unix_socket(timeout_s: float) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    return sock


def _encode(reply: object) -> bytes:
    if not isinstance(reply, dict):
        raise TypeError(f"the control handler returned {type(reply).__name__}, not a dict")
    return (json.dumps(reply) + "\n").encode()


def _parse(line: bytes) -> dict[str, Any]:
    """The request in one line (newline excluded), or _BadRequest saying what is wrong with it."""
    try:
        obj = json.loads(line.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise _BadRequest(f"request is not valid UTF-8 ({exc.reason} at byte {exc.start})") from None
    except (ValueError, RecursionError) as exc:
        raise _BadRequest(f"request is not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise _BadRequest(f"request must be a JSON object, got {json.dumps(obj)[:40]}")
    if not isinstance(obj.get("command"), str):
        got = f"got {json.dumps(obj['command'])[:40]}" if "command" in obj else "it has none"
        raise _BadRequest(f'request needs a string "command" ({got})')
    return obj


class ControlServer:
    """Serves ``RUN_DIR/control.sock`` on a daemon thread, calling ``handle`` for each request."""

    def __init__(self, run_dir: Path, handle: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
        self._run_dir = Path(run_dir)
        self._handle = handle
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._clients = threading.BoundedSemaphore(MAX_CLIENTS)
        self._one_at_a_time = threading.Lock()  # handle() sees one request at a time

    @property
    def path(self) -> Path:
        return self._run_dir / SOCKET_NAME

    def start(self) -> None:
        """Bind, listen and serve; replaces a stale socket file (nobody listening) of a killed run."""
        where = f"{self._run_dir}: cannot serve the control socket {self.path}"
        if self._sock is not None or self._stop.is_set():
            raise MicroalignError(f"{where}: this server was already started")
        if os.path.lexists(self.path):
            if not stat.S_ISSOCK(os.lstat(self.path).st_mode):
                raise MicroalignError(f"{where}: it exists and is not a socket")
            try:
                with _unix_socket(_TICK_S) as probe:
                    _at(self.path, probe.connect)
                raise MicroalignError(f"{self._run_dir}: the run is already being served by another process")
            except ConnectionRefusedError:  # nobody listens: left by a killed run
                self.path.unlink(missing_ok=True)
            except OSError as exc:  # a timeout or a full backlog: busy, but maybe alive
                raise MicroalignError(f"{where}: cannot tell whether a run serves it ({exc})") from None
        sock = _unix_socket(_TICK_S)
        try:
            umask = os.umask(0o077)  # born owner-only: no moment where another user may connect
            try:
                _at(self.path, sock.bind)
            finally:
                os.umask(umask)
            os.chmod(self.path, 0o600)
            sock.listen(socket.SOMAXCONN)
        except OSError as exc:
            sock.close()
            raise MicroalignError(f"{where}: {exc.strerror or exc}") from None
        self._sock = sock
        self._thread = threading.Thread(target=self._serve, args=(sock,), name="microalign-ctl", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop serving and remove the socket file; safe to call twice, or from ``handle``."""
        self._stop.set()
        thread, self._thread, sock, self._sock = self._thread, None, self._sock, None
        if sock is not None:  # wake the thread in accept() now rather than at its next tick
            with contextlib.suppress(OSError), _unix_socket(_TICK_S) as wake:
                _at(self.path, wake.connect)
        if thread is not None and thread is not threading.current_thread():
            thread.join(READ_DEADLINE_S)  # bounded: a handler stuck forever must not hang the exit
        if sock is not None:
            sock.close()
            self.path.unlink(missing_ok=True)

    def _serve(self, sock: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:  # EMFILE and the like: try again at the next tick
                log.exception("control socket %s: accept failed", self.path)
                time.sleep(_TICK_S)
                continue
            if self._stop.is_set():
                conn.close()
                break
            if not self._clients.acquire(blocking=False):  # that many idle clients: say so, at once
                with conn, contextlib.suppress(OSError):
                    conn.settimeout(_TICK_S)
                    conn.sendall(_encode({"ok": False, "error": "busy: too many clients connected"}))
                continue
            # each connection on its own thread, with its own deadline: an idle client cannot
            # hold up the next one (commands still reach the run one at a time)
            threading.Thread(
                target=self._serve_conn, args=(conn,), name="microalign-ctl-conn", daemon=True
            ).start()

    def _serve_conn(self, conn: socket.socket) -> None:
        try:
            with conn:
                self._serve_one(conn)
        except Exception as exc:  # never the server's end; an OSError: the client went away
            level = logging.DEBUG if isinstance(exc, OSError) else logging.ERROR
            log.log(level, "control socket %s: a connection failed", self.path, exc_info=True)
        finally:
            self._clients.release()

    def _serve_one(self, conn: socket.socket) -> None:
        creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        _pid, uid, _gid = struct.unpack("3i", creds)
        try:
            if uid != os.geteuid():
                raise _BadRequest(f"refused: uid {uid} is not the owner of this run (uid {os.geteuid()})")
            req = _parse(self._read_line(conn))
            try:
                with self._one_at_a_time:
                    data = _encode(self._handle(req))
            except Exception as exc:
                log.exception("control command %r failed", req["command"])
                data = _encode({"ok": False, "error": f"{type(exc).__name__}: {exc}"})
        except _BadRequest as exc:
            data = _encode({"ok": False, "error": str(exc)})
        conn.settimeout(READ_DEADLINE_S)
        conn.sendall(data, socket.MSG_NOSIGNAL)

    def _read_line(self, conn: socket.socket) -> bytes:
        deadline = time.monotonic() + READ_DEADLINE_S
        buf = bytearray()
        while (end := buf.find(b"\n")) < 0 and len(buf) <= MAX_LINE:
            if (remaining := deadline - time.monotonic()) <= 0:
                raise _BadRequest(f"no complete request line within {READ_DEADLINE_S:g} s")
            if self._stop.is_set():
                raise _BadRequest("the run is closing its control socket")
            conn.settimeout(min(remaining, _TICK_S))
            with contextlib.suppress(TimeoutError):
                if not (chunk := conn.recv(65536)):
                    raise _BadRequest("request ended without a newline" if buf else "empty request")
                buf += chunk
        if not 0 <= end <= MAX_LINE:
            raise _BadRequest(f"request line longer than {MAX_LINE} bytes")
        return bytes(buf[:end])


def _check_server(sock: socket.socket, run_dir: Path, path: Path) -> None:
    """Talk only to a server of our own: another user's process that put a socket in the run's
    folder (a folder others could write to) must not take, or answer, our commands."""
    creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    _pid, uid, _gid = struct.unpack("3i", creds)
    if uid != os.geteuid():
        raise MicroalignError(
            f"{run_dir}: the control socket {path} is served by uid {uid}, not by you (uid {os.geteuid()}): "
            "refusing to talk to it (another user's process?); nothing was sent"
        )


def _not_running(run_dir: Path) -> str:
    try:
        status = json.loads((run_dir / "summary.json").read_text(encoding="utf-8")).get("status")
    except FileNotFoundError:
        return f"{run_dir}: no control socket: the run is not running {_KILLED}"
    except (OSError, ValueError, AttributeError):
        status = None
    return f"{run_dir}: the run has finished (status {status if isinstance(status, str) else 'unknown'})"


def request(run_dir: Path, command: str, timeout_s: float = 5.0, **fields: Any) -> dict[str, Any]:
    """Send ``{"command": command, **fields}`` to the run in ``run_dir`` and return its reply; raise
    MicroalignError, naming ``run_dir``, when the run is not there to answer."""
    run_dir, path = Path(run_dir), Path(run_dir) / SOCKET_NAME
    if not run_dir.is_dir():
        why = "not a directory" if run_dir.exists() else "no such directory"
        raise MicroalignError(f"{run_dir}: {why}: give the folder of a run")
    line = (json.dumps({"command": command, **fields}) + "\n").encode()
    deadline = time.monotonic() + timeout_s
    buf = bytearray()
    try:
        with _unix_socket(timeout_s) as sock:
            _at(path, sock.connect)
            _check_server(sock, run_dir, path)
            # a server that refuses us answers without reading: its reply is still there to read
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                sock.sendall(line, socket.MSG_NOSIGNAL)
            while b"\n" not in buf:
                sock.settimeout(max(deadline - time.monotonic(), 1e-3))
                if not (chunk := sock.recv(65536)):
                    break
                buf += chunk
    except FileNotFoundError:
        raise MicroalignError(_not_running(run_dir)) from None
    except ConnectionRefusedError:
        stale = "its control socket is stale: the process is gone"
        raise MicroalignError(f"{run_dir}: the run is not running any more ({stale})") from None
    except PermissionError:
        why = "only the user who started the run can control it"
        raise MicroalignError(f"{run_dir}: permission denied on the control socket {path}: {why}") from None
    except (TimeoutError, BlockingIOError):
        raise MicroalignError(f"{run_dir}: the run did not answer within {timeout_s:g} s") from None
    except OSError as exc:
        raise MicroalignError(f"{run_dir}: talking to the run over {path} failed: {exc.strerror}") from None
    raw, reply = bytes(buf).split(b"\n", 1)[0], None
    with contextlib.suppress(ValueError):
        reply = json.loads(raw.decode("utf-8"))
    if not isinstance(reply, dict):
        got = f"got {raw[:200]!r}" if raw else "it closed the connection without answering"
        raise MicroalignError(f"{run_dir}: the run's reply is not a JSON object ({got})")
    return reply
