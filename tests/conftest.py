"""Shared fixtures: the plugin registry with the test plugin, CLI runs in a real process, a
guard that fails any test leaking threads, and deterministic property tests."""

from __future__ import annotations

import os
import subprocess
import threading
from pathlib import Path

import pytest
from hypothesis import settings
from support import run_cli

from microalign.plugins.recorder.viewer import rerun_executable

# Property tests draw the same examples on every run, so that CI cannot pass or fail by luck;
# HYPOTHESIS_PROFILE=explore draws new ones (and keeps what fails in .hypothesis/) to hunt bugs.
settings.register_profile("microalign", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, max_examples=500)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "microalign"))


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture(scope="session")
def plugins():
    from microalign.engine._core.manager import load_plugins

    return load_plugins(["toy_plugin"])


@pytest.fixture
def registry(plugins):
    return plugins.registry


@pytest.fixture(scope="session")
def rerun_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A HOME where ``rerun analytics disable`` ran once: no first-run notice, the user's own
    configuration untouched."""
    home = tmp_path_factory.mktemp("rerun-home")
    subprocess.run(
        [str(rerun_executable()), "analytics", "disable"],
        env={"HOME": str(home)},
        capture_output=True,
        check=True,
        timeout=60,
    )
    return home


@pytest.fixture(scope="session")
def rerun_env(rerun_home: Path) -> dict[str, str]:
    """The environment for running ``rerun`` or ``microalign`` processes under that HOME."""
    return dict(os.environ, HOME=str(rerun_home))


@pytest.fixture(autouse=True)
def no_leaked_threads():
    before = set(threading.enumerate())
    yield
    leaked = [t for t in set(threading.enumerate()) - before if t.is_alive() and not t.daemon]
    assert not leaked, f"test leaked threads: {leaked}"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests marked slow first, the rest in their order: with the suite spread over the
    cores (pytest-xdist), a long test started last would keep one core busy while the others
    idle; started first, the short ones fill in around it."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
