"""Fixtures for the simulated bench tests; the helpers live in ``simhelpers`` (this folder)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from simhelpers import Rig, build_rig


@pytest.fixture
def rig_factory() -> Callable[..., Rig]:
    return build_rig


@pytest.fixture
def rig() -> Rig:
    return build_rig()
