"""Run control: pause, resume and abort a run; the operator's answers.

A run is ``running``, ``pausing`` (asked to pause: it holds at its next safe point),
``paused`` or ``aborting``. The safe points are before every step and, inside long steps,
every ``check_cancelled()`` (each frame of a focus search). While paused nothing is
commanded, so every device holds where it is; a resumed run goes on exactly where it stopped.

The requests come from three places:

- Ctrl-C (with ``pause_on_sigint``): the first pauses, a second (while pausing or paused)
  aborts at once, even in the middle of a move;
- the terminal, while paused: ``r`` (or Enter) resumes, ``a`` aborts;
- ``microalign ctl RUN_DIR pause|resume|abort|status``, through the run's control socket
  (:mod:`microalign.engine._core.ctl`), answered by :meth:`RunControl.handle` on the server's thread.

:class:`RunControl` is the state machine and nothing else; the three front ends that feed it
are apart: :class:`Terminal` (the operator's keyboard), :class:`SigintPauses` (Ctrl-C) and
:func:`answer` (a ``ctl`` request from the socket). The state is shared under one lock; events
are written by the run's own thread only (the socket's thread changes the state and the run
reports it at its next safe point).

Time is the run's clock (:mod:`microalign.engine._core.clock`): how long a pause held, a retry's
delay and a suspension's polling are measured and waited on it, so that on a ``FakeClock`` they
cost no wall time and a test says exactly how long a pause lasted by advancing the clock.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import IO, Any, Literal

from microalign.engine._core.clock import Clock, RealClock
from microalign.engine._core.errors import MicroalignError, RunAborted

__all__ = ["ControlStats", "RunControl", "SigintPauses", "State", "Terminal", "answer"]

State = Literal["running", "pausing", "paused", "aborting"]
Notify = Callable[[str, str, str, dict[str, Any]], None]
"""``notify(event, level, message, fields)``: the runner records it and tells the observers."""


@dataclass
class ControlStats:
    """What the summary says about the run's control (``summary.json``'s ``control``)."""

    pauses: int = 0
    paused_s: float = 0.0
    retries: int = 0
    suspensions: int = 0
    suspended_s: float = 0.0
    confirmations: int = 0
    skipped_on_error: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "pauses": self.pauses,
            "paused_s": round(self.paused_s, 3),
            "retries": self.retries,
            "suspensions": self.suspensions,
            "suspended_s": round(self.suspended_s, 3),
            "confirmations": self.confirmations,
            "skipped_on_error": list(self.skipped_on_error),
        }


class Terminal:
    """The operator's terminal: lines read without blocking the run (``select``), prompts on
    ``out``. Used only when ``inp`` is a terminal."""

    def __init__(self, inp: IO[str] | None = None, out: IO[str] | None = None) -> None:
        self.inp = inp or sys.stdin
        self.out = out or sys.stderr
        self.closed = False

    @staticmethod
    def attached(inp: IO[str] | None = None) -> bool:
        """Whether there is a terminal to ask (standard input is one)."""
        stream = inp or sys.stdin
        try:
            return stream.isatty()
        except (ValueError, OSError):
            return False

    def _foreground(self) -> bool:
        """Whether the run is the terminal's foreground job (reading from the background
        would stop the process: there, only ctl and signals reach it)."""
        try:
            return os.tcgetpgrp(self.inp.fileno()) == os.getpgrp()
        except (OSError, ValueError, AttributeError):
            return True

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def prompt(self, text: str) -> None:
        print(text, end="", file=self.out, flush=True)

    def line(self, timeout_s: float) -> str | None:
        """A line typed within ``timeout_s`` (stripped, lower case), else None."""
        if self.closed or not self._foreground():
            time.sleep(timeout_s)
            return None
        try:
            ready, _, _ = select.select([self.inp], [], [], timeout_s)
            if not ready:
                return None
            text = self.inp.readline()
        except (OSError, ValueError):
            text = ""
        if not text:  # end of input: the terminal went away; keep waiting for ctl or a signal
            self.closed = True
            return None
        return text.strip().lower()


class RunControl:
    """One run's pause/resume/abort state, its operator and its statistics."""

    def __init__(
        self,
        *,
        pause_on_sigint: bool = False,
        terminal: Terminal | None = None,
        assume_yes: bool = False,
        yes_by: str = "--yes",
        serve: bool = False,
        poll_s: float = 0.1,
        clock: Clock | None = None,
    ) -> None:
        self.pause_on_sigint = pause_on_sigint
        """Ctrl-C pauses (a second one aborts); otherwise Ctrl-C aborts at once."""
        self.terminal = terminal
        self.assume_yes = assume_yes
        """``--yes``: every ``confirm`` is answered yes (the record says by ``yes_by``)."""
        self.yes_by = yes_by
        self.serve = serve
        """Serve ``RUN_DIR/control.sock`` for ``microalign ctl``."""
        self.poll_s = poll_s
        """How often a pause held without a terminal looks at its state, in wall seconds (a
        resume from another thread wakes it at once); the longest slice of a wait."""
        self.clock: Clock = clock or RealClock()
        """The run's clock; the runner gives the control its own."""
        self.stats = ControlStats()
        self.notify: Notify = lambda event, level, message, fields: None
        self.hold_state: Callable[[], dict[str, Any]] = dict
        """The devices' positions, recorded with a pause (set by the runner)."""
        self.describe: Callable[[], dict[str, Any]] = dict
        """What ``status`` reports about the run besides the control state (set by the runner)."""
        self._cond = threading.Condition()
        self._state: State = "running"
        self._by = ""
        self._abort_by = ""
        self._where = ""
        self._paused_at: float | None = None
        self.asking = False
        """Whether the run waits for the operator's yes or no (a Ctrl-C then aborts)."""
        self.interrupt: Callable[[], None] | None = None
        """How an abort cuts a blocking device call short (set while Ctrl-C is handled)."""

    # ------------------------------------------------------------------ requests
    @property
    def state(self) -> State:
        with self._cond:
            return self._state

    @property
    def aborting(self) -> bool:
        """Whether the run is aborting (read without the lock: a string read is atomic, and a
        request seen a safe point late is seen at the next)."""
        return self._state == "aborting"

    @property
    def quiet(self) -> bool:
        """Nothing asked of the run: it is running and neither pausing nor aborting (lock-free,
        as ``aborting``): the cost of a safe point when nobody asks anything."""
        return self._state == "running"

    @property
    def abort_reason(self) -> str:
        """Why the run aborts: "run aborted (ctl)", "... (second Ctrl-C)", ..."""
        with self._cond:
            return f"run aborted ({self._abort_by or 'Ctrl-C'})"

    def request_pause(self, by: str) -> tuple[bool, str]:
        with self._cond:
            if self._state == "aborting":
                return False, "the run is aborting"
            if self._state in ("pausing", "paused"):
                return True, f"already {self._state}"
            self._state, self._by = "pausing", by
            self._cond.notify_all()
            return True, "pausing at the next safe point"

    def resume(self, by: str) -> tuple[bool, str]:
        with self._cond:
            if self._state not in ("pausing", "paused"):
                return False, f"the run is not paused (it is {self._state})"
            self._state, self._by = "running", by
            self._cond.notify_all()
            return True, "resumed"

    def abort(self, by: str, *, interrupt: bool = False) -> None:
        """Abort at the next safe point; with ``interrupt``, also now (a signal to the run's
        thread cuts a blocking device call short, as a second Ctrl-C does)."""
        with self._cond:
            if self._state == "aborting":
                return
            self._state, self._abort_by = "aborting", by
            self._cond.notify_all()
        if interrupt and self.interrupt is not None:
            self.interrupt()

    def _snapshot(self) -> tuple[State, str, str]:
        with self._cond:
            return self._state, self._by, self._abort_by

    # ------------------------------------------------------------------ the run's side
    def checkpoint(self, where: str, **fields: Any) -> None:
        """A safe point: raise :class:`RunAborted` if aborting; hold here while paused."""
        if self._state == "running":  # the fast path, lock-free (see `quiet`)
            return
        with self._cond:
            if self._state == "aborting":
                raise RunAborted(f"run aborted ({self._abort_by})")
            if self._state != "pausing":
                return
            self._state, self._where, by = "paused", where, self._by
            self._paused_at = t0 = self.clock.monotonic()  # the pause starts when it is seen to
            self._cond.notify_all()  # a waiter of `wait_for("paused")` (a test, a front end)
        self.stats.pauses += 1
        self.notify(
            "paused",
            "warning",
            f"paused {where} (asked by {by}); devices hold their positions",
            {"at": where, "by": by, **fields, "state": self.hold_state()},
        )
        alarm = _stop_alarm()  # a step's timeout_s does not run while it is paused
        try:
            self._hold(where)
        finally:
            _restart_alarm(alarm)
            held = self.clock.monotonic() - t0
            self.stats.paused_s += held
            with self._cond:
                self._paused_at = None
        state, by, abort_by = self._snapshot()
        if state == "aborting":
            raise RunAborted(f"run aborted while paused ({abort_by})")
        self.notify("resumed", "info", f"resumed after {held:.1f} s (by {by})", {"by": by, "paused_s": held})

    def _hold(self, where: str) -> None:
        term = self.terminal
        if term is not None and not term.closed:
            term.prompt(f"paused {where}. [r]esume or [a]bort? ")
        while True:
            with self._cond:
                if self._state != "paused":
                    if term is not None and not term.closed:
                        term.say("")
                    return
                if term is None or term.closed:
                    self._cond.wait(self.poll_s)
                    continue
            answer = term.line(self.poll_s)
            if answer is None:
                continue
            if answer in ("", "r", "resume"):
                self.resume("terminal")
            elif answer in ("a", "abort"):
                self.abort("terminal")
            else:
                term.prompt("type r (resume) or a (abort): ")

    def wait(self, seconds: float, where: str) -> None:
        """Let ``seconds`` pass on the run's clock (a retry's delay, a suspension's polling),
        at safe points: a pause holds the wait, an abort ends it."""
        end = self.clock.monotonic() + seconds
        while True:
            self.checkpoint(where)
            left = end - self.clock.monotonic()
            if left <= 0:
                return
            with self._cond:
                self.clock.wait(self._cond, min(left, self.poll_s))

    def wait_for(self, *states: State, timeout_s: float = 60.0) -> State:
        """Block until the run is in one of ``states`` (or ``timeout_s`` wall seconds pass) and
        return the state it is in: for a front end, or a test, that must act once the run holds."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._state not in states and (left := deadline - time.monotonic()) > 0:
                self._cond.wait(left)
            return self._state

    def ask(self, question: str, details: list[str], *, dry_run: bool) -> tuple[bool, str]:
        """The operator's yes or no, and who gave it ("--yes", "dry run", "terminal")."""
        self.stats.confirmations += 1
        if dry_run:
            return True, "dry run"
        if self.assume_yes:
            return True, self.yes_by
        term = self.terminal
        if term is None or term.closed:
            raise MicroalignError("there is no terminal to answer; give --yes to answer yes")
        for line in details:
            term.say(line)
        term.prompt(f"{question} [y/N] ")
        self.asking = True
        try:
            while True:
                self.checkpoint("while asking")
                answer = term.line(self.poll_s)
                if answer is None:
                    if term.closed:
                        return False, "terminal (closed)"
                    continue
                if answer in ("y", "yes"):
                    return True, "terminal"
                if answer in ("", "n", "no"):
                    return False, "terminal"
                term.prompt("type y (yes) or n (no): ")
        finally:
            self.asking = False

    def status(self) -> dict[str, Any]:
        control = self.stats.as_dict()
        with self._cond:
            out: dict[str, Any] = {"state": self._state, "pid": os.getpid()}
            if self._state == "paused":
                out["paused_at"] = self._where
                if self._paused_at is not None:
                    out["paused_for_s"] = round(self.clock.monotonic() - self._paused_at, 3)
                    control["paused_s"] = round(control["paused_s"] + out["paused_for_s"], 3)
        out.update(self.describe())
        out["control"] = control
        return out


class SigintPauses:
    """Ctrl-C as a front end of run control, while the run runs: the first pauses, a second
    (while pausing or paused, or while asking) aborts at once, cutting a blocking device call
    short. A no-op outside the main thread, where Python delivers no signal."""

    def __init__(self, control: RunControl) -> None:
        self.control = control

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = signal.signal(signal.SIGINT, self._sigint)
        self.control.interrupt = lambda: os.kill(os.getpid(), signal.SIGINT)
        try:
            yield
        finally:
            self.control.interrupt = None
            signal.signal(signal.SIGINT, old)

    def _sigint(self, _sig: int, _frame: Any) -> None:
        control = self.control
        state = control.state
        # KeyboardInterrupt, not RunAborted: a step's own `except Exception` must not catch it
        if state == "aborting":
            raise KeyboardInterrupt
        if control.asking or state in ("pausing", "paused"):
            control.abort("second Ctrl-C" if state != "running" else "Ctrl-C")
            raise KeyboardInterrupt
        control.request_pause("Ctrl-C")
        out = control.terminal.out if control.terminal is not None else sys.stderr
        print("\npausing at the next safe point (Ctrl-C again aborts)", file=out, flush=True)


def answer(control: RunControl, request: dict[str, Any]) -> dict[str, Any]:
    """The control socket's front end: one ``microalign ctl`` request answered (on the control
    server's thread)."""
    command = request.get("command")
    if command == "status":
        return {"ok": True, **control.status()}
    if command == "pause":
        ok, message = control.request_pause("ctl")
    elif command == "resume":
        ok, message = control.resume("ctl")
    elif command == "abort":
        control.abort("ctl", interrupt=True)
        ok, message = True, "aborting"
    else:
        return {"ok": False, "error": f"unknown command {command!r}: pause, resume, abort or status"}
    return {"ok": ok, "message": message, **control.status()} if ok else {"ok": False, "error": message}


def _stop_alarm() -> float:
    """Stop the step's timeout timer (SIGALRM, main thread only); the time it had left."""
    if threading.current_thread() is not threading.main_thread():
        return 0.0
    left, _ = signal.setitimer(signal.ITIMER_REAL, 0)
    return left


def _restart_alarm(left: float) -> None:
    if left > 0:
        signal.setitimer(signal.ITIMER_REAL, left)
