"""The clock the engine, the steps and the simulated devices share.

Time is injected so that tests never wait on the wall clock: a :class:`FakeClock` advances
instantly when something sleeps on it. One clock serves a whole run: the devices' settle times,
the steps' ``timeout_s``, retry delays, ``watch:`` polling and timeouts, and the time a pause
lasted are all measured on it.
"""

from __future__ import annotations

import threading
import time
from typing import ClassVar, Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Monotonic time in seconds, wall time, and sleeping."""

    real: ClassVar[bool]
    """Whether this clock's time is the machine's: only then can a signal timer (a step's
    ``timeout_s`` cutting a blocking call short) stand for it."""

    def monotonic(self) -> float:
        """Seconds on a monotonic scale (only differences are meaningful)."""
        ...

    def wall(self) -> float:
        """Seconds since the Unix epoch."""
        ...

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` (a fake clock only advances)."""
        ...

    def wait(self, condition: threading.Condition, seconds: float) -> None:
        """Wait at most ``seconds`` for ``condition`` (held by the caller) to be notified; a
        fake clock advances by ``seconds`` and returns at once. The run's control waits so
        (a retry's delay, a suspension's polling): a pause or an abort ends the wait early."""
        ...


class RealClock:
    """The machine's clocks."""

    real: ClassVar[bool] = True

    def monotonic(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def wait(self, condition: threading.Condition, seconds: float) -> None:
        condition.wait(seconds)


class FakeClock:
    """A clock that only moves when slept on or advanced: instant and deterministic."""

    real: ClassVar[bool] = False

    def __init__(self, start_wall: float = 1_700_000_000.0) -> None:
        self._lock = threading.Lock()
        self._t = 0.0
        self._wall0 = start_wall

    def monotonic(self) -> float:
        with self._lock:
            return self._t

    def wall(self) -> float:
        with self._lock:
            return self._wall0 + self._t

    def sleep(self, seconds: float) -> None:
        self.advance(seconds)

    def wait(self, condition: threading.Condition, seconds: float) -> None:
        self.advance(max(seconds, 0.0))

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"cannot advance a clock by a negative time ({seconds} s)")
        with self._lock:
            self._t += seconds
