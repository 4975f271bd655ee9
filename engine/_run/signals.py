"""Signals during a run: a step's timeout (SIGALRM), SIGTERM as an abort, and clean-up that a
second Ctrl-C cannot cut short. Signal handlers exist only in the main thread; elsewhere these
do nothing and the step's cooperative ``check_cancelled()`` does the work."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

from microalign.engine._core.errors import RunAborted, StepTimeout

__all__ = ["abort_on_sigterm", "no_interrupts", "step_alarm"]


@contextlib.contextmanager
def step_alarm(timeout_s: float | None, step_id: str) -> Iterator[None]:
    """Interrupt the step after ``timeout_s`` of wall time (main thread only; elsewhere the
    step's cooperative ``check_cancelled()`` enforces it on the run's clock)."""
    if not timeout_s or threading.current_thread() is not threading.main_thread():
        yield
        return

    def fire(_sig: int, _frame: Any) -> None:
        raise StepTimeout(f"step {step_id!r} ran over its timeout_s={timeout_s}")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@contextlib.contextmanager
def abort_on_sigterm(on_abort: Callable[[], None]) -> Iterator[None]:
    """SIGTERM aborts like SIGINT (KeyboardInterrupt) does."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def term(_sig: int, _frame: Any) -> None:
        on_abort()
        raise RunAborted("run aborted (SIGTERM)")

    old = signal.signal(signal.SIGTERM, term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def no_interrupts() -> Iterator[None]:
    """Clean-up must finish: a second Ctrl-C while devices stop is ignored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
    old_term = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
