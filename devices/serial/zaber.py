"""Placeholder: being written."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from microalign.engine.hookspecs import hookimpl


@hookimpl
def microalign_register_devices(register: Callable[[Any], None]) -> None:
    """Register nothing yet."""
