"""Helpers shared by the tests (imported as ``support``; conftest modules are not importable
by name once a sub-folder has its own)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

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
    from microalign.engine.viewer import rerun_executable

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
        [sys.executable, "-m", "microalign.engine.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd or ROOT,
        timeout=timeout,
        env=cli_env(**env),
    )
    return Cli(proc.returncode, proc.stdout, proc.stderr)


def ctrl_c_twice(proc: subprocess.Popen) -> None:  # type: ignore[type-arg]
    """An operator's two Ctrl-C: the first pauses the run at its next safe point, the second
    aborts it at once (even mid-move)."""
    import signal
    import time

    proc.send_signal(signal.SIGINT)
    time.sleep(0.2)
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
