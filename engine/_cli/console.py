"""The console observer: a live line per step and a result table at the end."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import IO, Any

from microalign.engine._core.events import ControlEvent, RunInfo, StepInfo, StepResult
from microalign.engine._core.text import format_value, printable
from microalign.engine.hookspecs import hookimpl

__all__ = ["Console", "format_value", "print_result", "printable"]

_MARK = {"ok": "ok", "skipped": "skip", "failed": "FAILED", "aborted": "ABORTED", "timeout": "TIMEOUT"}


class Console:
    """Prints progress to ``stream`` (stderr by default); registered for one run."""

    def __init__(self, stream: IO[str] | None = None) -> None:
        self.out = stream or sys.stderr
        self.tty = self.out.isatty()

    def _label(self, step: StepInfo) -> str:
        it = "".join(f"[{i}]" for i in step.iteration)
        return f"{step.id}{it}"

    @hookimpl
    def microalign_run_started(self, run: RunInfo) -> None:
        mode = " (dry run, serial devices emulated)" if run.emulated else " (dry run)" if run.dry_run else ""
        print(printable(f"running {run.recipe_name}{mode}: {run.run_dir}"), file=self.out, flush=True)

    @hookimpl
    def microalign_step_started(self, step: StepInfo) -> None:
        if self.tty:
            print(f"  ...     {self._label(step):<28} {step.use}", end="\r", file=self.out, flush=True)

    @hookimpl
    def microalign_step_finished(self, step: StepInfo, result: StepResult) -> None:
        mark = _MARK.get(result.status, result.status)
        line = f"  {mark:<7} {self._label(step):<28} {step.use:<18} {result.duration_s:8.3f} s"
        clear = "\x1b[2K" if self.tty else ""
        print(clear + line, file=self.out, flush=True)

    @hookimpl
    def microalign_control_event(self, event: ControlEvent) -> None:
        mark = {
            "paused": "PAUSED",
            "resumed": "resumed",
            "step_retry": "RETRY",
            "suspended": "SUSPEND",
            "suspension_cleared": "cleared",
            "step_error_skipped": "SKIP",
            "declined": "NO",
        }.get(event.event, "note")
        clear = "\x1b[2K" if self.tty else ""
        print(f"{clear}  {mark:<7} {printable(event.message)}", file=self.out, flush=True)


def print_result(summary: Mapping[str, Any], out: IO[str]) -> None:
    """The end of a run for people: the recipe's outputs, the status and where the record is."""
    outputs = summary.get("outputs") or {}
    if outputs:
        width = max(len(k) for k in outputs)
        print("\nresult:", file=out)
        for key, value in outputs.items():
            print(f"  {key:<{width}}  {format_value(value)}", file=out)
    control = summary.get("control") or {}
    held = [
        f"{n} {what}"
        for n, what in (
            (control.get("pauses"), f"pause(s), {control.get('paused_s', 0):.1f} s"),
            (control.get("retries"), "retry(ies)"),
            (control.get("suspensions"), f"suspension(s), {control.get('suspended_s', 0):.1f} s"),
            (len(control.get("skipped_on_error") or []), "failed step(s) skipped (on_error: skip)"),
        )
        if n
    ]
    if held:
        print("\ncontrol: " + "; ".join(held), file=out)
    error = summary.get("error")
    print(printable(f"\n{summary['status']}" + (f": {error['message']}" if error else "")), file=out)
    print(printable(f"record: {summary['run_dir']}"), file=out, flush=True)
