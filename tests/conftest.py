"""Shared fixtures: the plugin registry with the test plugin, CLI runs in a real process, and a
guard that fails any test leaking threads."""

from __future__ import annotations

import threading

import pytest
from support import run_cli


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
