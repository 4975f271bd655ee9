"""Shared fixtures: the plugin registry with the test plugin, CLI runs in a real process, and a
guard that fails any test leaking threads."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
sys.path.insert(0, str(TESTS / "plugins"))


@dataclass(frozen=True)
class Cli:
    returncode: int
    stdout: str
    stderr: str

    def json(self) -> dict:
        return json.loads(self.stdout)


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
        capture_output=True, text=True, cwd=cwd or ROOT, timeout=timeout, env=cli_env(**env),
    )
    return Cli(proc.returncode, proc.stdout, proc.stderr)


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture(scope="session")
def plugins():
    from microalign.engine.plugins import load_plugins

    return load_plugins(["toy_plugin"])


@pytest.fixture
def registry(plugins):
    return plugins.registry


@pytest.fixture(autouse=True)
def no_leaked_threads():
    before = set(threading.enumerate())
    yield
    leaked = [t for t in set(threading.enumerate()) - before if t.is_alive() and not t.daemon]
    assert not leaked, f"test leaked threads: {leaked}"
