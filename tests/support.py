"""Helpers shared by the tests (imported as ``support``; conftest modules are not importable
by name once a sub-folder has its own)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
if str(TESTS / "plugins") not in sys.path:
    sys.path.insert(0, str(TESTS / "plugins"))


@dataclass(frozen=True)
class Cli:
    returncode: int
    stdout: str
    stderr: str

    def json(self) -> dict:
        return json.loads(self.stdout)


def rrd_cli(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    """Run Rerun's own ``rerun rrd ARGS`` (verify, print, stats, ...)."""
    from microalign.plugins.recorder.viewer import rerun_executable

    return subprocess.run(
        [str(rerun_executable()), "rrd", *args], env=env, capture_output=True, text=True, timeout=60
    )


def assert_verifies(env: dict[str, str], rrd: Path) -> None:
    """``rerun rrd verify`` accepts the file."""
    out = rrd_cli(env, "verify", str(rrd))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 file verified without error." in out.stdout + out.stderr


def uv_bin() -> str:
    """The uv executable of the test environment (a dev dependency, so the tests need no other)."""
    from uv import find_uv_bin

    return find_uv_bin()


def cli_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS / "plugins"), env.get("PYTHONPATH", "")])
    env["MICROALIGN_PLUGINS"] = "toy_plugin"
    env.update(extra)
    return env


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 120, **env: str) -> Cli:
    """Run ``microalign ARGS`` in a fresh process (the real entry point)."""
    proc = subprocess.run(
        [sys.executable, "-m", "microalign.engine", *args],
        capture_output=True,
        text=True,
        cwd=cwd or ROOT,
        timeout=timeout,
        env=cli_env(**env),
    )
    return Cli(proc.returncode, proc.stdout, proc.stderr)


def eventually(
    predicate: Callable[[], T | bool | None],
    *,
    timeout_s: float = 60,
    what: str | Callable[[], str],
    alive: subprocess.Popen[Any] | None = None,
) -> T:
    """Poll ``predicate`` until it gives a truthy value, and return that value: the one way the
    tests wait for something another process or thread does (write no polling loop of your own).

    ``what`` names what is awaited, as in "waiting for {what}" (a callable is asked only on
    failure, for a message that says how things stand then). Fails with an AssertionError if it
    does not happen within ``timeout_s``, or, given ``alive``, as soon as that process has ended
    without it happening (its exit code and, when piped, the end of its stderr in the message).
    Polls at once, then with a short back-off: 5 ms growing to 50 ms.
    """
    deadline = time.monotonic() + timeout_s
    delay = 0.005
    while True:
        # whether the process had ended is read before the predicate, so that a process that
        # did the thing and then exited is not taken for one that ended without doing it
        ended = alive is not None and alive.poll() is not None
        value = predicate()
        if value:
            return value  # type: ignore[return-value]
        if ended:
            assert alive is not None
            raise AssertionError(
                f"{_describe(alive)} ended (exit code {alive.returncode}) while waiting for "
                f"{_what(what)}{_stderr_tail(alive)}"
            )
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {_what(what)}")
        time.sleep(min(delay, left))
        delay = min(delay * 1.5, 0.05)


def _what(what: str | Callable[[], str]) -> str:
    return what if isinstance(what, str) else what()


def _describe(proc: subprocess.Popen[Any]) -> str:
    """``process 123 (microalign.engine run r.yaml ...)``: enough to tell which one it was."""
    words = [str(a) for a in proc.args] if isinstance(proc.args, list | tuple) else [str(proc.args)]
    if len(words) > 2 and words[1] == "-m":  # python -m MODULE ...: the module says more
        words = words[2:]
    else:
        words[0] = Path(words[0]).name
    command = " ".join(words)
    return f"process {proc.pid} ({command if len(command) <= 100 else command[:97] + '...'})"


def _stderr_tail(proc: subprocess.Popen[Any]) -> str:
    """The end of an ended process's stderr, when the test piped it (else nothing). Read
    without blocking: a child it left behind may hold the pipe open."""
    import select

    if proc.stderr is None or proc.stderr.closed:
        return ""
    fd, data = proc.stderr.fileno(), b""
    try:
        while len(data) < 1 << 20 and select.select([fd], [], [], 0.5)[0]:
            if not (chunk := os.read(fd, 1 << 16)):
                break
            data += chunk
    except OSError:
        pass
    text = data.decode(errors="replace")
    return f"; its stderr ends: {text[-2000:]!r}" if text.strip() else ""


def ctrl_c_twice(proc: subprocess.Popen[Any], run_dir: Path) -> None:
    """An operator's two Ctrl-C: the first pauses the run at its next safe point, the second
    aborts it at once (even mid-move).

    The second is sent only once the run has handled the first (its control socket in
    ``run_dir`` reports it pausing or paused, or already aborting): two SIGINTs pending at once
    would be one. A run that ends on the first (its socket gone) gets no second."""
    import signal

    from microalign.engine import MicroalignError
    from microalign.engine.testing import ctl

    def first_handled() -> bool:
        if proc.poll() is not None:
            return True
        try:
            return ctl(run_dir, "status").get("state") in ("pausing", "paused", "aborting")
        except MicroalignError:  # no socket to answer: the run has ended, or is ending
            return True

    proc.send_signal(signal.SIGINT)
    eventually(
        first_handled,
        what=f"the run in {run_dir} to handle the first Ctrl-C (its control socket saying 'pausing')",
    )
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
