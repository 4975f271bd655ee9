"""Calling observers: the one place lifecycle hooks are called, through typed wrappers.

Each observer's implementation is called on its own, so an observer that raises is reported
once, detached for the rest of the run, and never ends the run or stops the others.

Hook wrappers (``@hookimpl(wrapper=True)``, and pluggy's older ``hookwrapper=True``) are called
as pluggy calls them: each runs up to its ``yield`` before the other observers' implementations,
outermost (last registered) first, and resumes after them, innermost first. What the ``yield``
gives back is the hook's result as pluggy makes it: the list of the implementations' results
that are not None (lifecycle hooks return nothing, so ``[]``; an old-style wrapper gets a
``pluggy.Result`` of it). An observer that failed inside is not an error of the hook
call: it was reported and detached, and the wrappers see a normal result. A wrapper that
raises, or does not yield exactly once, is reported and detached like any observer.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Generator, Mapping
from typing import Any

import pluggy

from microalign.engine._core.errors import NO_SPACE_ERRNOS
from microalign.engine._core.events import ControlEvent, RunInfo, StepInfo, StepResult
from microalign.engine.values import GrabbedFrame, LoggedValue

__all__ = ["Observers"]

_HOOKS = (
    "microalign_run_started",
    "microalign_step_started",
    "microalign_value_logged",
    "microalign_frame_grabbed",
    "microalign_step_finished",
    "microalign_control_event",
    "microalign_run_finished",
)
Impl = tuple[str, Callable[..., Any], tuple[str, ...]]
"""(plugin name, function, argument names) of one hook implementation."""


class Observers:
    """The lifecycle hook implementations of a plugin manager, resolved once per run."""

    def __init__(self, pm: pluggy.PluginManager, on_error: Callable[[str], None] | None = None) -> None:
        self._impls: dict[str, list[Impl]] = {}
        self._wrappers: dict[str, list[tuple[Impl, bool]]] = {}  # (impl, old-style hookwrapper)
        for name in _HOOKS:
            caller = getattr(pm.hook, name)
            # pluggy calls the last registered first; keep that order
            impls = list(reversed(caller.get_hookimpls()))
            self._impls[name] = [
                (i.plugin_name, i.function, tuple(i.argnames))
                for i in impls
                if not (i.wrapper or i.hookwrapper)
            ]
            self._wrappers[name] = [
                ((i.plugin_name, i.function, tuple(i.argnames)), i.hookwrapper)
                for i in impls
                if i.wrapper or i.hookwrapper
            ]
        self._detached: set[str] = set()
        self.unwritable: OSError | None = None  # an observer's write that found the disk full
        self.lost_files: list[OSError] = []
        """Files an observer keeps in the record and could not write, for another reason than a
        full disk (which stops the run: :attr:`unwritable`): the record says they are missing."""
        self.on_failure: Callable[[str], None] | None = None
        """Told each failure too (the runner's: a ``warning`` event in the record)."""
        self._on_error = on_error or (lambda msg: print(f"warning: {msg}", file=sys.stderr))

    def _failed(self, plugin: str, hook: str, exc: Exception) -> None:
        if isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS:
            self.unwritable = self.unwritable or exc
        elif isinstance(exc, OSError) and exc.filename:
            self.lost_files.append(exc)
        self._detached.add(plugin)
        message = (
            f"observer {plugin!r} failed in {hook} ({type(exc).__name__}: {exc}); "
            "it is detached for the rest of the run"
        )
        self._on_error(message)
        if self.on_failure is not None:
            self.on_failure(message)

    def _call(self, hook: str, kwargs: dict[str, Any]) -> None:
        opened: list[tuple[str, Generator[Any, Any, Any], bool]] = []
        for (plugin, fn, argnames), old_style in self._wrappers[hook]:
            if plugin in self._detached:
                continue
            try:
                gen = fn(*[kwargs[a] for a in argnames])
                next(gen)  # the wrapper's part before the others
            except StopIteration:
                self._failed(plugin, hook, RuntimeError("the wrapper did not yield"))
            except Exception as exc:  # a wrapper must never end the run either
                self._failed(plugin, hook, exc)
            else:
                opened.append((plugin, gen, old_style))
        for plugin, fn, argnames in self._impls[hook]:
            if plugin in self._detached:
                continue
            try:
                fn(*[kwargs[a] for a in argnames])
            except Exception as exc:  # an observer must never end the run (a full disk ends it)
                self._failed(plugin, hook, exc)
        for plugin, gen, old_style in reversed(opened):
            try:
                gen.send(pluggy.Result([], None) if old_style else [])  # the part after
            except StopIteration:
                continue
            except Exception as exc:
                self._failed(plugin, hook, exc)
                continue
            gen.close()
            self._failed(plugin, hook, RuntimeError("the wrapper yielded more than once"))

    def run_started(self, run: RunInfo) -> None:
        self._call("microalign_run_started", {"run": run})

    def step_started(self, run: RunInfo, step: StepInfo) -> None:
        self._call("microalign_step_started", {"run": run, "step": step})

    def value_logged(self, run: RunInfo, step: StepInfo, value: LoggedValue) -> None:
        self._call("microalign_value_logged", {"run": run, "step": step, "value": value})

    def frame_grabbed(self, run: RunInfo, step: StepInfo, frame: GrabbedFrame) -> None:
        self._call("microalign_frame_grabbed", {"run": run, "step": step, "frame": frame})

    @property
    def wants_frames(self) -> bool:
        """Whether any observer keeps grabbed frames."""
        return bool(self._impls["microalign_frame_grabbed"] or self._wrappers["microalign_frame_grabbed"])

    def step_finished(self, run: RunInfo, step: StepInfo, result: StepResult) -> None:
        self._call("microalign_step_finished", {"run": run, "step": step, "result": result})

    def control_event(self, run: RunInfo, event: ControlEvent) -> None:
        self._call("microalign_control_event", {"run": run, "event": event})

    def run_finished(self, run: RunInfo, summary: Mapping[str, Any]) -> None:
        self._call("microalign_run_finished", {"run": run, "summary": summary})

    @property
    def wants_values(self) -> bool:
        """Whether any observer listens to logged values (else logging is nearly free)."""
        return bool(self._impls["microalign_value_logged"] or self._wrappers["microalign_value_logged"])
